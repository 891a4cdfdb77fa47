//! The temporal U-Net ε_θ(x_k(τ), R(τ), k) of D3D (paper §III-B, eqs. (4)–(6), Table II: six
//! residual blocks of two convolutions on the down path, timestep and condition embeddings of
//! 128), built exactly as Decision Diffuser's `TemporalUnet` (Ajay et al. 2023,
//! anuragajay/decision-diffuser `code/diffuser/models/temporal.py` and `helpers.py`, with
//! `returns_condition=True, calc_energy=False`):
//!
//! - `Conv1dBlock` = Conv1d(k, padding k/2) → GroupNorm(8) → Mish;
//! - `ResidualTemporalBlock(in, out)`: blocks[1](blocks[0](x) + time_mlp(e)) + residual_conv(x),
//!   time_mlp = Mish → Linear(embed, out) broadcast over the horizon, residual_conv a 1×1 conv when
//!   in ≠ out, else the identity;
//! - embedding e = [time_mlp(k), mask · returns_mlp(R)] of width 2·dim, time_mlp =
//!   sinusoidal(dim) → Linear(dim, 4dim) → Mish → Linear(4dim, dim), returns_mlp = Linear(1, dim)
//!   → Mish → Linear(dim, 4dim) → Mish → Linear(4dim, dim); the classifier-free mask is
//!   Bernoulli(1 − condition_dropout) per sample in training and 0 for the unconditional pass;
//! - channels dims = [obs, dim·m₀, dim·m₁, ...]; each down level: 2 residual blocks, then
//!   Downsample1d (Conv1d(3, stride 2, pad 1)) except at the last level; mid: 2 blocks; the up path
//!   has one level fewer than the down path (DD zips `reversed(in_out[1:])`), each: concatenate
//!   the skip, 2 blocks, Upsample1d (ConvTranspose1d(4, stride 2, pad 1)) at every up level (DD's
//!   `is_last` test `ind >= num_resolutions - 1` is never true there), so the horizon must be a
//!   multiple of 2^(levels − 1); the first level's skip is never used, as in DD;
//! - final: Conv1dBlock(dim, dim, k) → Conv1d(dim, obs, 1).
//!
//! Parameters are named by path like the code (`downs.0.0.blocks.0.conv.weight`);
//! `bench/dd_unet_ref.py` holds the PyTorch twin and the name mapping to DD's module names.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::NnError;

/// Groups of every GroupNorm (DD `Conv1dBlock(n_groups=8)`).
pub const GROUP_NORM_GROUPS: i64 = 8;

/// U-Net hyper-parameters (DD `config/locomotion_config.py`; D3D Table II).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UnetConfig {
    /// Base channel width; also the width of the timestep and return embeddings (Table II: 128).
    pub dim: i64,
    /// Channel multipliers per resolution level (DD: (1, 4, 8); the first must be 1).
    pub dim_mults: Vec<i64>,
    /// Temporal convolution kernel size (DD: 5; odd, so the horizon is kept).
    pub kernel: i64,
    /// Whether the net sees the return R(τ) (classifier-free guidance needs it).
    pub returns_condition: bool,
    /// Probability p that training drops the return embedding (eq. (8) β ~ Bern(p); DD: 0.25).
    pub condition_dropout: f64,
}

impl Default for UnetConfig {
    fn default() -> Self {
        Self {
            dim: 128,
            dim_mults: vec![1, 4, 8],
            kernel: 5,
            returns_condition: true,
            condition_dropout: 0.25,
        }
    }
}

