//! Behaviour cloning: a deterministic actor π(s) = mid + half · tanh(MLP(s)) (TD3's actor,
//! [`crate::actor::Actor`]) fitted to a dataset's actions by mean squared error. It is how D4RL
//! made the Adroit `cloned` data: rollouts of a behaviour-cloned policy mixed 50/50 with the
//! demonstrations (reference-facts.md, "Datasets"); `d3d collect --mix RUN/policy.safetensors,
//! expert` does the same with a BC run of d3d. Defaults (`paper`): CORL's BC
//! (`any_percent_bc.py`: 256-256 ReLU, tanh · max_action, Adam lr 3e-4, batch 256, 1M steps),
//! without its state normalisation, so the result is a plain actor file that `d3d eval
//! --policy` and `d3d collect --policy` load like a TD3 one.
//!
//! A run folder holds `config.toml` ([`BcConfig`], `algo = "bc"`), `metrics.jsonl` (`step`,
//! `loss/action` (mean over the logging interval), `time/it_per_sec`) and at every checkpoint
//! `policy.safetensors` + `policy.json` ([`PolicyMeta`], `step` = the optimizer steps),
//! `optim.safetensors` (Adam's moments) and `state.json` (step and the sampling RNG), each
//! written atomically, `state.json` last ([`RunFolder`]). Mini-batches are drawn uniformly over
//! the transitions from a seeded stream, so a resumed run repeats the uninterrupted one (same
//! device and thread count).

use std::path::Path;
use std::time::Instant;

use d3d_core::dataset::Dataset;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Module};
use tch::{Device, Tensor};

use crate::actor::Actor;
use crate::adam::Adam;
use crate::checkpoint;
use crate::d3d::Preset;
use crate::policy::{read_meta, write_meta, PolicyMeta};
use crate::run::RunFolder;
use crate::training::{run_err, uniform_rows, ControlFlow, TrainError};
use crate::NnError;

/// The `algo` tag of a BC run folder's `config.toml`.
pub const ALGO: &str = "bc";
/// The run's config file.
pub const CONFIG_FILE: &str = "config.toml";
/// The policy a BC run makes (and `policy.json` beside it).
pub const POLICY_FILE: &str = "policy.safetensors";
const OPTIM_FILE: &str = "optim.safetensors";

/// A BC run's settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcConfig {
    /// Gymnasium ID of the task.
    pub env: String,
    pub preset: Preset,
    pub seed: u64,
    /// Hidden layer widths.
    pub hidden: Vec<i64>,
    /// Adam's learning rate.
    pub lr: f64,
    pub batch_size: usize,
    pub train_steps: usize,
    /// Steps between metrics lines.
    pub log_every: usize,
    /// Steps between checkpoints.
    pub checkpoint_every: usize,
}

impl BcConfig {
    /// `paper`: CORL's BC; `cpu`: the same network, 100k steps (about a minute on one thread:
    /// BC is cheap); `tiny`: tests.
    pub fn preset(preset: Preset, env: &str) -> Self {
        let (hidden, batch_size, train_steps, log_every, checkpoint_every) = match preset {
            Preset::Paper => (vec![256, 256], 256, 1_000_000, 1000, 50_000),
            Preset::Cpu => (vec![256, 256], 256, 100_000, 1000, 10_000),
            Preset::Tiny => (vec![32, 32], 64, 200, 20, 100),
        };
        Self {
            env: env.to_string(),
            preset,
            seed: 0,
            hidden,
            lr: 3e-4,
            batch_size,
            train_steps,
            log_every,
            checkpoint_every,
        }
    }

    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |m: &str| Err(NnError::Invalid(m.to_string()));
        use crate::limits::{at_most, BATCH, DEPTH, WIDTH};
        at_most("hidden layers", self.hidden.len(), DEPTH)?;
        for h in &self.hidden {
            at_most("hidden", (*h).max(0) as usize, WIDTH)?;
        }
        at_most("batch_size", self.batch_size, BATCH)?;
        if self.hidden.is_empty() || self.hidden.iter().any(|h| *h < 1) {
            return bad("hidden must list at least one positive width");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr must be a positive number");
        }
        if self.batch_size == 0 || self.train_steps == 0 {
            return bad("batch_size and train_steps must be at least 1");
        }
        Ok(())
    }
}

