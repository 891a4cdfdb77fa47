//! Gaussian diffusion over state sequences x_k(τ) = (s_t, ..., s_{t+H−1})_k (D3D §III-B, eqs.
//! (3)–(6), (8), Algorithm 1 lines 16–25), as Decision Diffuser implements it
//! (`GaussianInvDynDiffusion` in anuragajay/decision-diffuser `code/diffuser/models/diffusion.py`):
//! the cosine β schedule (Nichol & Dhariwal 2021) and the DDPM buffers (Ho et al. 2020), q(x_k|x_0),
//! the posterior q(x_{k−1}|x_k, x_0), the ε-prediction L2 loss with the conditioned (history)
//! states weighted 0, and one sampler loop with
//! - classifier-free guidance ε̂ = ε_∅ + ω(ε_R − ε_∅) (eq. (6)), both passes in one batched call;
//! - low temperature: the paper's x_K ~ N(0, αI), x_{k−1} ~ N(μ, αΣ) (Algorithm 1 lines 17, 22),
//!   or DD code's noise × s at the start and at every step;
//! - inpainting of the given states at every step and at the end (line 19, DD `apply_conditioning`);
//! - DDPM ancestral steps or DDIM (Song et al. 2021) on a strided subsequence;
//! - warm starts from the previous plan noised to step k₀ (DD App. E).
//!
//! The denoiser predicts ε (DD: `predict_epsilon = True`, the default) or x_0 itself
//! ([`Prediction::X0`]; Diffuser's locomotion config, `predict_epsilon = False`): its L2 target
//! is then x_0 and the sampler uses its output as x̂_0 directly. With ε, x̂_0 = x_k/√ᾱ_k −
//! √(1/ᾱ_k − 1) ε̂ multiplies the error of ε̂ by up to 1/√ᾱ_k (2·10³ at the top step of K = 100),
//! so a dimension the model cannot predict lands at the [−1, 1] clip with a random sign; an x_0
//! model's L2 optimum for it is its conditional mean (docs/notes/d3d-walker2d-diagnosis.md).
//!
//! Time indices are 0-based like DD's code: index k ∈ [0, K) is the paper's step k + 1.

use tch::{Device, Kind, Tensor};

use crate::NnError;

/// The denoiser as the sampler and the loss call it: (x: [n, H, obs], t: [n] int64) -> ε̂ (or
/// x̂_0 under [`Prediction::X0`]): [n, H, obs]. Under [`Guidance::Cfg`] the sampler passes
/// n = 2B rows, the conditional pass first (rows 0..B) and the unconditional second (rows
/// B..2B) — one U-Net call per step ([`crate::unet::TemporalUnet::guided_eps`] builds it).
pub type EpsFn<'a> = dyn Fn(&Tensor, &Tensor) -> Tensor + 'a;

/// The per-step tables of a schedule, one entry per diffusion index k ∈ [0, K).
#[derive(Debug)]
pub struct Tables<T> {
    pub betas: T,
    pub alphas_cumprod: T,
    pub alphas_cumprod_prev: T,
    pub sqrt_alphas_cumprod: T,
    pub sqrt_one_minus_alphas_cumprod: T,
    pub log_one_minus_alphas_cumprod: T,
    pub sqrt_recip_alphas_cumprod: T,
    pub sqrt_recipm1_alphas_cumprod: T,
    /// β_k (1 − ᾱ_{k−1}) / (1 − ᾱ_k).
    pub posterior_variance: T,
    /// log(max(posterior_variance, 1e−20)) (ln 1e−20 at k = 0, where Σ = 0).
    pub posterior_log_variance_clipped: T,
    /// β_k √ᾱ_{k−1} / (1 − ᾱ_k).
    pub posterior_mean_coef1: T,
    /// (1 − ᾱ_{k−1}) √α_k / (1 − ᾱ_k).
    pub posterior_mean_coef2: T,
}