impl UnetConfig {
    /// Checks the values the network cannot be built with.
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |m: String| Err(NnError::Invalid(format!("unet: {m}")));
        use crate::limits::{at_most, DEPTH, WIDTH};
        at_most("unet.dim", self.dim.max(0) as usize, WIDTH)?;
        at_most("unet.dim_mults levels", self.dim_mults.len(), DEPTH)?;
        let widest = self
            .dim_mults
            .iter()
            .map(|m| (*m).max(0) as usize)
            .max()
            .unwrap_or(1);
        at_most(
            "unet.dim × its largest mult",
            widest.saturating_mul(self.dim.max(0) as usize),
            WIDTH,
        )?;
        at_most(
            "unet.kernel",
            self.kernel.max(0) as usize,
            crate::limits::SEQUENCE,
        )?;
        if self.dim < 4 || self.dim % GROUP_NORM_GROUPS != 0 {
            return bad(format!(
                "dim {} must be a positive multiple of {GROUP_NORM_GROUPS} (GroupNorm groups)",
                self.dim
            ));
        }
        if self.dim_mults.is_empty() || self.dim_mults.iter().any(|&m| m < 1) {
            return bad(format!(
                "dim_mults {:?} must be non-empty and positive",
                self.dim_mults
            ));
        }
        if self.dim_mults[0] != 1 {
            return bad(format!(
                "dim_mults {:?} must start with 1 (DD's final Conv1dBlock(dim, dim) reads the \
                 first level's width)",
                self.dim_mults
            ));
        }
        if self.kernel < 1 || self.kernel % 2 == 0 {
            return bad(format!("kernel {} must be odd and positive", self.kernel));
        }
        if !(0.0..=1.0).contains(&self.condition_dropout) {
            return bad(format!(
                "condition_dropout {} must lie in [0, 1]",
                self.condition_dropout
            ));
        }
        Ok(())
    }

    /// Resolution levels (one per multiplier).
    pub fn levels(&self) -> usize {
        self.dim_mults.len()
    }

    /// The horizon must be a multiple of this (2^(levels − 1) from the down/up samplings).
    pub fn horizon_multiple(&self) -> i64 {
        1 << (self.levels().saturating_sub(1))
    }

    /// Errors unless `horizon` survives the down- and up-samplings unchanged.
    pub fn check_horizon(&self, horizon: i64) -> Result<(), NnError> {
        let m = self.horizon_multiple();
        if horizon < 1 || horizon % m != 0 {
            return Err(NnError::Invalid(format!(
                "unet: horizon {horizon} must be a positive multiple of {m} (2^(levels − 1) for \
                 dim_mults {:?})",
                self.dim_mults
            )));
        }
        Ok(())
    }

    /// Width of the embedding every residual block sees (2·dim with returns, dim without).
    pub fn embed_dim(&self) -> i64 {
        if self.returns_condition {
            2 * self.dim
        } else {
            self.dim
        }
    }
}

/// How the U-Net runs its convolutions: `Rows` when no gradient is recorded (sampling).
///
/// `Rows` runs the batch as the height of one 2-d image with a kernel of height 1: libtorch
/// then takes its native im2col + GEMM path for small inputs instead of oneDNN, whose per-call
/// setup dominates the tiny convolutions of a decision (a `cpu`-preset decision is about 2×
/// faster). The two agree up to float rounding; training keeps `conv1d` itself, so its numbers
/// do not move.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ConvPath {
    Conv1d,
    Rows,
}

impl ConvPath {
    /// The path for a forward pass whose embedding is `emb`: it comes out of Linear layers, so it
    /// records a gradient exactly when the pass trains (a view of a weight would not do: libtorch
    /// keeps `requires_grad` on views made under no-grad mode).
    fn of(emb: &Tensor) -> Self {
        if emb.requires_grad() {
            ConvPath::Conv1d
        } else {
            ConvPath::Rows
        }
    }
}

/// `conv` applied to x: [batch, c, horizon] laid out as one 2-d image [1, c, batch, horizon],
/// its result laid back out as [batch, c_out, horizon'].
fn as_rows(x: &Tensor, conv: impl FnOnce(&Tensor) -> Tensor) -> Tensor {
    conv(&x.permute([1, 0, 2]).unsqueeze(0))
        .squeeze_dim(0)
        .permute([1, 0, 2])
}

/// `x.conv1d` with `c`'s weights, x: [batch, c_in, horizon] -> [batch, c_out, horizon'].
fn conv1d(x: &Tensor, c: &nn::Conv1D, stride: i64, padding: i64, path: ConvPath) -> Tensor {
    let (w, b) = (&c.ws, c.bs.as_ref());
    match path {
        ConvPath::Conv1d => x.conv1d(w, b, [stride], [padding], [1], 1),
        ConvPath::Rows => as_rows(x, |x| {
            x.conv2d(&w.unsqueeze(2), b, [1, stride], [0, padding], [1, 1], 1)
        }),
    }
}

