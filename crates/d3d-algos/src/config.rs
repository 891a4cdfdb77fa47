//! How a run's config is made: from a config file (the TOML of a run's `config.toml`), else
//! from a preset, with `steps` and `seed` on top; on resume the run's own config, checked
//! against what was asked. One generic path for every algorithm's config type.

use std::path::Path;

use d3d_nn::Preset;
use serde::de::DeserializeOwned;

use crate::algorithm::ConfigChoice;
use crate::{AlgoError, Context, Result};

/// What config resolution needs to know of an algorithm's config type.
pub trait RunConfig: DeserializeOwned + serde::Serialize {
    /// The algorithm's name in messages.
    const WHAT: &'static str;
    fn env(&self) -> &str;
    fn preset(&self) -> Preset;
    fn seed(&self) -> u64;
    fn set_seed(&mut self, seed: u64);
    fn set_steps(&mut self, steps: usize);
    /// Every step the config trains (DT and DeFog: the masked phase and the fine-tuning).
    fn total_steps(&self) -> usize;
    /// The preset's config for `env`, for the algorithm of `tag` (DT and DeFog share a type).
    fn from_preset(preset: Preset, env: &str, tag: &str) -> Self;
    /// The saved config of a run folder.
    fn read_run(dir: &Path) -> Result<Self>;
    /// A config file's own checks: its values, and that it makes the algorithm of `tag`.
    fn check(&self, tag: &str) -> Result<()>;
}

/// A config file for `tag`'s algorithm on `env`: read, parsed, made for `env` (and, where it
/// has an `algo` key, for `tag`), passing the config's own checks. The errors name no flag:
/// the caller adds it.
pub fn read_config_file<C: RunConfig>(tag: &str, env: &str, path: &Path) -> Result<C> {
    let text =
        std::fs::read_to_string(path).map_err(|e| AlgoError::input(format!("cannot read: {e}")))?;
    let mut table: toml::Table = toml::from_str(&text)
        .map_err(|e| AlgoError::input(format!("not a {} config: {e}", C::WHAT)))?;
    if let Some(algo) = table.remove(d3d_nn::run::ALGO_KEY) {
        let name = crate::Algo::from_tag(tag).map_or(tag, |a| a.name());
        crate::ensure!(
            algo.as_str() == Some(tag),
            "algo = {algo} does not make a {name} model (give --algo {})",
            algo.as_str().unwrap_or("?")
        );
    }
    let cfg: C = d3d_nn::run::config_from_table(table)
        .map_err(|e| AlgoError::input(format!("not a {} config: {e}", C::WHAT)))?;
    crate::ensure!(
        cfg.env() == env,
        "the config is for {}, not {env}",
        cfg.env()
    );
    cfg.check(tag)?;
    Ok(cfg)
}

/// The config of a new run: the config file, else the preset's (seed 0 unless given); a given
/// seed replaces the file's.
pub fn new_config<C: RunConfig>(tag: &str, env: &str, choice: &ConfigChoice) -> Result<C> {
    let mut cfg = match choice.file {
        Some(path) => read_config_file::<C>(tag, env, path)
            .context_with(|| format!("--config {}", path.display()))?,
        None => C::from_preset(choice.preset.unwrap_or(Preset::Cpu), env, tag),
    };
    if let Some(s) = choice.seed {
        cfg.set_seed(s);
    } else if choice.file.is_none() {
        cfg.set_seed(0);
    }
    if let Some(s) = choice.steps {
        cfg.set_steps(s);
    }
    Ok(cfg)
}

/// Whether the run in `dir` has the config [`new_config`] gives (compared after parsing, so a
/// file that leaves keys to their defaults matches the run's written-out config).
pub fn same_config<C: RunConfig>(
    tag: &str,
    env: &str,
    dir: &Path,
    choice: &ConfigChoice,
) -> Result<bool> {
    let run = C::read_run(dir)?;
    let want = new_config::<C>(tag, env, choice)?;
    let value = |c: &C| toml::Value::try_from(c).map_err(AlgoError::input);
    Ok(value(&run)? == value(&want)?)
}

/// The steps a training into `dir` with `choice` runs to, resumed where `dir` holds a run (as
/// the sweep trains a cell): the run's own config with `choice.steps`, else [`new_config`]'s.
pub fn train_steps<C: RunConfig>(
    tag: &str,
    env: &str,
    dir: &Path,
    choice: &ConfigChoice,
) -> Result<usize> {
    let cfg = if dir.join(d3d_nn::d3d::CONFIG_FILE).is_file() {
        let mut cfg = C::read_run(dir)?;
        if let Some(s) = choice.steps {
            cfg.set_steps(s);
        }
        cfg
    } else {
        new_config::<C>(tag, env, choice)?
    };
    Ok(cfg.total_steps())
}