impl<T> Tables<T> {
    fn map<U>(&self, f: impl Fn(&T) -> U) -> Tables<U> {
        Tables {
            betas: f(&self.betas),
            alphas_cumprod: f(&self.alphas_cumprod),
            alphas_cumprod_prev: f(&self.alphas_cumprod_prev),
            sqrt_alphas_cumprod: f(&self.sqrt_alphas_cumprod),
            sqrt_one_minus_alphas_cumprod: f(&self.sqrt_one_minus_alphas_cumprod),
            log_one_minus_alphas_cumprod: f(&self.log_one_minus_alphas_cumprod),
            sqrt_recip_alphas_cumprod: f(&self.sqrt_recip_alphas_cumprod),
            sqrt_recipm1_alphas_cumprod: f(&self.sqrt_recipm1_alphas_cumprod),
            posterior_variance: f(&self.posterior_variance),
            posterior_log_variance_clipped: f(&self.posterior_log_variance_clipped),
            posterior_mean_coef1: f(&self.posterior_mean_coef1),
            posterior_mean_coef2: f(&self.posterior_mean_coef2),
        }
    }
}

/// A noise schedule: the tables in f64 on the host and as f32 tensors on one device.
#[derive(Debug)]
pub struct BetaSchedule {
    /// Exact values (f64).
    pub host: Tables<Vec<f64>>,
    /// The same as `[K]` f32 tensors on [`BetaSchedule::device`].
    pub tensors: Tables<Tensor>,
    device: Device,
}

/// The posterior q(x_{k−1} | x_k, x_0) = N(mean, variance), all [batch, H, obs]-broadcastable.
#[derive(Debug)]
pub struct Posterior {
    pub mean: Tensor,
    pub variance: Tensor,
    pub log_variance: Tensor,
}

impl BetaSchedule {
    /// DD's `cosine_beta_schedule(K, s = 0.008)`: ᾱ(k) = cos²(((k/K) + s)/(1 + s) · π/2) / ᾱ(0),
    /// β_k = 1 − ᾱ(k+1)/ᾱ(k) clipped to [0, 0.999]; ᾱ_k = Π_{j≤k} (1 − β_j). On the CPU.
    pub fn cosine(k: usize) -> Result<Self, NnError> {
        if k < 1 {
            return Err(NnError::Invalid("diffusion: K must be at least 1".into()));
        }
        let s = 0.008;
        let f = |i: usize| {
            let x = (i as f64 / k as f64 + s) / (1.0 + s) * std::f64::consts::FRAC_PI_2;
            x.cos().powi(2)
        };
        let betas: Vec<f64> = (0..k)
            .map(|i| (1.0 - f(i + 1) / f(i)).clamp(0.0, 0.999))
            .collect();
        Ok(Self::from_betas(&betas))
    }

    /// The DDPM tables of an arbitrary β sequence (each in [0, 1)).
    pub fn from_betas(betas: &[f64]) -> Self {
        let mut ac = Vec::with_capacity(betas.len());
        let mut prod = 1.0;
        for b in betas {
            prod *= 1.0 - b;
            ac.push(prod);
        }
        let acp: Vec<f64> = std::iter::once(1.0)
            .chain(ac.iter().copied().take(betas.len().saturating_sub(1)))
            .collect();
        let each = |f: &dyn Fn(usize) -> f64| (0..betas.len()).map(f).collect::<Vec<f64>>();
        let post_var = each(&|i| betas[i] * (1.0 - acp[i]) / (1.0 - ac[i]));
        let host = Tables {
            sqrt_alphas_cumprod: each(&|i| ac[i].sqrt()),
            sqrt_one_minus_alphas_cumprod: each(&|i| (1.0 - ac[i]).sqrt()),
            log_one_minus_alphas_cumprod: each(&|i| (1.0 - ac[i]).ln()),
            sqrt_recip_alphas_cumprod: each(&|i| (1.0 / ac[i]).sqrt()),
            sqrt_recipm1_alphas_cumprod: each(&|i| (1.0 / ac[i] - 1.0).sqrt()),
            posterior_log_variance_clipped: each(&|i| post_var[i].max(1e-20).ln()),
            posterior_mean_coef1: each(&|i| betas[i] * acp[i].sqrt() / (1.0 - ac[i])),
            posterior_mean_coef2: each(&|i| {
                (1.0 - acp[i]) * (1.0 - betas[i]).sqrt() / (1.0 - ac[i])
            }),
            posterior_variance: post_var,
            betas: betas.to_vec(),
            alphas_cumprod: ac,
            alphas_cumprod_prev: acp,
        };
        let tensors = host.map(|v| Tensor::from_slice(v).to_kind(Kind::Float));
        Self {
            host,
            tensors,
            device: Device::Cpu,
        }
    }