/// `x.conv_transpose1d` with `c`'s weights, as [`conv1d`].
fn conv_transpose1d(
    x: &Tensor,
    c: &nn::ConvTranspose1D,
    stride: i64,
    padding: i64,
    path: ConvPath,
) -> Tensor {
    let (w, b) = (&c.ws, c.bs.as_ref());
    match path {
        ConvPath::Conv1d => x.conv_transpose1d(w, b, [stride], [padding], [0], 1, [1]),
        ConvPath::Rows => as_rows(x, |x| {
            x.conv_transpose2d(
                &w.unsqueeze(2),
                b,
                [1, stride],
                [0, padding],
                [0, 0],
                1,
                [1, 1],
            )
        }),
    }
}

/// Conv1d → GroupNorm(8) → Mish (DD `helpers.Conv1dBlock`); parameters `conv`, `norm`.
#[derive(Debug)]
struct Conv1dBlock {
    conv: nn::Conv1D,
    /// kernel / 2: the horizon is kept
    padding: i64,
    norm: nn::GroupNorm,
}

impl Conv1dBlock {
    fn new(p: nn::Path, c_in: i64, c_out: i64, kernel: i64) -> Self {
        let conv = crate::init::conv1d(
            &p / "conv",
            c_in,
            c_out,
            kernel,
            nn::ConvConfig {
                padding: kernel / 2,
                ..Default::default()
            },
        );
        let norm = nn::group_norm(&p / "norm", GROUP_NORM_GROUPS, c_out, Default::default());
        Self {
            conv,
            padding: kernel / 2,
            norm,
        }
    }

    /// x: [batch, c_in, horizon] -> [batch, c_out, horizon]
    fn forward(&self, x: &Tensor, path: ConvPath) -> Tensor {
        self.norm
            .forward(&conv1d(x, &self.conv, 1, self.padding, path))
            .mish()
    }
}

/// DD `ResidualTemporalBlock`; parameters `blocks.{0,1}`, `time_mlp.fc`, `residual_conv`.
#[derive(Debug)]
struct ResidualTemporalBlock {
    block0: Conv1dBlock,
    block1: Conv1dBlock,
    time_fc: nn::Linear,
    residual_conv: Option<nn::Conv1D>,
}

impl ResidualTemporalBlock {
    fn new(p: nn::Path, c_in: i64, c_out: i64, embed_dim: i64, kernel: i64) -> Self {
        let blocks = &p / "blocks";
        let residual_conv = (c_in != c_out)
            .then(|| crate::init::conv1d(&p / "residual_conv", c_in, c_out, 1, Default::default()));
        Self {
            block0: Conv1dBlock::new(&blocks / 0, c_in, c_out, kernel),
            block1: Conv1dBlock::new(&blocks / 1, c_out, c_out, kernel),
            time_fc: crate::init::linear(&p / "time_mlp" / "fc", embed_dim, c_out),
            residual_conv,
        }
    }

    /// x: [batch, c_in, horizon], emb: [batch, embed_dim] -> [batch, c_out, horizon]
    fn forward(&self, x: &Tensor, emb: &Tensor, path: ConvPath) -> Tensor {
        let t = self.time_fc.forward(&emb.mish()).unsqueeze(-1);
        let out = self
            .block1
            .forward(&(self.block0.forward(x, path) + t), path);
        match &self.residual_conv {
            Some(c) => out + conv1d(x, c, 1, 0, path),
            None => out + x,
        }
    }
}

/// What follows a level's two blocks.
#[derive(Debug)]
enum Resample {
    /// Conv1d(c, c, 3, stride 2, pad 1): horizon / 2.
    Down(nn::Conv1D),
    /// ConvTranspose1d(c, c, 4, stride 2, pad 1): horizon · 2.
    Up(nn::ConvTranspose1D),
    Identity,
}

impl Resample {
    fn forward(&self, x: &Tensor, path: ConvPath) -> Tensor {
        match self {
            Resample::Down(c) => conv1d(x, c, 2, 1, path),
            Resample::Up(c) => conv_transpose1d(x, c, 2, 1, path),
            Resample::Identity => x.shallow_clone(),
        }
    }
}