/// Reads a BC run's `config.toml`.
pub fn read_config(dir: &Path) -> Result<BcConfig, TrainError> {
    let path = dir.join(CONFIG_FILE);
    let text =
        std::fs::read_to_string(&path).map_err(|e| run_err(&path, format!("cannot read ({e})")))?;
    let cfg: BcConfig = crate::run::parse_config(&text)
        .map_err(|e| run_err(&path, format!("not a BC config ({e})")))?;
    cfg.validate().map_err(|e| run_err(&path, e))?;
    Ok(cfg)
}

/// What the progress callback sees after every step.
#[derive(Debug, Clone, Default)]
pub struct BcProgress {
    pub step: usize,
    pub total: usize,
    pub loss: f64,
}

/// The actor being trained, with its optimizer.
pub struct BcModel {
    pub meta: PolicyMeta,
    vs: nn::VarStore,
    actor: Actor,
    opt: Adam,
}

impl BcModel {
    fn new(cfg: &BcConfig, meta: PolicyMeta, device: Device) -> Self {
        tch::manual_seed(cfg.seed as i64);
        let vs = nn::VarStore::new(device);
        let actor = Actor::new(
            vs.root() / "pi",
            meta.obs_dim,
            &meta.action_low,
            &meta.action_high,
            &cfg.hidden,
        );
        let opt = Adam::new(&vs, |_, _| false);
        Self {
            meta,
            vs,
            actor,
            opt,
        }
    }

    /// Optimizer steps taken.
    pub fn step(&self) -> usize {
        self.meta.step
    }

    /// One Adam step on the action MSE of a batch (obs [B, obs_dim], actions [B, act_dim]).
    fn train_step(&mut self, obs: &Tensor, actions: &Tensor, lr: f64) -> f64 {
        let loss = self
            .actor
            .forward(obs)
            .mse_loss(actions, tch::Reduction::Mean);
        self.opt.zero_grad();
        loss.backward();
        self.opt.step(lr, 0.0, None);
        self.meta.step += 1;
        loss.double_value(&[])
    }

    /// The action MSE over all of `obs`/`actions`, without gradients.
    pub fn loss(&self, obs: &Tensor, actions: &Tensor) -> f64 {
        tch::no_grad(|| {
            self.actor
                .forward(obs)
                .mse_loss(actions, tch::Reduction::Mean)
                .double_value(&[])
        })
    }

    /// Writes `policy.safetensors`, `policy.json` and `optim.safetensors` into `dir`.
    fn save(&self, dir: &Path) -> Result<(), NnError> {
        let weights = dir.join(POLICY_FILE);
        checkpoint::save(&weights, &[("actor", &self.vs)])?;
        checkpoint::write_tensors(&dir.join(OPTIM_FILE), &self.opt.named())?;
        write_meta(&weights, &self.meta)
    }

    /// The saved policy and optimizer of `dir`.
    fn load(cfg: &BcConfig, dir: &Path, device: Device) -> Result<Self, NnError> {
        let weights = checkpoint::file(dir, POLICY_FILE);
        let mut m = Self::new(cfg, read_meta(&weights)?, device);
        checkpoint::load(&weights, &mut [("actor", &mut m.vs)])?;
        m.opt
            .load(&checkpoint::file(dir, OPTIM_FILE), m.meta.step)?;
        Ok(m)
    }
}