    /// The same schedule with its tensors on `device`.
    pub fn to_device(&self, device: Device) -> Self {
        Self {
            host: self.host.map(|v| v.clone()),
            tensors: self.tensors.map(|t| t.to_device(device)),
            device,
        }
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// Number of diffusion steps K.
    pub fn steps(&self) -> usize {
        self.host.betas.len()
    }

    /// Uniform training steps k ~ U{0, ..., K−1}: [batch] int64 on the schedule's device.
    pub fn sample_t(&self, batch: i64) -> Tensor {
        Tensor::randint(self.steps() as i64, [batch], (Kind::Int64, self.device))
    }

    /// q(x_k | x_0) sample √ᾱ_k x_0 + √(1−ᾱ_k) ε. x0, noise: [B, H, obs], t: [B] int64 -> [B, H, obs]
    pub fn q_sample(&self, x0: &Tensor, t: &Tensor, noise: &Tensor) -> Tensor {
        extract(&self.tensors.sqrt_alphas_cumprod, t) * x0
            + extract(&self.tensors.sqrt_one_minus_alphas_cumprod, t) * noise
    }

    /// x̂_0 = x_k/√ᾱ_k − √(1/ᾱ_k − 1) ε. x_t, eps: [B, H, obs], t: [B] int64 -> [B, H, obs]
    pub fn predict_start_from_noise(&self, x_t: &Tensor, t: &Tensor, eps: &Tensor) -> Tensor {
        extract(&self.tensors.sqrt_recip_alphas_cumprod, t) * x_t
            - extract(&self.tensors.sqrt_recipm1_alphas_cumprod, t) * eps
    }

    /// q(x_{k−1} | x_k, x_0). x0, x_t: [B, H, obs], t: [B] int64 -> mean [B, H, obs], variance and
    /// log-variance [B, 1, 1]
    pub fn q_posterior(&self, x0: &Tensor, x_t: &Tensor, t: &Tensor) -> Posterior {
        Posterior {
            mean: extract(&self.tensors.posterior_mean_coef1, t) * x0
                + extract(&self.tensors.posterior_mean_coef2, t) * x_t,
            variance: extract(&self.tensors.posterior_variance, t),
            log_variance: extract(&self.tensors.posterior_log_variance_clipped, t),
        }
    }

    /// The ε-prediction loss of eq. (8) (first term) as DD computes it: x_k = q_sample(x_0, k, ε),
    /// the conditioned states overwritten by `inpaint`, and mean((ε_θ(x_k, k) − ε)² · w) over all
    /// B·H·obs entries with w = 0 at the conditioned states and 1 elsewhere (DD's loss weights with
    /// row 0 zeroed, `WeightedStateL2`). The noise is drawn here. The return condition and its
    /// dropout live in `model` (e.g. `unet.forward(x, t, Some(r), false, true)`). Under
    /// [`Prediction::X0`] the target is x_0 instead of ε (Diffuser's `predict_epsilon = False`).
    /// x0: [B, H, obs], t: [B] int64 -> scalar
    pub fn p_losses(
        &self,
        model: &EpsFn,
        prediction: Prediction,
        x0: &Tensor,
        t: &Tensor,
        inpaint: Option<&Inpaint>,
    ) -> Tensor {
        let noise = x0.randn_like();
        let mut x_t = self.q_sample(x0, t, &noise);
        if let Some(c) = inpaint {
            x_t = c.apply(&x_t);
        }
        let target = match prediction {
            Prediction::Epsilon => noise,
            Prediction::X0 => x0.shallow_clone(),
        };
        let err = (model(&x_t, t) - target).square();
        match inpaint {
            Some(c) => (err * c.loss_weight()).mean(Kind::Float),
            None => err.mean(Kind::Float),
        }
    }

    /// Draws x_0(τ) by denoising (Algorithm 1 `PREDICT`; DD `p_sample_loop`), see the module
    /// header. Returns [B, H, obs] on the schedule's device, with the inpainted states exact.
    pub fn sample(
        &self,
        model: &EpsFn,
        cfg: &SamplerConfig,
        opts: &SampleOpts,
    ) -> Result<Tensor, NnError> {
        cfg.validate()?;
        let k_total = self.steps();
        let shape = opts.shape;
        if shape.iter().any(|&d| d < 1) {
            return Err(NnError::Invalid(format!(
                "sample: shape {shape:?} must be [batch, horizon, obs], all positive"
            )));
        }
        let b = shape[0];
        if let Some(c) = opts.inpaint {
            c.check(&shape)?;
        }
        let top = match &opts.warm_start {
            Some(w) => {
                if w.k0 >= k_total {
                    return Err(NnError::Invalid(format!(
                        "sample: warm start step {} must be below K = {k_total}",
                        w.k0
                    )));
                }
                if w.plan.size() != shape {
                    return Err(NnError::Invalid(format!(
                        "sample: warm start plan of shape {:?}, expected {shape:?}",
                        w.plan.size()
                    )));
                }
                w.k0
            }
            None => k_total - 1,
        };
        if let Some(seed) = opts.seed {
            tch::manual_seed(seed);
        }
        let dev = self.device;
        let s = cfg.temperature.noise_scale();
        let randn = || Tensor::randn(shape, (Kind::Float, dev));
        let t_full = |k: usize| Tensor::full([b], k as i64, (Kind::Int64, dev));

        let mut x = match &opts.warm_start {
            None => randn() * s,
            Some(w) => self.q_sample(&w.plan.to_device(dev), &t_full(top), &(randn() * s)),
        };
        let apply = |x: Tensor| match opts.inpaint {
            Some(c) => c.apply(&x),
            None => x,
        };
        x = apply(x);

        let seq = cfg.sampler.timesteps(top);
        for (i, &k) in seq.iter().enumerate() {
            let t = t_full(k);
            let out = self.guided(model, &cfg.guidance, &x, &t)?;
            let mut x0 = match opts.prediction {
                Prediction::Epsilon => self.predict_start_from_noise(&x, &t, &out),
                Prediction::X0 => out,
            };
            if cfg.clip_denoised {
                x0 = match opts.clip_bound {
                    Some(b) => x0.clamp_tensor(Some(-b), Some(b.shallow_clone())),
                    None => x0.clamp(-1.0, 1.0),
                };
            }
            x = match cfg.sampler {
                Sampler::Ddpm => {
                    let post = self.q_posterior(&x0, &x, &t);
                    if k > 0 {
                        post.mean + (post.log_variance * 0.5).exp() * (randn() * s)
                    } else {
                        post.mean
                    }
                }
                Sampler::Ddim { eta, .. } => {
                    let a_t = self.host.alphas_cumprod[k];
                    let a_prev = seq
                        .get(i + 1)
                        .map_or(1.0, |&kp| self.host.alphas_cumprod[kp]);
                    // ε consistent with the (clipped) x̂_0
                    let eps = (&x - &x0 * a_t.sqrt()) / (1.0 - a_t).sqrt();
                    let sigma = eta
                        * ((1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev))
                            .max(0.0)
                            .sqrt();
                    let dir = (1.0 - a_prev - sigma * sigma).max(0.0).sqrt();
                    let mean = x0 * a_prev.sqrt() + eps * dir;
                    if sigma > 0.0 {
                        mean + randn() * (sigma * s)
                    } else {
                        mean
                    }
                }
            };
            x = apply(x);
        }
        Ok(x)
    }

    /// ε̂ (or x̂_0) at one step: one model call, on [2B] rows under guidance. For an x_0 model the
    /// same combination x̂_∅ + w(x̂_R − x̂_∅) is ε-guidance exactly: at a given x_k, x̂_0 is affine
    /// in ε̂ with the same coefficients for both passes.
    fn guided(
        &self,
        model: &EpsFn,
        guidance: &Guidance,
        x: &Tensor,
        t: &Tensor,
    ) -> Result<Tensor, NnError> {
        let want = x.size();
        let check = |e: &Tensor, n: i64| {
            let mut w = want.clone();
            w[0] = n;
            if e.size() == w {
                Ok(())
            } else {
                Err(NnError::Invalid(format!(
                    "sample: the noise model returned shape {:?}, expected {w:?}",
                    e.size()
                )))
            }
        };
        match *guidance {
            Guidance::Plain => {
                let e = model(x, t);
                check(&e, want[0])?;
                Ok(e)
            }
            Guidance::Cfg { w } => {
                let e = model(&Tensor::cat(&[x, x], 0), &Tensor::cat(&[t, t], 0));
                check(&e, 2 * want[0])?;
                let halves = e.chunk(2, 0);
                let (cond, uncond) = (&halves[0], &halves[1]);
                Ok(uncond + (cond - uncond) * w)
            }
        }
    }
}

/// table: [K], t: [B] int64 -> [B, 1, 1]
fn extract(table: &Tensor, t: &Tensor) -> Tensor {
    table.index_select(0, t).reshape([-1, 1, 1])
}

/// What the denoiser outputs (and so what its loss targets).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prediction {
    /// The noise ε (DD: `predict_epsilon = True`; DDPM, Ho et al. 2020).
    #[default]
    Epsilon,
    /// The clean sequence x_0 (Diffuser's locomotion config, `predict_epsilon = False`).
    X0,
}