/// One resolution level: `{0, 1}` residual blocks and `2.conv` the resampling.
#[derive(Debug)]
struct Level {
    res1: ResidualTemporalBlock,
    res2: ResidualTemporalBlock,
    resample: Resample,
}

/// The temporal U-Net noise model (see the module header).
#[derive(Debug)]
pub struct TemporalUnet {
    cfg: UnetConfig,
    transition_dim: i64,
    time_fc1: nn::Linear,
    time_fc2: nn::Linear,
    returns_mlp: Option<[nn::Linear; 3]>,
    downs: Vec<Level>,
    mid1: ResidualTemporalBlock,
    mid2: ResidualTemporalBlock,
    ups: Vec<Level>,
    final_block: Conv1dBlock,
    final_out: nn::Conv1D,
}

impl TemporalUnet {
    /// Builds the net under `p` for states of `transition_dim` (the observation size: D3D diffuses
    /// states only).
    pub fn new(p: &nn::Path, transition_dim: i64, cfg: &UnetConfig) -> Result<Self, NnError> {
        cfg.validate()?;
        if transition_dim < 1 {
            return Err(NnError::Invalid(format!(
                "unet: transition_dim {transition_dim} must be positive"
            )));
        }
        let (dim, k, e) = (cfg.dim, cfg.kernel, cfg.embed_dim());
        let mut dims = vec![transition_dim];
        dims.extend(cfg.dim_mults.iter().map(|m| dim * m));
        let in_out: Vec<(i64, i64)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let n = in_out.len();

        let tm = p / "time_mlp";
        let time_fc1 = crate::init::linear(&tm / "fc1", dim, 4 * dim);
        let time_fc2 = crate::init::linear(&tm / "fc2", 4 * dim, dim);
        let returns_mlp = cfg.returns_condition.then(|| {
            let rm = p / "returns_mlp";
            [
                crate::init::linear(&rm / "fc1", 1, dim),
                crate::init::linear(&rm / "fc2", dim, 4 * dim),
                crate::init::linear(&rm / "fc3", 4 * dim, dim),
            ]
        });

        let downs_p = p / "downs";
        let downs = in_out
            .iter()
            .enumerate()
            .map(|(i, &(c_in, c_out))| {
                let lp = &downs_p / i;
                let resample = if i + 1 < n {
                    Resample::Down(crate::init::conv1d(
                        &lp / 2 / "conv",
                        c_out,
                        c_out,
                        3,
                        nn::ConvConfig {
                            stride: 2,
                            padding: 1,
                            ..Default::default()
                        },
                    ))
                } else {
                    Resample::Identity
                };
                Level {
                    res1: ResidualTemporalBlock::new(&lp / 0, c_in, c_out, e, k),
                    res2: ResidualTemporalBlock::new(&lp / 1, c_out, c_out, e, k),
                    resample,
                }
            })
            .collect();

        let mid = dims[dims.len() - 1];
        let mid1 = ResidualTemporalBlock::new(p / "mid_block1", mid, mid, e, k);
        let mid2 = ResidualTemporalBlock::new(p / "mid_block2", mid, mid, e, k);

        // DD: `for ind, (dim_in, dim_out) in enumerate(reversed(in_out[1:]))` with
        // `is_last = ind >= num_resolutions - 1`, never true here: every up level upsamples.
        let ups_p = p / "ups";
        let ups = in_out[1..]
            .iter()
            .rev()
            .enumerate()
            .map(|(i, &(c_in, c_out))| {
                let lp = &ups_p / i;
                let resample = Resample::Up(crate::init::conv_transpose1d(
                    &lp / 2 / "conv",
                    c_in,
                    c_in,
                    4,
                    nn::ConvTransposeConfig {
                        stride: 2,
                        padding: 1,
                        ..Default::default()
                    },
                ));
                Level {
                    res1: ResidualTemporalBlock::new(&lp / 0, 2 * c_out, c_in, e, k),
                    res2: ResidualTemporalBlock::new(&lp / 1, c_in, c_in, e, k),
                    resample,
                }
            })
            .collect();

        let fp = p / "final_conv";
        let final_block = Conv1dBlock::new(&fp / "block", dim, dim, k);
        let final_out =
            crate::init::conv1d(&fp / "out", dim, transition_dim, 1, Default::default());
        Ok(Self {
            cfg: cfg.clone(),
            transition_dim,
            time_fc1,
            time_fc2,
            returns_mlp,
            downs,
            mid1,
            mid2,
            ups,
            final_block,
            final_out,
        })
    }

