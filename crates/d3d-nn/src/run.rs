//! The folder of an offline training run (D3D, DT, DeFog, BC): `config.toml`, `metrics.jsonl`
//! (one JSON line per logging interval) and, at every checkpoint, the model's files with
//! `state.json` (the step and the data-sampling RNG), committed together as one step
//! ([`crate::checkpoint::commit`]), so a folder always holds one whole checkpoint to resume
//! from, whenever a kill or a full disk stops the run.
//!
//! Every run folder's `config.toml` starts with `algo = "<tag>"` ([`ALGO_KEY`]), the
//! algorithm that made it (each algorithm module's `ALGO`), so readers never guess it from
//! the other keys; the configs' own types do not hold it.

use std::path::{Path, PathBuf};

use rand_chacha::ChaCha8Rng;

use crate::training::{append_jsonl, run_err, truncate_jsonl, write_atomic, TrainError};

/// The key of `config.toml` naming the algorithm of the run.
pub const ALGO_KEY: &str = "algo";

/// `cfg` as TOML with `algo = "<algo>"` as its first line: the text of a run's `config.toml`.
pub fn tagged_toml(algo: &str, cfg: &impl serde::Serialize) -> Result<String, toml::ser::Error> {
    let body = toml::to_string(cfg)?;
    let tag = toml::to_string(&toml::Table::from_iter([(
        ALGO_KEY.to_string(),
        toml::Value::String(algo.to_string()),
    )]))?;
    Ok(format!("{tag}{body}"))
}

/// A run config from its TOML text: the `algo` key set aside, every other key must be one of
/// the config's (an unknown key, such as a misspelt one, is an error naming its path).
pub fn parse_config<C: serde::de::DeserializeOwned>(text: &str) -> Result<C, String> {
    let table: toml::Table = toml::from_str(text).map_err(|e| e.to_string())?;
    config_from_table(table)
}

/// [`parse_config`] of a parsed table.
pub fn config_from_table<C: serde::de::DeserializeOwned>(
    mut table: toml::Table,
) -> Result<C, String> {
    table.remove(ALGO_KEY);
    serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| {
        let path = e.path().to_string();
        let msg = e.inner().message().to_string();
        if path == "." {
            msg
        } else {
            format!("key `{path}`: {msg}")
        }
    })
}

/// Locks the run folder `dir` for this process: two trainings of one folder would interleave
/// its metrics and checkpoints.
pub fn lock_run(dir: &Path) -> Result<d3d_core::fsx::DirLock, TrainError> {
    d3d_core::fsx::DirLock::acquire(dir).map_err(|e| run_err(dir, e))
}

/// The resume state's file name.
const STATE_FILE: &str = "state.json";

/// `state.json`: where a resumed run continues.
#[derive(serde::Serialize, serde::Deserialize)]
struct ResumeState {
    step: usize,
    rng: ChaCha8Rng,
}

/// The paths of a run folder and what the training loops do with them.
pub(crate) struct RunFolder {
    pub dir: PathBuf,
    pub config: PathBuf,
    metrics: PathBuf,
    state: PathBuf,
    /// Held while the run trains: a second writer of the folder is refused.
    _lock: d3d_core::fsx::DirLock,
}

impl RunFolder {
    /// The folder `dir` (created if needed), its config file named `config_file`, locked for
    /// this process ([`d3d_core::fsx::DirLock`]).
    pub fn create(dir: &Path, config_file: &str) -> Result<Self, TrainError> {
        std::fs::create_dir_all(dir).map_err(|e| run_err(dir, e))?;
        let lock = lock_run(dir)?;
        // a checkpoint a kill cut short is finished (or dropped) before anything reads it
        crate::checkpoint::recover(dir)?;
        Ok(Self {
            _lock: lock,
            dir: dir.to_path_buf(),
            config: dir.join(config_file),
            metrics: dir.join("metrics.jsonl"),
            state: dir.join(STATE_FILE),
        })
    }

    /// `resume` was asked for and there is a checkpoint to continue.
    pub fn resumable(&self, resume: bool) -> bool {
        resume && self.state.is_file()
    }

    /// A fresh run: refused where a run already is and `resume` was not asked for (a resumed
    /// run killed before its first checkpoint starts afresh); clears old metrics.
    pub fn start_fresh(&self, resume: bool) -> Result<(), TrainError> {
        if self.config.exists() && !resume {
            return Err(run_err(
                &self.dir,
                "already holds a run; pass --resume to continue it, or use another --out",
            ));
        }
        truncate_jsonl(&self.metrics, 0)
    }

    /// The error for a resume whose config is not the saved run's.
    pub fn different_run(&self, env: &str, seed: u64) -> TrainError {
        run_err(
            &self.config,
            format!(
                "the run folder holds a different run (env {env}, seed {seed}, or other settings \
                 differ); use another --out"
            ),
        )
    }

