//! RLRD (Bouteiller et al. 2021): DC/AC trained online on the delay-augmented state
//! (`d3d train-online rlrd`, d3d-nn's `rlrd`). Evaluated under frame drops, the last policy of
//! its run folder still on disk rebuilds its augmented state from what it is handed: a dropped
//! frame is one step more of observation delay, the last received observation standing.

use std::collections::BTreeMap;
use std::path::Path;

use d3d_core::Agent;
use d3d_nn::rlrd::RlrdAgent;

use crate::algorithm::{Algo, Algorithm, ConfigChoice};
use crate::config::online_methods;
use crate::evaluate::{EnvRule, EvalAgent, LoadOptions, LoadedAgent};
use crate::{AlgoError, Context, Result};

/// The registered RLRD.
pub struct Rlrd;
pub static RLRD: Rlrd = Rlrd;

impl Algorithm for Rlrd {
    fn algo(&self) -> Algo {
        Algo::Rlrd
    }
    fn name(&self) -> &'static str {
        "RLRD"
    }
    fn tag(&self) -> &'static str {
        d3d_nn::rlrd::ALGO
    }
    online_methods!(
        "rlrd",
        "trains online; give the file to `d3d train-online rlrd --config`"
    );

    /// `--steps`, else the run's own (resumed), else the preset's.
    fn train_steps(&self, env: &str, dir: &Path, choice: &ConfigChoice) -> Result<usize> {
        if let Some(s) = choice.steps {
            return Ok(s);
        }
        if dir.join("config.toml").is_file() {
            let cfg = d3d_nn::rlrd::read_config(dir)
                .context_with(|| format!("--out {}", dir.display()))?;
            return Ok(cfg.steps);
        }
        let preset = choice.preset.unwrap_or(d3d_nn::Preset::Cpu);
        Ok(d3d_nn::rlrd::RlrdRunConfig::preset(preset, env, 0.0).steps)
    }

    fn load_agent(&self, dir: &Path, opts: &LoadOptions) -> Result<LoadedAgent> {
        opts.no_planner_options(format!("{} is an RLRD run", dir.display()))?;
        let origin = format!("--run {}", dir.display());
        let cfg = d3d_nn::rlrd::read_config(dir).context_with(|| origin.clone())?;
        let records = d3d_nn::rlrd::read_checkpoints(dir).context_with(|| origin.clone())?;
        let (record, file) = records
            .iter()
            .rev()
            .map(|r| (r, dir.join(&r.file)))
            .find(|(_, p)| p.is_file())
            .ok_or_else(|| {
                AlgoError::input(format!(
                    "{origin}: no policy checkpoint of the RLRD run is on disk"
                ))
            })?;
        let agent = RlrdAgent::load(&cfg, &file, opts.device)
            .context_with(|| format!("{origin}: {}", record.file))?;
        let d = &cfg.delays;
        let mut extra = BTreeMap::new();
        extra.insert("run".into(), dir.display().to_string().into());
        extra.insert("policy".into(), file.display().to_string().into());
        extra.insert("train_drop_rate".into(), d.drop_rate.into());
        extra.insert("max_obs_delay".into(), d.max_obs_delay.into());
        extra.insert("max_act_delay".into(), d.max_act_delay.into());
        Ok(LoadedAgent {
            algo: self.tag().into(),
            name: self.name().into(),
            origin: "--run".into(),
            env_rule: EnvRule::Run {
                env: cfg.env.clone(),
            },
            dims: Some(agent.dims()),
            use_contact_forces: cfg.use_contact_forces,
            summary: format!(
                "RLRD run {} (policy at step {}, trained at drop rate {}, observation delays up \
                 to {})",
                dir.display(),
                record.step,
                d.drop_rate,
                d.max_obs_delay
            ),
            extra,
            agent: Box::new(RlrdEval(agent)),
        })
    }
}

/// The RLRD agent, scaled to the env's action bounds once they are known.
struct RlrdEval(RlrdAgent);

impl EvalAgent for RlrdEval {
    fn set_action_bounds(&mut self, low: &[f32], high: &[f32]) {
        self.0.set_action_bounds(low, high);
    }

    fn agent(&mut self) -> &mut dyn Agent {
        &mut self.0
    }
}