/// The config a training run uses: the run's own on resume (checked against the preset and
/// seed asked for), else [`new_config`]; then `steps`.
pub fn resolve_config<C: RunConfig>(
    tag: &str,
    env: &str,
    out: &Path,
    resume: bool,
    choice: &ConfigChoice,
) -> Result<C> {
    let o = out.display();
    let resuming = resume && out.join(d3d_nn::d3d::CONFIG_FILE).is_file();
    crate::ensure!(
        !(resuming && choice.file.is_some()),
        "--config: a resumed run keeps the config.toml in --out {o}"
    );
    if !resuming {
        return new_config(tag, env, choice);
    }
    let mut cfg = C::read_run(out).context_with(|| format!("--out {o}"))?;
    crate::ensure!(
        cfg.env() == env,
        "--out {o}: the run is for {}, not {env}",
        cfg.env()
    );
    if let Some(p) = choice.preset {
        crate::ensure!(
            p == cfg.preset(),
            "--preset: the run in {o} uses {:?}",
            cfg.preset()
        );
    }
    if let Some(s) = choice.seed {
        crate::ensure!(
            s == cfg.seed(),
            "--seed: the run in {o} uses seed {}",
            cfg.seed()
        );
    }
    if let Some(s) = choice.steps {
        cfg.set_steps(s);
    }
    Ok(cfg)
}

/// The accessors of a config with `env`, `preset`, `seed` and `train_steps` fields.
macro_rules! run_config_fields {
    () => {
        fn env(&self) -> &str {
            &self.env
        }
        fn preset(&self) -> d3d_nn::Preset {
            self.preset
        }
        fn seed(&self) -> u64 {
            self.seed
        }
        fn set_seed(&mut self, seed: u64) {
            self.seed = seed;
        }
        fn set_steps(&mut self, steps: usize) {
            self.train_steps = steps;
        }
    };
}
pub(crate) use run_config_fields;

/// The [`RunConfig`] of a config type with the [`run_config_fields`] fields, a preset
/// constructor `preset(preset, env)`, a run-folder reader and a `validate` (BC, CQL, D3D).
macro_rules! plain_run_config {
    ($cfg:ty, $what:literal, $preset:expr, $read:path) => {
        impl $crate::config::RunConfig for $cfg {
            const WHAT: &'static str = $what;
            $crate::config::run_config_fields!();
            fn total_steps(&self) -> usize {
                self.train_steps
            }
            fn from_preset(preset: d3d_nn::Preset, env: &str, _tag: &str) -> Self {
                ($preset)(preset, env)
            }
            fn read_run(dir: &std::path::Path) -> $crate::Result<Self> {
                Ok($read(dir)?)
            }
            fn check(&self, _tag: &str) -> $crate::Result<()> {
                Ok(self.validate()?)
            }
        }
    };
}
pub(crate) use plain_run_config;

/// An [`crate::Algorithm`]'s `check_config_file` and `run_has_config` for its config type.
macro_rules! config_file_methods {
    ($cfg:ty) => {
        fn check_config_file(&self, env: &str, path: &std::path::Path) -> $crate::Result<()> {
            $crate::config::read_config_file::<$cfg>(self.tag(), env, path).map(drop)
        }

        fn run_has_config(
            &self,
            env: &str,
            dir: &std::path::Path,
            choice: &$crate::algorithm::ConfigChoice,
        ) -> $crate::Result<bool> {
            $crate::config::same_config::<$cfg>(self.tag(), env, dir, choice)
        }

        fn train_steps(
            &self,
            env: &str,
            dir: &std::path::Path,
            choice: &$crate::algorithm::ConfigChoice,
        ) -> $crate::Result<usize> {
            $crate::config::train_steps::<$cfg>(self.tag(), env, dir, choice)
        }
    };
}
pub(crate) use config_file_methods;

/// The [`crate::Algorithm`] methods of an algorithm trained online (`d3d train-online
/// <command>`): not offline, no `d3d train`, and no config file for the sweep to compare
/// (`why_no_file` says where its settings come from instead).
macro_rules! online_methods {
    ($command:literal, $why_no_file:literal) => {
        fn offline(&self) -> bool {
            false
        }

        fn check_config_file(&self, _env: &str, path: &std::path::Path) -> $crate::Result<()> {
            Err($crate::AlgoError::input(format!(
                "{}: {} {}",
                path.display(),
                self.name(),
                $why_no_file
            )))
        }

        fn run_has_config(
            &self,
            _env: &str,
            _dir: &std::path::Path,
            _choice: &$crate::algorithm::ConfigChoice,
        ) -> $crate::Result<bool> {
            Ok(true)
        }

        fn train(
            &self,
            _req: &$crate::algorithm::TrainRequest,
            _progress: &mut dyn FnMut(
                &$crate::algorithm::TrainProgress,
            ) -> std::ops::ControlFlow<()>,
            _warn: &mut dyn FnMut(&str),
        ) -> $crate::Result<$crate::algorithm::TrainSummary> {
            Err($crate::AlgoError::input(format!(
                "--algo {}: {} trains online; use `d3d train-online {}`",
                $command,
                self.name(),
                $command
            )))
        }
    };
}
pub(crate) use online_methods;
