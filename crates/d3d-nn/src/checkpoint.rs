//! Checkpoints: several VarStores (e.g. `actor`, `critic`, their targets) in one safetensors
//! file, tensor names prefixed by the store's name (`actor.l0.weight`). Written to a temp file
//! in the same folder and renamed, so a kill never leaves a half-written checkpoint.

use std::path::Path;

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
    tmp.persist(path).map_err(|e| NnError::file(path, e))?;
    Ok(())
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
