//! The cost table: what one cell of an algorithm and preset costs on one core (training steps
//! per second, decision time, memory), as data: `costs.toml` is built in, and a sweep file's
//! `costs` names a table of a machine's own whose rows come first.

use std::path::Path;

use anyhow::{Context, Result};
use d3d_algos::Algo;

/// What a cell costs on one libtorch thread: one row of the cost table (`costs.toml`).
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cost {
    pub algo: Algo,
    /// `paper`, `cpu`, `tiny` or `*` (any).
    pub preset: String,
    /// Training steps per second (the whole loop: sampling, logging, checkpoints).
    pub steps_per_sec: f64,
    /// Milliseconds per env step of `n` episodes batched = `decision_ms` + `n` ×
    /// `decision_ms_per_episode`.
    pub decision_ms: f64,
    pub decision_ms_per_episode: f64,
    /// Peak training RSS above the runtime's, MiB.
    pub model_mib: f64,
    /// Measured (false: a placeholder).
    pub measured: bool,
    /// Where the numbers come from.
    #[serde(default)]
    pub source: String,
}

/// A cost table file: `[[cost]]` rows.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostTable {
    pub cost: Vec<Cost>,
}

impl CostTable {
    /// The table shipped with d3d (`costs.toml`).
    pub fn builtin() -> &'static CostTable {
        static TABLE: std::sync::OnceLock<CostTable> = std::sync::OnceLock::new();
        TABLE.get_or_init(|| {
            toml::from_str(include_str!("../costs.toml")).unwrap_or(CostTable { cost: Vec::new() })
        })
    }

    /// Reads a table file (a sweep's `costs`); the error names the file.
    pub fn read(path: &Path) -> Result<CostTable> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}: not a cost table", path.display()))
    }

    /// The row of `algo` with `preset` (an exact preset before `*`).
    pub(crate) fn find(&self, algo: Algo, preset: &str) -> Option<&Cost> {
        let rows = || self.cost.iter().filter(|c| c.algo == algo);
        rows()
            .find(|c| c.preset == preset)
            .or_else(|| rows().find(|c| c.preset == "*"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builtin_table_parses_and_covers_every_algorithm() {
        let t: CostTable = toml::from_str(include_str!("../costs.toml")).expect("costs.toml");
        for algo in Algo::ALL {
            for preset in ["paper", "cpu", "tiny"] {
                let row = t.find(algo, preset);
                assert!(row.is_some(), "{algo:?} {preset}");
            }
        }
        assert_eq!(CostTable::builtin().cost.len(), t.cost.len());
        let d3d = t.find(Algo::D3d, "cpu").map(|c| c.steps_per_sec);
        assert_eq!(d3d, Some(47.0));
        assert!(t
            .find(Algo::Td3, "cpu")
            .is_some_and(|c| c.steps_per_sec.is_infinite()));
    }

    #[test]
    fn a_table_file_is_read_and_bad_ones_name_the_file() {
        let dir = tempfile::tempdir().expect("tmp");
        let good = dir.path().join("mine.toml");
        std::fs::write(
            &good,
            "[[cost]]\nalgo = \"d3d\"\npreset = \"cpu\"\nsteps_per_sec = 90.0\n\
             decision_ms = 3.0\ndecision_ms_per_episode = 0.5\nmodel_mib = 60.0\nmeasured = true\n",
        )
        .expect("write");
        let t = CostTable::read(&good).expect("read");
        assert_eq!(
            t.find(Algo::D3d, "cpu").map(|c| c.steps_per_sec),
            Some(90.0)
        );
        assert!(t.find(Algo::Dt, "cpu").is_none());
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, "[[cost]]\nalgo = \"d3d\"\nspeed = 1\n").expect("write");
        let e = format!("{:#}", CostTable::read(&bad).expect_err("an error"));
        assert!(
            e.contains("bad.toml: not a cost table") && e.contains("speed"),
            "{e}"
        );
    }
}
