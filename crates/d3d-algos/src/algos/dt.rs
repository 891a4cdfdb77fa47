//! Decision Transformer (Chen et al. 2021, CORL's defaults) and DeFog (Hu et al. 2023: DT
//! with a drop-span embedding, trained on randomly dropped frames, then fine-tuned): one
//! config type, told apart by `drop_span_embedding`. Both see the last received observation
//! at a dropped frame (DeFog also the span); the return-to-go falls only by the rewards
//! delivered. Networks and training: d3d-nn's `dt` and `dt_train`.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::Path;

use d3d_core::Agent;
use d3d_nn::dt::{DtAgent, DtConfig, DtModel};
use d3d_nn::dt_train::train_dt;
use d3d_nn::Preset;

use crate::algorithm::{Algo, Algorithm, TrainProgress, TrainRequest, TrainSummary};
use crate::config::{config_file_methods, resolve_config, run_config_fields, RunConfig};
use crate::evaluate::{EnvRule, EvalAgent, LoadOptions, LoadedAgent};
use crate::{Context, Result};

/// DT (`defog: false`) or DeFog (`defog: true`).
pub struct Dt {
    defog: bool,
}
pub static DT: Dt = Dt { defog: false };
pub static DEFOG: Dt = Dt { defog: true };

impl RunConfig for DtConfig {
    const WHAT: &'static str = "DT/DeFog";
    run_config_fields!();
    fn total_steps(&self) -> usize {
        self.train_steps + self.finetune_steps
    }
    fn from_preset(preset: Preset, env: &str, tag: &str) -> Self {
        DtConfig::preset(preset, env, tag == d3d_nn::dt::ALGO_DEFOG)
    }
    fn read_run(dir: &Path) -> Result<Self> {
        Ok(d3d_nn::dt_train::read_config(dir)?)
    }
    fn check(&self, tag: &str) -> Result<()> {
        crate::ensure!(
            self.algo() == tag,
            "drop_span_embedding = {} does not make a {} model",
            self.drop_span_embedding,
            if tag == d3d_nn::dt::ALGO_DEFOG {
                "DeFog"
            } else {
                "DT"
            }
        );
        Ok(self.validate()?)
    }
}

impl Algorithm for Dt {
    fn algo(&self) -> Algo {
        if self.defog {
            Algo::Defog
        } else {
            Algo::Dt
        }
    }
    fn name(&self) -> &'static str {
        if self.defog {
            "DeFog"
        } else {
            "DT"
        }
    }
    fn tag(&self) -> &'static str {
        if self.defog {
            d3d_nn::dt::ALGO_DEFOG
        } else {
            d3d_nn::dt::ALGO_DT
        }
    }

    config_file_methods!(DtConfig);

    fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(&TrainProgress) -> ControlFlow<()>,
        _warn: &mut dyn FnMut(&str),
    ) -> Result<TrainSummary> {
        let cfg: DtConfig =
            resolve_config(self.tag(), &req.spec.id, req.out, req.resume, &req.config)?;
        let (id, name) = (&req.spec.id, self.name());
        let model = train_dt(
            &cfg,
            req.dataset,
            req.out,
            req.resume,
            req.device,
            &mut |p| {
                let message = (p.step.is_multiple_of(50) || p.step == p.total).then(|| {
                    let phase = if p.finetuning { " fine-tuning" } else { "" };
                    format!("{id}{phase} action loss {:.4}", p.loss)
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
                "{id} {name} ({:?} preset, seed {}): {} steps ({} + {} fine-tuning) in {}",
                cfg.preset,
                cfg.seed,
                model.step(),
                cfg.train_steps,
                cfg.finetune_steps,
                req.out.display()
            ),
        })
    }

    fn load_agent(&self, dir: &Path, opts: &LoadOptions) -> Result<LoadedAgent> {
        let origin = format!("--run {}", dir.display());
        opts.no_planner_options(format!(
            "the {} run in {} conditions on its config's target_return",
            self.name(),
            dir.display()
        ))?;
        let model = DtModel::load(dir, opts.device, false).context_with(|| &origin)?;
        let (env, dims) = (
            model.cfg.env.clone(),
            (model.meta.obs_dim, model.meta.act_dim),
        );
        let target_return = model.cfg.target_return;
        let mut extra = BTreeMap::new();
        extra.insert("run".into(), dir.display().to_string().into());
        extra.insert("target_return".into(), target_return.into());
        Ok(LoadedAgent {
            algo: self.tag().into(),
            name: self.name().into(),
            summary: format!(
                "{} run {}, target return {target_return}",
                self.name(),
                dir.display()
            ),
            origin,
            env_rule: EnvRule::Run { env },
            dims: Some(dims),
            use_contact_forces: None,
            extra,
            agent: Box::new(DtEval(DtAgent::new(model))),
        })
    }
}

/// The DT / DeFog agent (deterministic; it holds the last observation itself).
struct DtEval(DtAgent);

impl EvalAgent for DtEval {
    fn reads_rewards(&self) -> bool {
        true
    }

    fn agent(&mut self) -> &mut dyn Agent {
        &mut self.0
    }
}
