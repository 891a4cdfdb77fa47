//! The shipped policies: a TD3 `expert` and `medium` policy per task under `policies/<env>/`
//! (each `NAME.safetensors` with `NAME.json` beside it), and the DAPG experts of the Adroit
//! tasks under `policies/adroit-dapg/<task>.json`, found through `$D3D_POLICIES` or next to the
//! installed binary, never through a path fixed when the code was built.

use std::path::{Path, PathBuf};

use d3d_mujoco::EnvOptions;

use crate::{AlgoError, Result};

/// The shipped levels of `--policy` (besides `random`, the DAPG names and policy files).
pub const LEVELS: [&str; 2] = ["expert", "medium"];

/// `--policy` names of the Adroit tasks' DAPG experts: the mean action, and the sampled action
/// D4RL's expert data used.
pub const DAPG: [&str; 2] = ["dapg", "dapg-sample"];

/// The folder of the DAPG policies inside the shipped policies' folder.
pub const DAPG_DIR: &str = "adroit-dapg";

/// The DAPG file name of an Adroit ID (`AdroitHandDoor-v2` → `door.json`), None for other IDs.
pub fn dapg_file(env: &str) -> Option<String> {
    let task = env.strip_prefix("AdroitHand")?.split('-').next()?;
    (!task.is_empty()).then(|| format!("{}.json", task.to_lowercase()))
}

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
    /// A DAPG policy's JSON file (the shipped one of the task) and how it acts.
    Dapg {
        path: PathBuf,
        action: d3d_nn::dapg::DapgAction,
    },
}

impl PolicyChoice {
    /// The policy's file, None for `random`.
    pub fn into_path(self) -> Option<PathBuf> {
        match self {
            Self::Random => None,
            Self::File(p) | Self::Dapg { path: p, .. } => Some(p),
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
    if let Some(i) = DAPG.iter().position(|d| *d == policy) {
        return resolve_dapg(policy, env, i == 1);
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

/// `dapg` / `dapg-sample` of the Adroit task `env`: `policies/adroit-dapg/<task>.json`.
fn resolve_dapg(policy: &str, env: &str, sample: bool) -> Result<PolicyChoice> {
    let Some(file) = dapg_file(env) else {
        return Err(AlgoError::input(format!(
            "{policy} is the DAPG expert of the Adroit tasks (AdroitHand*-v1/-v2), not of {env} (give --env)"
        )));
    };
    d3d_mujoco::make(env, &EnvOptions::default())?;
    let Some(dir) = policies_dir() else {
        return Err(AlgoError::input(format!(
            "no shipped DAPG policy for {env}: no policies/ folder found near the d3d binary; set \
             D3D_POLICIES to the folder of the shipped policies"
        )));
    };
    let path = dir.join(DAPG_DIR).join(&file);
    crate::ensure!(
        path.is_file(),
        "no shipped DAPG policy for {env}: {} is missing",
        path.display()
    );
    let action = if sample {
        d3d_nn::dapg::DapgAction::Sample
    } else {
        d3d_nn::dapg::DapgAction::Mean
    };
    Ok(PolicyChoice::Dapg { path, action })
}
