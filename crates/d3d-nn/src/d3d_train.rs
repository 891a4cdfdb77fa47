//! Offline D3D training (paper §III-B, eq. (8); [`crate::d3d`]) into a run folder:
//! `config.toml` (the [`D3dConfig`]), `metrics.jsonl` (`step`, `loss/diffusion`,
//! `loss/inverse`, `time/it_per_sec`, means over the logging interval), and at every checkpoint
//! `model.safetensors` (weights + EMA), `optim.safetensors` (Adam moments), `model.json`
//! (normalizer, return scale, step) and `state.json` (step and the data-sampling RNG), each
//! written atomically, `state.json` last. `resume` continues from the last checkpoint; the
//! diffusion noise of step i is drawn after `tch::manual_seed(f(seed, i))`, so a resumed run
//! repeats the uninterrupted one (on the same device and thread count).

use std::path::Path;
use std::time::Instant;

use d3d_core::dataset::Dataset;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::Device;

use crate::d3d::{read_config, D3dConfig, D3dModel, Losses, TrainData, CONFIG_FILE};
use crate::run::RunFolder;
use crate::training::{run_err, ControlFlow, TrainError};

/// What the progress callback sees after every step.
#[derive(Debug, Clone, Default)]
pub struct TrainProgress {
    pub step: usize,
    pub total: usize,
    pub losses: Losses,
    pub it_per_sec: f64,
}

/// The libtorch seed of training step `step` (diffusion steps, noise, condition dropout).
fn step_seed(seed: u64, step: usize) -> i64 {
    crate::training::step_seed(0x9E37_79B9_7F4A_7C15, seed, step)
}

/// Trains D3D on `ds` into `dir` (continuing its last checkpoint when `resume`; `cfg` may then
/// raise `train_steps`, nothing else may differ). Returns the trained model.
pub fn train_d3d(
    cfg: &D3dConfig,
    ds: &Dataset,
    dir: &Path,
    resume: bool,
    device: Device,
    on_progress: &mut dyn FnMut(&TrainProgress) -> ControlFlow<()>,
) -> Result<D3dModel, TrainError> {
    cfg.validate()?;
    let run = RunFolder::create(dir, CONFIG_FILE)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xd3d0_0000);
    let mut model = if run.resumable(resume) {
        let saved = read_config(dir)?;
        let same = D3dConfig {
            train_steps: cfg.train_steps,
            ..saved.clone()
        };
        if &same != cfg {
            return Err(run.different_run(&saved.env, saved.seed));
        }
        let model = D3dModel::load(dir, device, true)?;
        rng = run.resume_rng(model.step())?;
        model
    } else {
        run.start_fresh(resume)?;
        D3dModel::new(cfg, D3dModel::fit_meta(ds, cfg), device)?
    };
    if model.meta.obs_dim != ds.obs_dim || model.meta.act_dim != ds.act_dim {
        return Err(run_err(
            dir,
            format!(
                "the run's model is for {}/{} obs/act dims, the dataset has {}/{}",
                model.meta.obs_dim, model.meta.act_dim, ds.obs_dim, ds.act_dim
            ),
        ));
    }
    model.cfg.train_steps = cfg.train_steps;
    run.write_config(crate::d3d::ALGO, cfg)?;
    let data = TrainData::new(ds, cfg, &model.meta.normalizer, device)?;

    let mut sum = Losses::default();
    let mut n_sum = 0usize;
    let mut t_log = Instant::now();
    let mut progress = TrainProgress {
        step: model.step(),
        total: cfg.train_steps,
        ..Default::default()
    };
    while model.step() < cfg.train_steps {
        tch::manual_seed(step_seed(cfg.seed, model.step()));
        let batch = data.sample(&mut rng, cfg.batch_size, cfg.history);
        let l = model.train_step(&batch)?;
        sum.diffusion += l.diffusion;
        sum.inverse += l.inverse;
        sum.coarse += l.coarse;
        n_sum += 1;
        let step = model.step();
        let last = step == cfg.train_steps;
        progress.step = step;
        progress.losses = l;
        if step.is_multiple_of(cfg.log_every.max(1)) || last {
            let dt = t_log.elapsed().as_secs_f64();
            progress.it_per_sec = n_sum as f64 / dt.max(1e-9);
            let mut line = serde_json::json!({
                    "step": step,
                    "loss/diffusion": sum.diffusion / n_sum as f64,
                    "loss/inverse": sum.inverse / n_sum as f64,
                    "time/it_per_sec": progress.it_per_sec,
            });
            if cfg.coarse.is_some() {
                line["loss/coarse"] = (sum.coarse / n_sum as f64).into();
            }
            run.log(&line)?;
            sum = Losses::default();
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
