//! D4RL HDF5 files, read unchanged and written atomically (layout in
//! ../shared/design/reference-facts.md, "Datasets"): `observations` [N, obs] f32, `actions`
//! [N, act] f32, `rewards` [N] (or [N, 1]) f32, `terminals` [N] and `timeouts` [N] bool (h5py's
//! enum; u8 and f32 flags, as some D4RL files store them, are read too), optional
//! `next_observations` [N, obs], `infos/*` arrays of N rows and `metadata/*`.
//!
//! D4RL keeps metadata both as scalar datasets (`metadata/algorithm`, `metadata/iteration`) and
//! as attributes; all scalar ones are read (root attributes, then `metadata` attributes, then
//! `metadata/*` datasets, later ones winning on a name clash). Non-scalar metadata (D4RL's
//! `metadata/policy/*` weights) and non-numeric `infos/*` are not kept. [`write_d4rl`] writes
//! metadata as scalar datasets, as D4RL does.

use std::path::Path;

use d3d_core::{ArrayData, Dataset, MetaValue};
use hdf5::types::VarLenUnicode;

use crate::h5::{ensure_group, key_segments, Ctx, Rows};
use crate::{DataError, DataErrorKind};

/// Reads a D4RL HDF5 file; the result is validated (equal lengths, finite values).
pub fn read_d4rl(path: impl AsRef<Path>) -> Result<Dataset, DataError> {
    let path = path.as_ref();
    let ctx = Ctx::new(path);
    let file = ctx.open()?;
    let root: &hdf5::Group = &file;
    let read = |key: &str| -> Result<Rows<f32>, DataError> {
        ctx.read_f32_rows(&ctx.dataset(root, key, key)?, key)
    };
    let obs = read("observations")?;
    let act = read("actions")?;
    let rew = read("rewards")?;
    if rew.cols != 1 {
        return Err(ctx.err(DataErrorKind::Shape {
            key: "rewards".into(),
            shape: vec![rew.rows, rew.cols],
            expected: "[N] or [N, 1]".into(),
        }));
    }
    let terminals = ctx.read_flags(&ctx.dataset(root, "terminals", "terminals")?, "terminals")?;
    let timeouts = ctx.read_flags(&ctx.dataset(root, "timeouts", "timeouts")?, "timeouts")?;
    let next = match ctx.optional_dataset(root, "next_observations", "next_observations")? {
        Some(ds) => {
            let next = ctx.read_f32_rows(&ds, "next_observations")?;
            if next.cols != obs.cols {
                return Err(ctx.err(DataErrorKind::Shape {
                    key: "next_observations".into(),
                    shape: vec![next.rows, next.cols],
                    expected: format!("[N, {}] like `observations`", obs.cols),
                }));
            }
            Some(next)
        }
        None => None,
    };

    let n = obs.rows;
    let mut lengths = vec![
        ("actions", act.rows),
        ("rewards", rew.rows),
        ("terminals", terminals.len()),
        ("timeouts", timeouts.len()),
    ];
    if let Some(next) = &next {
        lengths.push(("next_observations", next.rows));
    }
    for (key, len) in lengths {
        if len != n {
            return Err(ctx.err(DataErrorKind::LengthMismatch {
                key: key.into(),
                len,
                other_key: "observations".into(),
                other_len: n,
            }));
        }
    }

    let infos = match ctx.optional_group(root, "infos", "infos")? {
        Some(g) => ctx.read_arrays(&g, "infos")?,
        None => Default::default(),
    };
    let mut metadata = Default::default();
    ctx.read_attrs(root, "/", &mut metadata)?;
    if let Some(g) = ctx.optional_group(root, "metadata", "metadata")? {
        ctx.read_attrs(&g, "metadata", &mut metadata)?;
        ctx.read_meta_datasets(&g, "metadata", &mut metadata)?;
    }

    let dataset = Dataset {
        obs_dim: obs.cols,
        act_dim: act.cols,
        observations: obs.data,
        actions: act.data,
        rewards: rew.data,
        terminals,
        timeouts,
        next_observations: next.map(|r| r.data),
        infos,
        metadata,
    };
    dataset
        .validate()
        .map_err(|e| DataError::from_dataset(path, e))?;
    Ok(dataset)
}