/// How ε̂ is formed at each step.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Guidance {
    /// One pass on [B] rows, used as it is (a model without return conditioning, or a caller
    /// that bakes its own condition into the closure).
    Plain,
    /// Classifier-free guidance ε_∅ + w(ε_R − ε_∅), eq. (6), from one model call on [2B] rows
    /// (conditional first). Table II: w = 1.2.
    Cfg { w: f64 },
}

/// Low-temperature sampling.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Temperature {
    /// D3D Algorithm 1: x_K ~ N(0, αI), x_{k−1} ~ N(μ, αΣ): noise × √α (Table II: α = 0.5).
    PaperVariance { alpha: f64 },
    /// Decision Diffuser's code: the initial noise and each step's noise × `scale` (0.5 there,
    /// i.e. variance × 0.25).
    NoiseScale { scale: f64 },
}

impl Temperature {
    /// The factor on every standard normal draw.
    pub fn noise_scale(&self) -> f64 {
        match *self {
            Temperature::PaperVariance { alpha } => alpha.max(0.0).sqrt(),
            Temperature::NoiseScale { scale } => scale,
        }
    }
}

/// The reverse process.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Sampler {
    /// Ancestral DDPM steps k = top, top−1, ..., 0 (DD `p_sample`), no noise at k = 0.
    Ddpm,
    /// DDIM on `steps` indices evenly spaced (rounded) from the top index down to 0, both
    /// included; σ = η √((1−ᾱ_prev)/(1−ᾱ_k)) √(1−ᾱ_k/ᾱ_prev); the last step returns x̂_0.
    Ddim {
        steps: usize,
        #[serde(default)]
        eta: f64,
    },
}

