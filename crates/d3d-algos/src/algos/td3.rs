//! TD3 (Fujimoto et al. 2018), trained online (`d3d train-online td3`, d3d-nn's `online`):
//! the paper's TD3 baseline and d3d's data-collection policy. Its run folder keeps a policy
//! file per checkpoint (listed in `checkpoints.jsonl` with its evaluated return); evaluated,
//! the last one still on disk sees the last received observation at a dropped frame.

use std::path::Path;

use crate::algorithm::{Algo, Algorithm, ConfigChoice};
use crate::config::online_methods;
use crate::evaluate::{LoadOptions, LoadedAgent};
use crate::{AlgoError, Context, Result};

/// The registered TD3.
pub struct Td3;
pub static TD3: Td3 = Td3;

impl Algorithm for Td3 {
    fn algo(&self) -> Algo {
        Algo::Td3
    }
    fn name(&self) -> &'static str {
        "TD3"
    }
    fn tag(&self) -> &'static str {
        d3d_nn::online::ALGO
    }
    online_methods!(
        "td3",
        "takes its settings from `d3d train-online td3` flags, not a config file"
    );

    /// `--steps`, resumed or not (`train-online td3` takes no other source).
    fn train_steps(&self, _env: &str, _dir: &Path, choice: &ConfigChoice) -> Result<usize> {
        Ok(choice.steps.unwrap_or(d3d_nn::online::DEFAULT_STEPS))
    }

    fn load_agent(&self, dir: &Path, opts: &LoadOptions) -> Result<LoadedAgent> {
        opts.no_planner_options(format!("{} is a TD3 run", dir.display()))?;
        let records = d3d_nn::online::read_checkpoints(dir)
            .context_with(|| format!("--run {}", dir.display()))?;
        let last = records
            .iter()
            .rev()
            .map(|r| dir.join(&r.file))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                AlgoError::input(format!(
                    "--run {}: no policy checkpoint of the TD3 run is on disk",
                    dir.display()
                ))
            })?;
        let mut agent =
            LoadedAgent::policy_file(&last, self.tag(), self.name(), "--run", opts.device)?;
        agent
            .extra
            .insert("run".into(), dir.display().to_string().into());
        Ok(agent)
    }
}