    pub fn config(&self) -> &UnetConfig {
        &self.cfg
    }

    /// The state size the net was built for.
    pub fn transition_dim(&self) -> i64 {
        self.transition_dim
    }

    /// Errors unless the net accepts sequences of `horizon` states.
    pub fn check_horizon(&self, horizon: i64) -> Result<(), NnError> {
        self.cfg.check_horizon(horizon)
    }

    /// Checks `x: [batch, horizon, transition_dim]` against the net.
    pub fn check_input(&self, x: &Tensor) -> Result<(), NnError> {
        match x.size().as_slice() {
            &[_, h, d] if d == self.transition_dim => self.check_horizon(h),
            s => Err(NnError::Invalid(format!(
                "unet: input of shape {s:?}, expected [batch, horizon, {}]",
                self.transition_dim
            ))),
        }
    }

    /// ε_θ(x_k, R, k).
    /// x: [batch, horizon, obs], t: [batch] int64 diffusion steps, returns: [batch, 1]
    /// -> [batch, horizon, obs]. `returns = None` or `force_dropout` is the unconditional pass
    /// ε_θ(x_k, ∅, k) (the return embedding is zeroed); with `train` and a return, each sample's
    /// return embedding is kept with probability 1 − condition_dropout (DD's Bernoulli mask).
    /// Panics (inside libtorch) on a shape [`Self::check_input`] rejects.
    pub fn forward(
        &self,
        x: &Tensor,
        t: &Tensor,
        returns: Option<&Tensor>,
        force_dropout: bool,
        train: bool,
    ) -> Tensor {
        let keep = crate::denoiser::return_mask(
            x,
            returns.is_some(),
            force_dropout,
            train,
            self.cfg.condition_dropout,
        );
        self.forward_masked(x, t, returns, &keep)
    }

    /// ε_θ with an explicit per-sample mask on the return embedding (1 = conditional, 0 =
    /// unconditional), so one batch can hold both passes of classifier-free guidance.
    /// x: [batch, horizon, obs], t: [batch] int64, returns: [batch, 1] (None: all unconditional),
    /// keep: [batch] float -> [batch, horizon, obs]
    pub fn forward_masked(
        &self,
        x: &Tensor,
        t: &Tensor,
        returns: Option<&Tensor>,
        keep: &Tensor,
    ) -> Tensor {
        let emb = self.embedding(t, returns, keep);
        let path = ConvPath::of(&emb);
        let mut h = x.transpose(1, 2);
        let mut skips = Vec::with_capacity(self.downs.len());
        for level in &self.downs {
            h = level.res1.forward(&h, &emb, path);
            h = level.res2.forward(&h, &emb, path);
            skips.push(h.shallow_clone());
            h = level.resample.forward(&h, path);
        }
        h = self.mid1.forward(&h, &emb, path);
        h = self.mid2.forward(&h, &emb, path);
        for level in &self.ups {
            if let Some(skip) = skips.pop() {
                h = Tensor::cat(&[&h, &skip], 1);
            }
            h = level.res1.forward(&h, &emb, path);
            h = level.res2.forward(&h, &emb, path);
            h = level.resample.forward(&h, path);
        }
        conv1d(
            &self.final_block.forward(&h, path),
            &self.final_out,
            1,
            0,
            path,
        )
        .transpose(1, 2)
    }

