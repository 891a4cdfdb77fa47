//! The shipped policies: a TD3 `expert` and `medium` policy per task under `policies/<env>/`
//! (each `NAME.safetensors` with `NAME.json` beside it), found through `$D3D_POLICIES` or next
//! to the installed binary, never through a path fixed when the code was built.

use std::path::{Path, PathBuf};

use d3d_mujoco::EnvOptions;

use crate::{AlgoError, Result};

/// The shipped levels of `--policy` (besides `random` and policy files).
pub const LEVELS: [&str; 2] = ["expert", "medium"];

/// Where the shipped policies are: `$D3D_POLICIES`, else the first `policies/` folder in the
/// six folders above the running executable (`target/release/d3d` and the test binaries in
/// `target/release/deps/` find the repository's; so does the CUDA build's deeper path).
pub fn policies_dir() -> Option<PathBuf> {
    if let Some(d) = std::env::var_os("D3D_POLICIES") {
        return Some(PathBuf::from(d));
    }
    let exe = std::env::current_exe().ok()?;
    let exe = exe.canonicalize().unwrap_or(exe);
    exe.ancestors()
        .skip(1)
        .take(6)
        .map(|a| a.join("policies"))
        .find(|p| p.is_dir())
}

/// What a `--policy` value names.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyChoice {
    /// Uniform random actions.
    Random,
    /// A policy file (`NAME.safetensors` with `NAME.json` beside it): a shipped level resolved,
    /// or a path as given (not checked here).
    File(PathBuf),
}

impl PolicyChoice {
    /// The policy file, None for `random`.
    pub fn into_path(self) -> Option<PathBuf> {
        match self {
            Self::Random => None,
            Self::File(p) => Some(p),
        }
    }
}

/// `--policy`: `random`, a shipped level (`expert`, `medium`) of `env`, or a policy file. A
/// level the env does not ship is an error naming the envs that ship it (or, for an unknown
/// env, the known IDs).
pub fn resolve_policy(policy: &str, env: &str) -> Result<PolicyChoice> {
    if policy == "random" {
        return Ok(PolicyChoice::Random);
    }
    if !LEVELS.contains(&policy) {
        return Ok(PolicyChoice::File(PathBuf::from(policy)));
    }
    let level = |dir: &Path, env: &str| dir.join(env).join(format!("{policy}.safetensors"));
    let dir = policies_dir();
    if let Some(path) = dir
        .as_deref()
        .map(|d| level(d, env))
        .filter(|p| p.is_file())
    {
        return Ok(PolicyChoice::File(path));
    }
    // an unknown ID is the likelier mistake: say that first
    d3d_mujoco::make(env, &EnvOptions::default())?;
    let Some(dir) = dir else {
        return Err(AlgoError::input(format!(
            "no shipped {policy} policy for {env}: no policies/ folder found near the d3d binary; \
             set D3D_POLICIES to the folder of the shipped policies, or give a policy file"
        )));
    };
    let shipped: Vec<_> = d3d_mujoco::env_ids()
        .filter(|e| level(&dir, e).is_file())
        .collect();
    Err(AlgoError::input(format!(
        "no shipped {policy} policy for {env} ({} has none; shipped for: {}); give a policy file \
         instead",
        dir.display(),
        shipped.join(", ")
    )))
}
