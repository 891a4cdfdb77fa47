//! Offline DT / DeFog training ([`crate::dt`]) into a run folder, the same layout and habits as
//! [`crate::d3d_train`]: `config.toml` (the [`DtConfig`]), `metrics.jsonl` (`step`, `phase`
//! (`train` / `finetune`), `loss/action`, `lr`, `time/it_per_sec`, means over the logging
//! interval), and at every checkpoint `model.safetensors`, `optim.safetensors` (AdamW moments),
//! `model.json` (normalizer, step, phase) and `state.json` (step and the data-sampling RNG),
//! each written atomically, `state.json` last. DeFog runs `train_steps` with masking, then
//! [`DtModel::finetune_freeze`] and `finetune_steps` more (DT: `finetune_steps` = 0). `resume`
//! continues from the last checkpoint; dropout of step i is drawn after
//! `tch::manual_seed(f(seed, i))` and DeFog's masks are keyed by their period, so a resumed run
//! repeats the uninterrupted one (same device and thread count).

use std::path::Path;
use std::time::Instant;

use d3d_core::dataset::Dataset;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::Device;

use crate::dt::{DtConfig, DtData, DtModel, CONFIG_FILE};
use crate::run::RunFolder;
use crate::training::{run_err, ControlFlow, TrainError};

/// What the progress callback sees after every step.
#[derive(Debug, Clone, Default)]
pub struct DtProgress {
    pub step: usize,
    /// Training plus fine-tuning steps.
    pub total: usize,
    pub loss: f64,
    pub finetuning: bool,
    pub it_per_sec: f64,
}

/// The libtorch seed of training step `step` (dropout).
fn step_seed(seed: u64, step: usize) -> i64 {
    crate::training::step_seed(0xD1B5_4A32_D192_ED03, seed, step)
}

/// Reads a DT / DeFog run's `config.toml`.
pub fn read_config(dir: &Path) -> Result<DtConfig, TrainError> {
    let path = dir.join(CONFIG_FILE);
    let text =
        std::fs::read_to_string(&path).map_err(|e| run_err(&path, format!("cannot read ({e})")))?;
    crate::run::parse_config(&text)
        .map_err(|e| run_err(&path, format!("not a DT/DeFog config ({e})")))
}

/// Trains DT / DeFog on `ds` into `dir` (continuing its last checkpoint when `resume`; `cfg`
/// may then change `train_steps` / `finetune_steps` only). Returns the trained model.
pub fn train_dt(
    cfg: &DtConfig,
    ds: &Dataset,
    dir: &Path,
    resume: bool,
    device: Device,
    on_progress: &mut dyn FnMut(&DtProgress) -> ControlFlow<()>,
) -> Result<DtModel, TrainError> {
    cfg.validate()?;
    let run = RunFolder::create(dir, CONFIG_FILE)?;
    let data = DtData::new(ds, cfg, device)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xd7d7_0000);
    let mut model = if run.resumable(resume) {
        let saved = read_config(dir)?;
        let same = DtConfig {
            train_steps: cfg.train_steps,
            finetune_steps: cfg.finetune_steps,
            ..saved.clone()
        };
        if &same != cfg {
            return Err(run.different_run(&saved.env, saved.seed));
        }
        let model = DtModel::load(dir, device, true)?;
        let fresh = data.meta();
        if model.meta.obs_dim != fresh.obs_dim
            || model.meta.act_dim != fresh.act_dim
            || model.meta.state_mean != fresh.state_mean
            || model.meta.state_std != fresh.state_std
        {
            return Err(run_err(
                dir,
                "the run was trained on another dataset (its state normalizer differs); \
                 resume it with its own --dataset",
            ));
        }
        if model.meta.finetuning && cfg.train_steps != saved.train_steps {
            return Err(run_err(
                &run.config,
                format!(
                    "the run is fine-tuning already (step {} of {} + {}); its masked-training \
                     steps cannot change now",
                    model.step(),
                    saved.train_steps,
                    saved.finetune_steps
                ),
            ));
        }
        rng = run.resume_rng(model.step())?;
        model
    } else {
        run.start_fresh(resume)?;
        DtModel::new(cfg, data.meta(), device)?
    };
    model.cfg.train_steps = cfg.train_steps;
    model.cfg.finetune_steps = cfg.finetune_steps;
    run.write_config(cfg.algo(), cfg)?;
    let total = cfg.train_steps + cfg.finetune_steps;
    let (mut sum, mut n_sum) = (0.0, 0usize);
    let mut t_log = Instant::now();
    let mut progress = DtProgress {
        step: model.step(),
        total,
        finetuning: model.meta.finetuning,
        ..Default::default()
    };
    while model.step() < total {
        if model.step() >= cfg.train_steps && !model.meta.finetuning {
            if cfg.finetune_steps == 0 {
                break;
            }
            model.finetune_freeze()?;
        }
        tch::manual_seed(step_seed(cfg.seed, model.step()));
        let batch = data.sample(&mut rng, cfg.batch_size);
        let lr = model.current_lr();
        let loss = model.train_step(&batch)?;
        sum += loss;
        n_sum += 1;
        let step = model.step();
        let last = step == total;
        progress.step = step;
        progress.loss = loss;
        progress.finetuning = model.meta.finetuning;
        if step.is_multiple_of(cfg.log_every.max(1)) || last {
            let dt = t_log.elapsed().as_secs_f64();
            progress.it_per_sec = n_sum as f64 / dt.max(1e-9);
            run.log(&serde_json::json!({
                    "step": step,
                    "phase": if model.meta.finetuning { "finetune" } else { "train" },
                    "loss/action": sum / n_sum as f64,
                    "lr": lr,
                    "time/it_per_sec": progress.it_per_sec,
            }))?;
            sum = 0.0;
            n_sum = 0;
            t_log = Instant::now();
        }
        let checkpointed = step.is_multiple_of(cfg.checkpoint_every.max(1)) || last;
        if checkpointed {
            run.checkpoint(step, &rng, |stage| model.save(stage))?;
        }
        if on_progress(&progress).is_break() && !last {
            return Err(run.interrupt(step, checkpointed, &rng, |stage| model.save(stage)));
        }
    }
    Ok(model)
}