/// The dataset's observations and actions as [N, dim] tensors on `device`.
pub fn data_tensors(ds: &Dataset, device: Device) -> (Tensor, Tensor) {
    let n = ds.len() as i64;
    let obs = Tensor::from_slice(&ds.observations)
        .view([n, ds.obs_dim as i64])
        .to_device(device);
    let act = Tensor::from_slice(&ds.actions)
        .view([n, ds.act_dim as i64])
        .to_device(device);
    (obs, act)
}

/// Trains BC on `ds` into `dir` (continuing its last checkpoint when `resume`; `cfg` may then
/// change `train_steps` only). `meta` describes the policy (env, dims, bounds); its `step`,
/// `seed` and `hidden` are set here. Returns the trained model.
pub fn train_bc(
    cfg: &BcConfig,
    meta: PolicyMeta,
    ds: &Dataset,
    dir: &Path,
    resume: bool,
    device: Device,
    on_progress: &mut dyn FnMut(&BcProgress) -> ControlFlow<()>,
) -> Result<BcModel, TrainError> {
    cfg.validate()?;
    if ds.is_empty() || ds.obs_dim != meta.obs_dim || ds.act_dim != meta.act_dim {
        return Err(TrainError::Nn(NnError::Invalid(format!(
            "BC needs a non-empty dataset of {}/{} obs/act dims, got {} transitions of {}/{}",
            meta.obs_dim,
            meta.act_dim,
            ds.len(),
            ds.obs_dim,
            ds.act_dim
        ))));
    }
    let run = RunFolder::create(dir, CONFIG_FILE)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xbc00_0000);
    let mut model = if run.resumable(resume) {
        let saved = read_config(dir)?;
        if saved
            != (BcConfig {
                train_steps: saved.train_steps,
                ..cfg.clone()
            })
        {
            return Err(run.different_run(&saved.env, saved.seed));
        }
        let model = BcModel::load(cfg, dir, device)?;
        rng = run.resume_rng(model.step())?;
        model
    } else {
        run.start_fresh(resume)?;
        let meta = PolicyMeta {
            step: 0,
            seed: cfg.seed,
            hidden: cfg.hidden.clone(),
            eval_return: None,
            ..meta
        };
        BcModel::new(cfg, meta, device)
    };
    run.write_config(ALGO, cfg)?;
    let (obs, act) = data_tensors(ds, device);
    let n = ds.len();
    let (mut sum, mut n_sum) = (0.0, 0usize);
    let mut t_log = Instant::now();
    while model.step() < cfg.train_steps {
        let idx = uniform_rows(&mut rng, n, cfg.batch_size, device);
        let loss = model.train_step(
            &obs.index_select(0, &idx),
            &act.index_select(0, &idx),
            cfg.lr,
        );
        sum += loss;
        n_sum += 1;
        let step = model.step();
        let last = step == cfg.train_steps;
        if step.is_multiple_of(cfg.log_every.max(1)) || last {
            let secs = t_log.elapsed().as_secs_f64();
            run.log(&serde_json::json!({
                "step": step,
                "loss/action": sum / n_sum as f64,
                "time/it_per_sec": n_sum as f64 / secs.max(1e-9),
            }))?;
            (sum, n_sum) = (0.0, 0);
            t_log = Instant::now();
        }
        let checkpointed = step.is_multiple_of(cfg.checkpoint_every.max(1)) || last;
        if checkpointed {
            run.checkpoint(step, &rng, |stage| model.save(stage))?;
        }
        let flow = on_progress(&BcProgress {
            step,
            total: cfg.train_steps,
            loss,
        });
        if flow.is_break() && !last {
            return Err(run.interrupt(step, checkpointed, &rng, |stage| model.save(stage)));
        }
    }
    Ok(model)
}

/// The action MSE of the policy in `dir` over a whole dataset (for reports and tests).
pub fn dataset_loss(dir: &Path, ds: &Dataset, device: Device) -> Result<f64, TrainError> {
    let cfg = read_config(dir)?;
    let model = BcModel::load(&cfg, dir, device)?;
    let (obs, act) = data_tensors(ds, device);
    Ok(model.loss(&obs, &act))
}