impl std::str::FromStr for Sampler {
    type Err = String;

    /// `ddpm`, `ddim:N` (η = 0) or `ddim:N:ETA`.
    fn from_str(text: &str) -> Result<Self, String> {
        let bad = || format!("expected ddpm, ddim:STEPS or ddim:STEPS:ETA, got {text:?}");
        let mut parts = text.split(':');
        match (parts.next(), parts.next(), parts.next(), parts.next()) {
            (Some("ddpm"), None, None, None) => Ok(Sampler::Ddpm),
            (Some("ddim"), Some(n), eta, None) => {
                let steps: usize = n.parse().map_err(|_| bad())?;
                let eta: f64 = eta.map_or(Ok(0.0), str::parse).map_err(|_| bad())?;
                if steps < 1 || !eta.is_finite() || eta < 0.0 {
                    return Err(bad());
                }
                Ok(Sampler::Ddim { steps, eta })
            }
            _ => Err(bad()),
        }
    }
}

impl std::fmt::Display for Sampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Sampler::Ddpm => write!(f, "ddpm"),
            Sampler::Ddim { steps, eta: 0.0 } => write!(f, "ddim:{steps}"),
            Sampler::Ddim { steps, eta } => write!(f, "ddim:{steps}:{eta}"),
        }
    }
}

impl Sampler {
    /// The diffusion indices visited, descending, starting at `top` and ending at 0.
    pub fn timesteps(&self, top: usize) -> Vec<usize> {
        match *self {
            Sampler::Ddpm => (0..=top).rev().collect(),
            Sampler::Ddim { steps, .. } => {
                let n = steps.clamp(1, top + 1);
                if n == 1 {
                    return vec![top];
                }
                (0..n)
                    .rev()
                    .map(|i| ((top * i) as f64 / (n - 1) as f64).round() as usize)
                    .collect()
            }
        }
    }
}

/// How to sample (a value for the run's config file; D3D Table II defaults).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplerConfig {
    /// Classifier-free guidance (Table II: ω = 1.2).
    pub guidance: Guidance,
    /// Low-temperature sampling (Table II: α = 0.5 on Σ; DD's code: noise × 0.5).
    pub temperature: Temperature,
    /// Clamp x̂_0 to [−1, 1] at every step (DD: true; data normalized to [−1, 1]; a sequence of
    /// state differences: to the data's largest standardized step per dimension).
    pub clip_denoised: bool,
    /// DDPM (the paper, all K steps) or DDIM.
    pub sampler: Sampler,
    /// Start each plan of an episode after the first from the previous plan (DD App. E);
    /// None: every plan from noise.
    pub warm_start: Option<WarmStartConfig>,
}