    /// The noise model the sampler calls for classifier-free guidance with the returns
    /// `returns: [batch, 1]`: it gets a batch of 2·batch rows (the conditional pass first, the
    /// unconditional second, see [`crate::diffusion::Guidance`]) and runs the U-Net once on it.
    /// x: [2·batch, horizon, obs], t: [2·batch] int64 -> [2·batch, horizon, obs]
    pub fn guided_eps<'a>(&'a self, returns: &Tensor) -> impl Fn(&Tensor, &Tensor) -> Tensor + 'a {
        let (returns2, keep) = crate::denoiser::guidance_batch(returns);
        move |x: &Tensor, t: &Tensor| self.forward_masked(x, t, Some(&returns2), &keep)
    }

    /// The embedding every residual block sees: [time_mlp(t), keep · returns_mlp(R)].
    /// t: [batch] int64, returns: [batch, 1], keep: [batch] -> [batch, embed_dim]
    fn embedding(&self, t: &Tensor, returns: Option<&Tensor>, keep: &Tensor) -> Tensor {
        let temb = self
            .time_fc2
            .forward(&self.time_fc1.forward(&sinusoidal(t, self.cfg.dim)).mish());
        let Some([r1, r2, r3]) = &self.returns_mlp else {
            return temb;
        };
        let remb = match returns {
            Some(r) => {
                let r = r.to_kind(Kind::Float).reshape([-1, 1]);
                let e = r3.forward(&r2.forward(&r1.forward(&r).mish()).mish());
                e * keep.to_kind(Kind::Float).reshape([-1, 1])
            }
            None => temb.zeros_like(),
        };
        Tensor::cat(&[&temb, &remb], -1)
    }
}

/// DD `SinusoidalPosEmb(dim)`: [sin(k·f), cos(k·f)], f_i = exp(−i·ln(10000)/(dim/2 − 1)).
/// t: [batch] -> [batch, dim]
pub fn sinusoidal(t: &Tensor, dim: i64) -> Tensor {
    let half = dim / 2;
    let scale = -(10000f64.ln()) / (half - 1).max(1) as f64;
    let freqs = (Tensor::arange(half, (Kind::Float, t.device())) * scale).exp();
    let arg = t.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0);
    Tensor::cat(&[arg.sin(), arg.cos()], -1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device, Kind};

    #[test]
    fn sampling_takes_the_rows_path_and_it_equals_conv1d() {
        let vs = VarStore::new(Device::Cpu);
        let fc = crate::init::linear(vs.root() / "fc", 4, 8);
        let e = Tensor::randn([2, 4], (Kind::Float, Device::Cpu));
        assert_eq!(ConvPath::of(&fc.forward(&e)), ConvPath::Conv1d);
        let sampling = tch::no_grad(|| ConvPath::of(&fc.forward(&e)));
        assert_eq!(sampling, ConvPath::Rows);
        let cfg = |stride, padding| nn::ConvConfig {
            stride,
            padding,
            ..Default::default()
        };
        let transposed = nn::ConvTransposeConfig {
            stride: 2,
            padding: 1,
            ..Default::default()
        };
        let up = crate::init::conv_transpose1d(vs.root() / "up", 8, 8, 4, transposed);
        tch::no_grad(|| {
            for (k, stride, padding) in [(5, 1, 2), (1, 1, 0), (3, 2, 1)] {
                let c = crate::init::conv1d(
                    vs.root() / format!("c{k}"),
                    8,
                    16,
                    k,
                    cfg(stride, padding),
                );
                for b in [1, 2, 20, 64] {
                    let x = Tensor::randn([b, 8, 16], (Kind::Float, Device::Cpu));
                    let a = conv1d(&x, &c, stride, padding, ConvPath::Conv1d);
                    let r = conv1d(&x, &c, stride, padding, ConvPath::Rows);
                    assert_eq!(a.size(), r.size());
                    let d = (a - r).abs().max().double_value(&[]);
                    assert!(d < 1e-5, "kernel {k} stride {stride} batch {b}: {d}");
                }
            }
            for b in [1, 2, 20, 64] {
                let x = Tensor::randn([b, 8, 16], (Kind::Float, Device::Cpu));
                let a = conv_transpose1d(&x, &up, 2, 1, ConvPath::Conv1d);
                let r = conv_transpose1d(&x, &up, 2, 1, ConvPath::Rows);
                assert_eq!(a.size(), vec![b, 8, 32]);
                let d = (a - r).abs().max().double_value(&[]);
                assert!(d < 1e-5, "transposed, batch {b}: {d}");
            }
        });
    }
}