    /// The data RNG of the last checkpoint, which must be at `model_step`; metrics past it
    /// are dropped (they are logged again).
    pub fn resume_rng(&self, model_step: usize) -> Result<ChaCha8Rng, TrainError> {
        let text = std::fs::read_to_string(&self.state).map_err(|e| run_err(&self.state, e))?;
        let st: ResumeState = serde_json::from_str(&text)
            .map_err(|e| run_err(&self.state, format!("bad resume state ({e})")))?;
        if model_step != st.step {
            return Err(run_err(
                &self.state,
                format!(
                    "state at step {} but the model at step {model_step}",
                    st.step
                ),
            ));
        }
        truncate_jsonl(&self.metrics, st.step)?;
        Ok(st.rng)
    }

    /// Writes the run's config, tagged with its algorithm ([`tagged_toml`]).
    pub fn write_config(&self, algo: &str, cfg: &impl serde::Serialize) -> Result<(), TrainError> {
        let text = tagged_toml(algo, cfg).map_err(|e| run_err(&self.config, e))?;
        write_atomic(&self.config, &text)
    }

    /// Appends a metrics line.
    pub fn log(&self, value: &serde_json::Value) -> Result<(), TrainError> {
        append_jsonl(&self.metrics, value)
    }

    /// Commits the checkpoint of `step`: the files `save` writes into the folder it is given
    /// (the model's) and `state.json`, as one step ([`crate::checkpoint::commit`]).
    pub fn checkpoint(
        &self,
        step: usize,
        rng: &ChaCha8Rng,
        save: impl FnOnce(&Path) -> Result<(), crate::NnError>,
    ) -> Result<(), TrainError> {
        let st = ResumeState {
            step,
            rng: rng.clone(),
        };
        let text = serde_json::to_string(&st).map_err(|e| run_err(&self.state, e))?;
        crate::checkpoint::commit(&self.dir, |stage: &Path| -> Result<(), TrainError> {
            save(stage)?;
            write_atomic(&stage.join(STATE_FILE), &text)
        })
    }

    /// A run its progress callback stopped after `step`: the checkpoint of that step (unless
    /// `saved`, it was just written), then [`TrainError::Interrupted`]. Resuming it repeats
    /// the uninterrupted run, as from any checkpoint.
    pub fn interrupt(
        &self,
        step: usize,
        saved: bool,
        rng: &ChaCha8Rng,
        save: impl FnOnce(&Path) -> Result<(), crate::NnError>,
    ) -> TrainError {
        if !saved {
            if let Err(e) = self.checkpoint(step, rng, save) {
                return e;
            }
        }
        TrainError::Interrupted {
            step,
            checkpoint: Some(step),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::d3d::{D3dConfig, Preset};

    #[test]
    fn configs_keep_the_algo_tag_apart_and_refuse_unknown_keys() {
        let cfg = Preset::Tiny.config("Hopper-v4");
        let text = tagged_toml("d3d", &cfg).expect("toml");
        assert!(text.starts_with("algo = \"d3d\"\n"), "{text}");
        let back: D3dConfig = parse_config(&text).expect("parse");
        assert_eq!(back, cfg);
        let typo = text.replace("horizon = ", "horizon_typo = 16\nhorizon = ");
        let e = parse_config::<D3dConfig>(&typo).expect_err("typo");
        assert!(e.contains("unknown field `horizon_typo`"), "{e}");
        let nested = text.replace("[unet]\n", "[unet]\ndimm = 64\n");
        let e = parse_config::<D3dConfig>(&nested).expect_err("nested typo");
        assert!(
            e.contains("key `unet") && e.contains("unknown field `dimm`"),
            "{e}"
        );
        let bad_kind = text.replace("kind = \"ddim\"", "kind = \"ddim\"\nstepz = 3");
        assert!(parse_config::<D3dConfig>(&bad_kind).is_err());
    }

    #[test]
    fn sizes_above_the_limits_are_refused_by_name() {
        let cfg = Preset::Tiny.config("Hopper-v4");
        type Set = fn(&mut D3dConfig);
        let cases: [(&str, Set); 4] = [
            ("batch_size", |c| c.batch_size = 1 << 30),
            ("horizon", |c| c.horizon = 1 << 20),
            ("unet.dim", |c| c.unet.dim = 1 << 20),
            ("invdyn.hidden", |c| c.invdyn.hidden = 1 << 40),
        ];
        for (what, set) in cases {
            let mut c = cfg.clone();
            set(&mut c);
            let e = c.validate().expect_err(what).to_string();
            assert!(
                e.contains(what) && e.contains("more than d3d allows"),
                "{e}"
            );
        }
        let mut bc = crate::bc::BcConfig::preset(Preset::Tiny, "Hopper-v4");
        bc.hidden = vec![64, 1 << 30];
        assert!(bc.validate().is_err());
    }
}