/// Warm-started sampling (DD App. E: 20 warm-started steps of K = 100 lose little): the
/// previous plan, moved one step along, is noised to index `k0` and denoised from there.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WarmStartConfig {
    /// 0-based diffusion index to noise the previous plan to (< K).
    pub k0: usize,
    /// Denoising steps from k0 to 0: DDIM spaces this many; DDPM takes all k0 + 1.
    pub steps: usize,
}

impl std::str::FromStr for WarmStartConfig {
    type Err = String;

    /// `K0:STEPS`.
    fn from_str(text: &str) -> Result<Self, String> {
        let bad = || format!("expected K0:STEPS (e.g. 19:20), got {text:?}");
        let (k0, steps) = text.split_once(':').ok_or_else(bad)?;
        let k0 = k0.parse().map_err(|_| bad())?;
        let steps: usize = steps.parse().map_err(|_| bad())?;
        if steps < 1 {
            return Err(bad());
        }
        Ok(Self { k0, steps })
    }
}

impl WarmStartConfig {
    /// The sampler that runs from k0: DDIM with `steps` (its η kept), DDPM as it is.
    pub fn sampler(&self, base: &Sampler) -> Sampler {
        match *base {
            Sampler::Ddpm => Sampler::Ddpm,
            Sampler::Ddim { eta, .. } => Sampler::Ddim {
                steps: self.steps,
                eta,
            },
        }
    }
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self {
            guidance: Guidance::Cfg { w: 1.2 },
            temperature: Temperature::PaperVariance { alpha: 0.5 },
            clip_denoised: true,
            sampler: Sampler::Ddpm,
            warm_start: None,
        }
    }
}

impl SamplerConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |m: String| Err(NnError::Invalid(format!("sampler: {m}")));
        match self.temperature {
            Temperature::PaperVariance { alpha } if alpha.is_nan() || alpha < 0.0 => {
                return bad(format!("variance scale α = {alpha} must be ≥ 0"))
            }
            Temperature::NoiseScale { scale } if scale.is_nan() || scale < 0.0 => {
                return bad(format!("noise scale {scale} must be ≥ 0"))
            }
            _ => {}
        }
        if let Sampler::Ddim { steps, eta } = self.sampler {
            if steps < 1 || eta.is_nan() || eta < 0.0 {
                return bad(format!("DDIM steps {steps} must be ≥ 1 and η = {eta} ≥ 0"));
            }
        }
        if let Some(w) = self.warm_start {
            if w.steps < 1 {
                return bad(format!("warm start steps {} must be ≥ 1", w.steps));
            }
        }
        if let Guidance::Cfg { w } = self.guidance {
            if !w.is_finite() {
                return bad(format!("guidance scale {w} must be finite"));
            }
        }
        Ok(())
    }
}

/// Start from the previous plan instead of noise (DD App. E): x = √ᾱ_{k0} plan + √(1−ᾱ_{k0}) s·ε
/// (s the temperature's noise factor, so k0 = K−1 is a cold start), then steps k0, ..., 0.
#[derive(Debug)]
pub struct WarmStart<'a> {
    /// The previous x_0, usually shifted by one step: [B, H, obs].
    pub plan: &'a Tensor,
    /// 0-based index to noise to, < K (DDPM then takes k0 + 1 steps).
    pub k0: usize,
}

/// What one sampling call draws. Its tensors (inpaint, warm start plan) live on the schedule's
/// device, where the sample is drawn.
#[derive(Debug)]
pub struct SampleOpts<'a> {
    /// [batch, horizon, obs].
    pub shape: [i64; 3],
    /// States to hold fixed (the history of Algorithm 1 line 19).
    pub inpaint: Option<&'a Inpaint>,
    pub warm_start: Option<WarmStart<'a>>,
    /// Seeds libtorch's global generator (`tch::manual_seed`) before the first draw.
    pub seed: Option<i64>,
    /// What `model` returns (ε̂ by default).
    pub prediction: Prediction,
    /// With `clip_denoised`: clamp x̂_0 to ±this (broadcast to [batch, horizon, obs]) instead of
    /// ±1, for sequences not normalized to [−1, 1].
    pub clip_bound: Option<&'a Tensor>,
}

