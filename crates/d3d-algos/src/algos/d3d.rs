//! D3D (the paper's method, §III): a return-conditioned diffusion planner over states with
//! inverse dynamics, trained offline (eq. 8), evaluated with Algorithm 1's `iterative` and
//! `direct` estimation of dropped states (or `hold`). Networks and training: d3d-nn's
//! `d3d` and `d3d_train`; Algorithm 1: d3d-core's `planning`.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::Path;

use d3d_core::planning::{D3dAgent, Planner};
use d3d_core::sequence::{narrow_dims, NormalizerKind};
use d3d_core::{Agent, Dataset, Estimation};
use d3d_nn::d3d::{read_config, D3dConfig, D3dModel, DiffusionPlanner};
use d3d_nn::d3d_train::train_d3d;
use d3d_nn::diffusion::Prediction;
use d3d_nn::Preset;

use crate::algorithm::{Algo, Algorithm, TrainProgress, TrainRequest, TrainSummary};
use crate::config::{config_file_methods, plain_run_config, resolve_config};
use crate::evaluate::{EnvRule, EvalAgent, LoadOptions, LoadedAgent};
use crate::{Context, Result};

/// The registered D3D.
pub struct D3d;
pub static D3D: D3d = D3d;

plain_run_config!(
    D3dConfig,
    "D3D",
    |p: Preset, env| p.config(env),
    read_config
);

impl Algorithm for D3d {
    fn algo(&self) -> Algo {
        Algo::D3d
    }
    fn name(&self) -> &'static str {
        "D3D"
    }
    fn tag(&self) -> &'static str {
        d3d_nn::d3d::ALGO
    }

    config_file_methods!(D3dConfig);

    fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(&TrainProgress) -> ControlFlow<()>,
        warn: &mut dyn FnMut(&str),
    ) -> Result<TrainSummary> {
        let cfg: D3dConfig =
            resolve_config(self.tag(), &req.spec.id, req.out, req.resume, &req.config)?;
        if cfg.normalizer == NormalizerKind::Cdf && cfg.prediction == Prediction::Epsilon {
            if let Some(w) = narrow_dims_warning(req.dataset_path, req.dataset) {
                warn(&w);
            }
        }
        let id = &req.spec.id;
        let model = train_d3d(
            &cfg,
            req.dataset,
            req.out,
            req.resume,
            req.device,
            &mut |p| {
                let message = (p.step.is_multiple_of(50) || p.step == p.total).then(|| {
                    format!(
                        "{id} diffusion {:.4} inverse {:.4}",
                        p.losses.diffusion, p.losses.inverse
                    )
                });
                progress(&TrainProgress {
                    step: p.step,
                    total: p.total,
                    message,
                })
            },
        )
        .context_with(|| format!("--out {}", req.out.display()))?;
        Ok(TrainSummary {
            steps: model.step(),
            line: format!(
                "{id} D3D ({:?} preset, seed {}): {} steps in {}",
                cfg.preset,
                cfg.seed,
                model.step(),
                req.out.display()
            ),
        })
    }

    fn load_agent(&self, dir: &Path, opts: &LoadOptions) -> Result<LoadedAgent> {
        let origin = format!("--run {}", dir.display());
        let mut model = D3dModel::load(dir, opts.device, false).context_with(|| &origin)?;
        if let Some(s) = &opts.sampler {
            model.cfg.sampler.sampler = s.clone();
        }
        if let Some(w) = opts.warm_start {
            model.cfg.sampler.warm_start = w;
        }
        model
            .cfg
            .validate()
            .context_with(|| "--sampler/--warm-start")?;
        let sampler = model.cfg.sampler.clone();
        let (env, dims) = (
            model.cfg.env.clone(),
            (model.meta.obs_dim, model.meta.act_dim),
        );
        let mut planner = DiffusionPlanner::new(model);
        if let Some(r) = opts.target_return {
            planner = planner
                .with_target_return(r)
                .context_with(|| "--target-return")?;
        }
        if let Some(c) = opts.history {
            planner = planner.with_history(c).context_with(|| "--history")?;
        }
        let history = planner.history();
        let target_return = planner.target_return;
        let warm = sampler
            .warm_start
            .map_or("off".into(), |w| format!("{}:{}", w.k0, w.steps));
        let mut extra = BTreeMap::new();
        extra.insert("run".into(), dir.display().to_string().into());
        extra.insert("target_return".into(), target_return.into());
        extra.insert("history".into(), history.into());
        extra.insert("sampler".into(), sampler.sampler.to_string().into());
        extra.insert(
            "warm_start".into(),
            serde_json::to_value(sampler.warm_start).unwrap_or_default(),
        );
        Ok(LoadedAgent {
            algo: self.tag().into(),
            name: self.name().into(),
            summary: format!(
                "D3D run {}, target return {target_return}, history {history}, sampler {} (warm start {warm})",
                dir.display(),
                sampler.sampler
            ),
            origin,
            env_rule: EnvRule::Run { env },
            dims: Some(dims),
            use_contact_forces: None,
            extra,
            agent: Box::new(D3dEval(D3dAgent::new(planner, Estimation::Iterative)?)),
        })
    }
}

/// Algorithm 1 over the diffusion planner, one estimation mode per setting.
struct D3dEval(D3dAgent<DiffusionPlanner>);

impl EvalAgent for D3dEval {
    fn estimations(&self) -> &[Estimation] {
        &Estimation::ALL
    }

    fn set_action_bounds(&mut self, low: &[f32], high: &[f32]) {
        self.0.planner.action_bounds = Some((low.to_vec(), high.to_vec()));
    }

    fn setting(&mut self, estimation: Estimation, seed: u64) -> Result<()> {
        self.0.estimation = estimation;
        // the sampler's noise comes from libtorch's generator, seeded per setting
        tch::manual_seed(seed as i64);
        Ok(())
    }

    fn agent(&mut self) -> &mut dyn Agent {
        &mut self.0
    }
}

/// Dimensions the `cdf` normalizer stretches from a tiny range over most of [−1, 1]
/// ([`narrow_dims`]: central 90% within 5% of the range): a warning naming them, for an
/// ε-predicting model.
fn narrow_dims_warning(path: &Path, ds: &Dataset) -> Option<String> {
    let narrow = narrow_dims(&ds.observations, ds.obs_dim, 0.05);
    if narrow.is_empty() {
        return None;
    }
    let dims: Vec<String> = narrow
        .iter()
        .map(|(j, share)| format!("{j} ({:.1}%)", 100.0 * share))
        .collect();
    Some(format!(
        "--dataset {}: 90% of the values of dims {} lie in under 5% of their range; the `cdf` \
         normalizer stretches them (and their jitter) over most of [-1, 1], which made our \
         ε-predicting Walker2d expert model plan worse than holding the state; \
         `prediction = \"x0\"` in a --config fixed that (docs/notes/d3d-walker2d-diagnosis.md)",
        path.display(),
        dims.join(", ")
    ))
}
