//! Checkpoints: several VarStores (e.g. `actor`, `critic`, their targets) in one safetensors
//! file, tensor names prefixed by the store's name (`actor.l0.weight`), each file written to a
//! synced temp file in the same folder and renamed.
//!
//! A checkpoint of several files commits as one step ([`commit`]): its files are written into a
//! staging folder, which is synced and renamed to `.checkpoint` (the commit point), and only
//! then moved into the run folder one by one. A kill before the rename leaves the previous
//! checkpoint whole; a kill during the move leaves `.checkpoint`, which [`recover`] (run by the
//! next writer, under the folder's lock) finishes, and which readers see through [`file`].

use std::path::{Path, PathBuf};

use tch::nn::VarStore;
use tch::Tensor;

use crate::NnError;

/// Writes `stores` to `path` atomically.
pub fn save(path: &Path, stores: &[(&str, &VarStore)]) -> Result<(), NnError> {
    let mut named: Vec<(String, Tensor)> = Vec::new();
    for (prefix, vs) in stores {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, t) in vars {
            named.push((format!("{prefix}.{name}"), t.to_device(tch::Device::Cpu)));
        }
    }
    write_tensors(path, &named)
}

/// Writes named tensors to `path` as safetensors, atomically (temp file in the same folder,
/// then rename).
pub fn write_tensors(path: &Path, named: &[(String, Tensor)]) -> Result<(), NnError> {
    let dir = d3d_core::fsx::folder_of(path);
    std::fs::create_dir_all(dir).map_err(|e| NnError::file(dir, e))?;
    let tmp =
        d3d_core::fsx::temp_in(dir, ".tmp", ".safetensors").map_err(|e| NnError::file(dir, e))?;
    Tensor::write_safetensors(named, tmp.path()).map_err(|e| NnError::file(path, e))?;
    std::fs::File::open(tmp.path())
        .and_then(|f| f.sync_all())
        .map_err(|e| NnError::file(path, e))?;
    tmp.persist(path).map_err(|e| NnError::file(path, e))?;
    Ok(())
}

/// The folder a checkpoint is written into before it commits.
pub const STAGING_DIR: &str = ".checkpoint.new";
/// The committed checkpoint whose files are being moved into the run folder.
pub const COMMITTED_DIR: &str = ".checkpoint";

/// `dir/name` as the last committed checkpoint has it: inside `.checkpoint/` while a commit is
/// being moved in (or was cut short), else in `dir`.
pub fn file(dir: &Path, name: &str) -> PathBuf {
    let committed = dir.join(COMMITTED_DIR).join(name);
    if committed.is_file() {
        committed
    } else {
        dir.join(name)
    }
}

fn sync_dir(dir: &Path) -> Result<(), NnError> {
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(|e| NnError::file(dir, e))
}

/// Writes one checkpoint into `dir` as one step: `write` fills an empty staging folder (the
/// model's files; names as in `dir`), which is synced and renamed to `.checkpoint`, whose files
/// then replace those of `dir`. The caller holds `dir`'s lock.
pub fn commit<E: From<NnError>>(
    dir: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    recover(dir)?;
    let staging = dir.join(STAGING_DIR);
    std::fs::create_dir_all(&staging).map_err(|e| NnError::file(&staging, e))?;
    write(&staging)?;
    sync_dir(&staging)?;
    let committed = dir.join(COMMITTED_DIR);
    std::fs::rename(&staging, &committed).map_err(|e| NnError::file(&committed, e))?;
    sync_dir(dir)?;
    move_in(dir)?;
    Ok(())
}

/// Moves the files of `dir/.checkpoint` into `dir` and removes it.
fn move_in(dir: &Path) -> Result<(), NnError> {
    let committed = dir.join(COMMITTED_DIR);
    let entries = std::fs::read_dir(&committed).map_err(|e| NnError::file(&committed, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| NnError::file(&committed, e))?;
        let to = dir.join(entry.file_name());
        std::fs::rename(entry.path(), &to).map_err(|e| NnError::file(&to, e))?;
    }
    sync_dir(dir)?;
    std::fs::remove_dir(&committed).map_err(|e| NnError::file(&committed, e))
}

/// Finishes a commit a kill cut short in `dir` (moves `.checkpoint` in), discards a staging
/// folder that never committed, and removes temp files a kill left behind
/// ([`d3d_core::fsx::remove_stale_temps`]). Call holding `dir`'s lock, before reading it.
pub fn recover(dir: &Path) -> Result<(), NnError> {
    if dir.join(COMMITTED_DIR).is_dir() {
        move_in(dir)?;
    }
    let staging = dir.join(STAGING_DIR);
    if staging.is_dir() {
        std::fs::remove_dir_all(&staging).map_err(|e| NnError::file(&staging, e))?;
    }
    d3d_core::fsx::remove_stale_temps(dir).map_err(|e| NnError::file(dir, e))
}

/// Loads `path` into `stores`; every variable of every store must be in the file with its
/// shape (a missing or mis-shaped tensor names the file and the tensor).
pub fn load(path: &Path, stores: &mut [(&str, &mut VarStore)]) -> Result<(), NnError> {
    if !path.is_file() {
        return Err(NnError::file(path, "checkpoint not found"));
    }
    let tensors = Tensor::read_safetensors(path)
        .map_err(|e| NnError::file(path, format!("not a readable safetensors file ({e})")))?;
    let map: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
    for (prefix, vs) in stores.iter_mut() {
        let device = vs.device();
        for (name, mut var) in vs.variables() {
            let key = format!("{prefix}.{name}");
            let src = map
                .get(&key)
                .ok_or_else(|| NnError::file(path, format!("missing tensor `{key}`")))?;
            if src.size() != var.size() {
                return Err(NnError::file(
                    path,
                    format!(
                        "tensor `{key}` has shape {:?}, expected {:?}",
                        src.size(),
                        var.size()
                    ),
                ));
            }
            tch::no_grad(|| var.copy_(&src.to_device(device)));
        }
    }
    Ok(())
}