impl<'a> SampleOpts<'a> {
    pub fn new(shape: [i64; 3]) -> Self {
        Self {
            shape,
            inpaint: None,
            warm_start: None,
            seed: None,
            prediction: Prediction::Epsilon,
            clip_bound: None,
        }
    }
}

/// Known states written into x at fixed positions (DD `apply_conditioning`).
#[derive(Debug)]
pub struct Inpaint {
    /// [B, H, obs]; only the masked rows are read.
    values: Tensor,
    /// [B, H, 1] bool.
    mask: Tensor,
    /// The loss weight of the first free position (s_{t+1} after a prefix; 1: uniform).
    next_weight: f64,
    /// With [`Self::states_only`]: the columns a conditioned row fixes (the state's; the
    /// others hold actions and stay free) and the loss weight of the current row's actions.
    columns: Option<(i64, f64)>,
}

impl Inpaint {
    /// values: [B, H, obs], mask: [B, H] (nonzero = conditioned position).
    pub fn new(values: Tensor, mask: &Tensor) -> Result<Self, NnError> {
        let vs = values.size();
        let ms = mask.size();
        if vs.len() != 3 || ms.len() != 2 || ms[..] != vs[..2] {
            return Err(NnError::Invalid(format!(
                "inpaint: values {vs:?} must be [B, H, obs] and mask {ms:?} [B, H]"
            )));
        }
        let mask = mask.to_device(values.device()).ne(0).unsqueeze(-1);
        Ok(Self {
            values,
            mask,
            next_weight: 1.0,
            columns: None,
        })
    }

    /// The first `lengths[b]` states of sequence b fixed to `history[b, ..lengths[b]]`
    /// (left-aligned; Algorithm 1 line 19: x_k[:len(h)] ← h).
    /// history: [B, C, obs] with C ≤ horizon, lengths: [B] int64 in [0, C].
    pub fn prefix(history: &Tensor, lengths: &Tensor, horizon: i64) -> Result<Self, NnError> {
        let hs = history.size();
        let [b, c, obs] = hs[..] else {
            return Err(NnError::Invalid(format!(
                "inpaint: history {hs:?} must be [B, C, obs]"
            )));
        };
        if c > horizon || lengths.size() != [b] {
            return Err(NnError::Invalid(format!(
                "inpaint: history {hs:?} needs C ≤ horizon {horizon} and lengths of shape [{b}], \
                 got {:?}",
                lengths.size()
            )));
        }
        let dev = history.device();
        let lengths = lengths.to_device(dev).to_kind(Kind::Int64);
        if b > 0 && (lengths.min().int64_value(&[]) < 0 || lengths.max().int64_value(&[]) > c) {
            return Err(NnError::Invalid(format!(
                "inpaint: lengths must lie in [0, {c}]"
            )));
        }
        let pad = Tensor::zeros([b, horizon - c, obs], (history.kind(), dev));
        let values = Tensor::cat(&[history, &pad], 1);
        let pos = Tensor::arange(horizon, (Kind::Int64, dev)).unsqueeze(0);
        let mask = pos.lt_tensor(&lengths.unsqueeze(1));
        Self::new(values, &mask)
    }

    /// DD's conditioning {0: s}: the first state fixed. s: [B, obs].
    pub fn first_state(s: &Tensor, horizon: i64) -> Result<Self, NnError> {
        let b = s.size()[0];
        Self::prefix(
            &s.unsqueeze(1),
            &Tensor::ones([b], (Kind::Int64, s.device())),
            horizon,
        )
    }

    /// x: [B, H, obs] -> x with the conditioned states replaced.
    pub fn apply(&self, x: &Tensor) -> Tensor {
        self.values
            .to_kind(x.kind())
            .where_self(&self.full_mask(), x)
    }

    /// This conditioning on the first `cols` columns of each row only: the rows of a plan that
    /// also holds actions (`[s, a]`), whose history states are known and actions free. The
    /// actions of the current row (the last conditioned one, a_t) get loss weight
    /// `action_weight` (Diffuser weighs a_0 ×10). cols in 1..=width.
    pub fn states_only(mut self, cols: i64, action_weight: f64) -> Result<Self, NnError> {
        let width = self.values.size()[2];
        if !(1..=width).contains(&cols) {
            return Err(NnError::Invalid(format!(
                "inpaint: {cols} state columns of rows {width} wide"
            )));
        }
        self.columns = Some((cols, action_weight));
        Ok(self)
    }

