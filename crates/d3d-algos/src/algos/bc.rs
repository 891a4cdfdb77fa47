//! Behaviour cloning (CORL's BC): an MLP actor fitted to the dataset's actions, the policy
//! behind D4RL's Adroit `cloned` data. Its run folder's `policy.safetensors` is a policy file
//! for `d3d eval --policy` / `d3d collect --policy`; evaluated, it sees the last received
//! observation at a dropped frame. Network and training: d3d-nn's `bc`.

use std::path::Path;

use d3d_nn::bc::{train_bc, BcConfig};
use d3d_nn::policy::PolicyMeta;
use d3d_nn::Preset;

use crate::algorithm::{Algo, Algorithm, ConfigChoice, TrainProgress, TrainRequest, TrainSummary};
use crate::config::{resolve_config, run_config_fields, same_config, RunConfig};
use crate::evaluate::{LoadOptions, LoadedAgent};
use crate::{Context, Result};

/// The registered BC.
pub struct Bc;
pub static BC: Bc = Bc;

impl RunConfig for BcConfig {
    const WHAT: &'static str = "BC";
    run_config_fields!();
    fn from_preset(preset: Preset, env: &str, _tag: &str) -> Self {
        BcConfig::preset(preset, env)
    }
    fn read_run(dir: &Path) -> Result<Self> {
        Ok(d3d_nn::bc::read_config(dir)?)
    }
    fn check(&self, _tag: &str) -> Result<()> {
        Ok(self.validate()?)
    }
}

impl Algorithm for Bc {
    fn algo(&self) -> Algo {
        Algo::Bc
    }
    fn name(&self) -> &'static str {
        "BC"
    }
    fn tag(&self) -> &'static str {
        d3d_nn::bc::ALGO
    }

    fn check_config_file(&self, env: &str, path: &Path) -> Result<()> {
        crate::config::read_config_file::<BcConfig>(self.tag(), env, path).map(drop)
    }

    fn run_has_config(&self, env: &str, dir: &Path, choice: &ConfigChoice) -> Result<bool> {
        same_config::<BcConfig>(self.tag(), env, dir, choice)
    }

    fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(&TrainProgress),
        _warn: &mut dyn FnMut(&str),
    ) -> Result<TrainSummary> {
        let cfg: BcConfig =
            resolve_config(self.tag(), &req.spec.id, req.out, req.resume, &req.config)?;
        let spec = req.spec;
        let meta = PolicyMeta {
            env: spec.id.clone(),
            use_contact_forces: req.use_contact_forces,
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
            hidden: cfg.hidden.clone(),
            action_low: spec.action_low.clone(),
            action_high: spec.action_high.clone(),
            step: 0,
            seed: cfg.seed,
            eval_return: None,
            command: req.command.clone(),
        };
        let id = &spec.id;
        let model = train_bc(
            &cfg,
            meta,
            req.dataset,
            req.out,
            req.resume,
            req.device,
            &mut |p| {
                let message = (p.step.is_multiple_of(200) || p.step == p.total)
                    .then(|| format!("{id} action loss {:.4}", p.loss));
                progress(&TrainProgress {
                    step: p.step,
                    total: p.total,
                    message,
                });
            },
        )
        .context_with(|| format!("--out {}", req.out.display()))?;
        Ok(TrainSummary {
            steps: model.step(),
            line: format!(
                "{id} BC ({:?} preset, seed {}): {} steps; policy {}",
                cfg.preset,
                cfg.seed,
                model.step(),
                req.out.join(d3d_nn::bc::POLICY_FILE).display()
            ),
        })
    }

    fn load_agent(&self, dir: &Path, opts: &LoadOptions) -> Result<LoadedAgent> {
        opts.no_planner_options(format!("{} is a BC run", dir.display()))?;
        let path = d3d_nn::checkpoint::file(dir, d3d_nn::bc::POLICY_FILE);
        let mut agent =
            LoadedAgent::policy_file(&path, self.tag(), self.name(), "--run", opts.device)?;
        agent
            .extra
            .insert("run".into(), dir.display().to_string().into());
        Ok(agent)
    }
}
