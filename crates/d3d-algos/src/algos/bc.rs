//! Behaviour cloning (CORL's BC): an MLP actor fitted to the dataset's actions, the policy
//! behind D4RL's Adroit `cloned` data. Its run folder's `policy.safetensors` is a policy file
//! for `d3d eval --policy` / `d3d collect --policy`; evaluated, it sees the last received
//! observation at a dropped frame. Network and training: d3d-nn's `bc`.

use std::ops::ControlFlow;
use std::path::Path;

use d3d_nn::bc::{train_bc, BcConfig};
use d3d_nn::policy::PolicyMeta;

use crate::algorithm::{Algo, Algorithm, TrainProgress, TrainRequest, TrainSummary};
use crate::config::{config_file_methods, plain_run_config, resolve_config};
use crate::evaluate::{LoadOptions, LoadedAgent};
use crate::{Context, Result};

/// The registered BC.
pub struct Bc;
pub static BC: Bc = Bc;

plain_run_config!(BcConfig, "BC", BcConfig::preset, d3d_nn::bc::read_config);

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

    config_file_methods!(BcConfig);

    fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(&TrainProgress) -> ControlFlow<()>,
        _warn: &mut dyn FnMut(&str),
    ) -> Result<TrainSummary> {
        let cfg: BcConfig =
            resolve_config(self.tag(), &req.spec.id, req.out, req.resume, &req.config)?;
        let id = &req.spec.id;
        let model = train_bc(
            &cfg,
            policy_meta(req, &cfg.hidden, cfg.seed),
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
                })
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
        policy_agent(self, dir, d3d_nn::bc::POLICY_FILE, opts)
    }
}

/// The policy file's metadata for a run of `req` (its task, dims and bounds) whose actor has
/// `hidden` widths (BC and CQL write one).
pub(crate) fn policy_meta(req: &TrainRequest, hidden: &[i64], seed: u64) -> PolicyMeta {
    let spec = req.spec;
    PolicyMeta {
        env: spec.id.clone(),
        use_contact_forces: req.use_contact_forces,
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        hidden: hidden.to_vec(),
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        step: 0,
        seed,
        eval_return: None,
        command: req.command.clone(),
    }
}

/// The agent of a run folder whose policy is the plain actor file `policy` (BC, CQL).
pub(crate) fn policy_agent(
    algo: &dyn Algorithm,
    dir: &Path,
    policy: &str,
    opts: &LoadOptions,
) -> Result<LoadedAgent> {
    opts.no_planner_options(format!("{} is a {} run", dir.display(), algo.name()))?;
    let path = d3d_nn::checkpoint::file(dir, policy);
    let mut agent = LoadedAgent::policy_file(&path, algo.tag(), algo.name(), "--run", opts.device)?;
    agent
        .extra
        .insert("run".into(), dir.display().to_string().into());
    Ok(agent)
}