    /// 1 at the columns a conditioned row fixes: [1, 1, width] (all of them without
    /// [`Self::states_only`]).
    fn column_mask(&self) -> Option<Tensor> {
        let (cols, _) = self.columns?;
        let width = self.values.size()[2];
        let col = Tensor::arange(width, (Kind::Int64, self.values.device()));
        Some(col.lt(cols).view([1, 1, width]))
    }

    /// [B, H, 1] (whole rows) or [B, H, width] (with [`Self::states_only`]) bool.
    fn full_mask(&self) -> Tensor {
        match self.column_mask() {
            Some(c) => self.mask.logical_and(&c),
            None => self.mask.shallow_clone(),
        }
    }

    /// Loss weights: 0 at conditioned states, 1 elsewhere. -> [B, H, 1] float
    pub fn loss_weight(&self) -> Tensor {
        let free = self.full_mask().logical_not().to_kind(Kind::Float);
        let action_weight = self.columns.map_or(1.0, |(_, w)| w);
        if self.next_weight == 1.0 && action_weight == 1.0 {
            return free;
        }
        // the first free position after a prefix is s_{t+1}, the state the inverse dynamics
        // acts on (DiffuserLite weighs it ×10); a goal further on leaves it where it is
        let h = self.mask.size()[1];
        let first = self.mask.logical_not().to_kind(Kind::Int64).argmax(1, true);
        let pos = Tensor::arange(h, (Kind::Int64, self.mask.device())).view([1, h, 1]);
        let next = pos.eq_tensor(&first).to_kind(Kind::Float);
        let Some(states) = self.column_mask() else {
            return &free + next * &free * (self.next_weight - 1.0);
        };
        let states = states.to_kind(Kind::Float);
        let actions = 1.0 - &states;
        // the current row: the one before s_{t+1}, where the plan's a_t is
        let current = pos.eq_tensor(&(&first - 1)).to_kind(Kind::Float);
        &free
            + next * &states * &free * (self.next_weight - 1.0)
            + current * actions * &free * (action_weight - 1.0)
    }

    /// This conditioning with state `goal[b]` also fixed at position `pos[b]` of sequence b
    /// (the end point a coarser plan sets for a finer one).
    /// goal: [B, obs], pos: [B] int64 in [0, H).
    pub fn with_goal(mut self, goal: &Tensor, pos: &Tensor) -> Result<Self, NnError> {
        let [b, h, obs] = self.values.size()[..] else {
            return Err(NnError::Invalid(
                "inpaint: values must be [B, H, obs]".into(),
            ));
        };
        if goal.size() != [b, obs] || pos.size() != [b] {
            return Err(NnError::Invalid(format!(
                "inpaint: goal {:?} must be [{b}, {obs}] and positions {:?} [{b}]",
                goal.size(),
                pos.size()
            )));
        }
        let dev = self.values.device();
        let pos = pos.to_device(dev).to_kind(Kind::Int64);
        if b > 0 && (pos.min().int64_value(&[]) < 0 || pos.max().int64_value(&[]) >= h) {
            return Err(NnError::Invalid(format!(
                "inpaint: goal positions must lie in [0, {h})"
            )));
        }
        let index = pos.view([b, 1, 1]).expand([b, 1, obs], false);
        let goal = goal.to_device(dev).to_kind(self.values.kind()).unsqueeze(1);
        self.values = self.values.scatter(1, &index, &goal);
        let at = Tensor::arange(h, (Kind::Int64, dev))
            .unsqueeze(0)
            .eq_tensor(&pos.unsqueeze(1))
            .unsqueeze(-1);
        self.mask = self.mask.logical_or(&at);
        Ok(self)
    }

    /// This conditioning with the first free position's loss weighted `w` (the others 1).
    pub fn with_next_weight(mut self, w: f64) -> Self {
        self.next_weight = w;
        self
    }

    /// [B, H, 1] bool: the conditioned rows (all their columns, or the state columns with
    /// [`Self::states_only`]).
    pub fn mask(&self) -> &Tensor {
        &self.mask
    }

    fn check(&self, shape: &[i64; 3]) -> Result<(), NnError> {
        if self.values.size() != shape {
            return Err(NnError::Invalid(format!(
                "inpaint: values of shape {:?}, sampling {shape:?}",
                self.values.size()
            )));
        }
        Ok(())
    }
}