/// Writes `dataset` in D4RL layout (bool flags, f32 arrays, `infos/*` in their own dtype,
/// metadata as scalar datasets under `metadata/`). The file is written next to `path` under a
/// temporary name and renamed over `path` when complete, so `path` is never half-written.
pub fn write_d4rl(path: impl AsRef<Path>, dataset: &Dataset) -> Result<(), DataError> {
    let path = path.as_ref();
    let fail = |kind| DataError::new(path, kind);
    dataset
        .validate()
        .map_err(|e| DataError::from_dataset(path, e))?;
    for key in dataset.infos.keys() {
        key_segments(key)
            .ok_or_else(|| fail(DataErrorKind::Invalid(format!("invalid infos key `{key}`"))))?;
    }
    for key in dataset.metadata.keys() {
        key_segments(key).ok_or_else(|| {
            fail(DataErrorKind::Invalid(format!(
                "invalid metadata key `{key}`"
            )))
        })?;
    }
    let name = path
        .file_name()
        .ok_or_else(|| fail(DataErrorKind::Invalid("not a file path".into())))?;
    let dir = d3d_core::fsx::folder_of(path);
    // a missing folder is made, as write_atomic does for every other result
    std::fs::create_dir_all(dir).map_err(|e| {
        fail(DataErrorKind::Io(format!(
            "cannot create the folder {}: {e}",
            dir.display()
        )))
    })?;
    // a symlink is followed, a device or FIFO written through
    let out = d3d_core::fsx::Output::new(path)
        .map_err(|e| fail(DataErrorKind::Io(format!("cannot write there: {e}"))))?;
    let prefix = format!(".{}.", name.to_string_lossy());
    // the dataset gets the mode of any new file (umask), not a temp file's 0600
    let tmp = out.temp(&prefix, ".tmp").map_err(|e| {
        fail(DataErrorKind::Io(format!(
            "cannot create a temporary file for it: {e}"
        )))
    })?;
    write_file(tmp.path(), dataset).map_err(|(key, e)| {
        fail(DataErrorKind::Hdf5 {
            key,
            message: crate::h5::condense(&e),
        })
    })?;
    // On failure the temporary file is removed when `tmp` drops.
    out.commit(tmp).map_err(|e| {
        fail(DataErrorKind::Io(format!(
            "cannot move the written file into place: {e}"
        )))
    })?;
    Ok(())
}

type WriteResult<T> = Result<T, (String, hdf5::Error)>;

fn write_file(path: &Path, d: &Dataset) -> WriteResult<()> {
    let at = |key: &str| {
        let key = key.to_string();
        move |e: hdf5::Error| (key, e)
    };
    let file = hdf5::File::create(path).map_err(at("/"))?;
    {
        let root: &hdf5::Group = &file;
        let n = d.len();
        write_raw(root, "observations", &[n, d.obs_dim], &d.observations)?;
        write_raw(root, "actions", &[n, d.act_dim], &d.actions)?;
        write_raw(root, "rewards", &[n], &d.rewards)?;
        write_raw(root, "terminals", &[n], &d.terminals)?;
        write_raw(root, "timeouts", &[n], &d.timeouts)?;
        if let Some(next) = &d.next_observations {
            write_raw(root, "next_observations", &[n, d.obs_dim], next)?;
        }
        for (key, array) in &d.infos {
            let full = format!("infos/{key}");
            let segs: Vec<&str> = full.split('/').collect();
            let (name, parents) = segs.split_last().unwrap_or((&"", &[]));
            let g = ensure_group(root, parents).map_err(at(&full))?;
            match &array.data {
                ArrayData::F32(v) => write_raw(&g, name, &array.shape, v),
                ArrayData::F64(v) => write_raw(&g, name, &array.shape, v),
                ArrayData::I64(v) => write_raw(&g, name, &array.shape, v),
                ArrayData::Bool(v) => write_raw(&g, name, &array.shape, v),
            }
            .map_err(|(_, e)| (full.clone(), e))?;
        }
        for (key, value) in &d.metadata {
            let full = format!("metadata/{key}");
            let segs: Vec<&str> = full.split('/').collect();
            let (name, parents) = segs.split_last().unwrap_or((&"", &[]));
            let g = ensure_group(root, parents).map_err(at(&full))?;
            match value {
                MetaValue::Bool(b) => write_scalar(&g, name, b),
                MetaValue::Int(i) => write_scalar(&g, name, i),
                MetaValue::Float(x) => write_scalar(&g, name, x),
                MetaValue::Str(s) => {
                    let s: VarLenUnicode = s
                        .parse()
                        .map_err(|e| (full.clone(), hdf5::Error::from(format!("{e}"))))?;
                    write_scalar(&g, name, &s)
                }
            }
            .map_err(|(_, e)| (full.clone(), e))?;
        }
        file.flush().map_err(at("/"))?;
    }
    file.close().map_err(at("/"))
}

fn write_raw<T: hdf5::H5Type>(
    g: &hdf5::Group,
    name: &str,
    shape: &[usize],
    data: &[T],
) -> WriteResult<()> {
    let at = |e| (name.to_string(), e);
    g.new_dataset::<T>()
        .shape(shape)
        .create(name)
        .and_then(|ds| ds.write_raw(data))
        .map_err(at)
}

fn write_scalar<T: hdf5::H5Type>(g: &hdf5::Group, name: &str, value: &T) -> WriteResult<()> {
    let at = |e| (name.to_string(), e);
    g.new_dataset::<T>()
        .shape(())
        .create(name)
        .and_then(|ds| ds.write_scalar(value))
        .map_err(at)
}
