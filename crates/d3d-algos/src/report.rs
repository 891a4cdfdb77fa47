//! The results file of an evaluation under drops (`d3d eval --json`, a sweep cell's
//! `results.json`): one serde type that the evaluator writes and `plot`, the sweep and Python
//! read. Keys are written sorted, one per line, so files diff cleanly.

use std::collections::BTreeMap;
use std::path::Path;

use d3d_core::{Estimation, SettingResult};

use crate::{AlgoError, Result};

/// One evaluation: what ran, under which protocol, and a result per (drop rate, estimation).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalReport {
    /// Gymnasium ID of the task.
    pub env: String,
    /// The algorithm's `algo` tag (`d3d`, `dt`, `defog`, `bc`, `td3`), or `random`.
    pub algo: String,
    /// The method's name in tables and figure legends (None: the algorithm's).
    #[serde(default)]
    pub label: Option<String>,
    /// The training dataset's name (e.g. `medium-expert`), for titles.
    #[serde(default)]
    pub dataset: Option<String>,
    /// `bernoulli` or `gilbertelliott`.
    #[serde(default)]
    pub drop_model: Option<String>,
    /// Seed of the episodes (episode i uses seed + i) and of the drop pattern.
    #[serde(default)]
    pub seed: Option<u64>,
    /// Episodes per setting.
    #[serde(default)]
    pub episodes: Option<usize>,
    /// `MKL_CBWR` during the evaluation (None: unpinned, or a file from before the key).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mkl_cbwr: Option<String>,
    /// One entry per (drop rate, estimation), in the order they ran.
    pub results: Vec<SettingResult>,
    /// The algorithm's own keys (D3D: `run`, `target_return`, `sampler`, `warm_start`; DT and
    /// DeFog: `run`, `target_return`; TD3 and BC: `policy`).
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl EvalReport {
    /// The result of drop rate `rate` (within 1e-9) and `estimation`.
    pub fn setting(&self, rate: f64, estimation: Estimation) -> Option<&SettingResult> {
        self.results
            .iter()
            .find(|s| (s.drop_rate - rate).abs() < 1e-9 && s.estimation == estimation)
    }

    /// The report as pretty JSON with its keys sorted.
    pub fn to_json(&self) -> Result<String> {
        let value = serde_json::to_value(self).map_err(AlgoError::input)?;
        serde_json::to_string_pretty(&value).map_err(AlgoError::input)
    }

    /// Writes the report to `path` atomically (temp file + rename).
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = self.to_json()?;
        d3d_core::fsx::write_atomic(path, text.as_bytes())
            .map_err(|e| AlgoError::input(format!("{}: {e}", path.display())))
    }

    /// Reads a results file; the error names the file.
    pub fn read(path: &Path) -> Result<Self> {
        let f = path.display();
        let text = std::fs::read_to_string(path)
            .map_err(|e| AlgoError::input(format!("results file {f}: cannot read ({e})")))?;
        serde_json::from_str(&text).map_err(|e| {
            AlgoError::input(format!(
                "results file {f}: not a d3d eval results file ({e})"
            ))
        })
    }
}
