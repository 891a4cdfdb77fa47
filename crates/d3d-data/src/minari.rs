//! Minari datasets, read into the D4RL layout (Minari layout in
//! ../shared/design/reference-facts.md, "Datasets"): `<dataset_id>/data/main_data.hdf5` holds
//! one group `episode_{id}` per episode with `observations` (T+1 rows), `actions`, `rewards`,
//! `terminations`, `truncations` (T rows) and an `infos` group; `data/metadata.json` holds the
//! dataset's metadata (`env_spec` with the env ID, `dataset_id`, `algorithm_name`, ...).
//!
//! Episodes are concatenated in id order: observations[0..T] → `observations`,
//! observations[1..T+1] → `next_observations`, terminations → `terminals`, truncations →
//! `timeouts`. An episode whose last step has neither flag (collection stopped mid-episode)
//! gets `timeouts` set there, so episode boundaries survive the flattening. Only Box
//! observation and action spaces are supported (a Dict or Tuple space is stored as a group).
//! `infos/*` arrays are kept when every episode has them with one dtype and row shape, and T or
//! T+1 rows (T+1: the reset info first, so row t is the info that came with observation t);
//! others are dropped and listed in the metadata key `d3d/dropped_infos`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use d3d_core::{Array, ArrayData, Dataset, MetaValue};

use crate::h5::{Ctx, Rows};
use crate::{DataError, DataErrorKind};

/// Reads a Minari dataset: `path` is the dataset folder (holding `data/main_data.hdf5`), its
/// `data` folder, or the `main_data.hdf5` file itself. The result is validated.
pub fn read_minari(path: impl AsRef<Path>) -> Result<Dataset, DataError> {
    let (h5_path, json_path) = locate(path.as_ref())?;
    let ctx = Ctx::new(&h5_path);
    let file = ctx.open()?;
    let root: &hdf5::Group = &file;

    let mut episodes: Vec<(u64, String)> = Vec::new();
    for name in root.member_names().map_err(|e| ctx.h5_error("/", &e))? {
        if let Some(id) = name.strip_prefix("episode_") {
            let id = id.parse::<u64>().map_err(|_| {
                ctx.err(DataErrorKind::Invalid(format!(
                    "`{name}`: not an `episode_{{id}}` name"
                )))
            })?;
            episodes.push((id, name));
        }
    }
    if episodes.is_empty() {
        return Err(ctx.err(DataErrorKind::Invalid(
            "no `episode_{id}` groups (not a Minari dataset)".into(),
        )));
    }
    episodes.sort();

    let mut acc = Accumulator::default();
    for (_, name) in &episodes {
        let group = ctx.optional_group(root, name, name)?.ok_or_else(|| {
            ctx.err(DataErrorKind::Unsupported(format!(
                "`{name}` is not a group"
            )))
        })?;
        read_episode(&ctx, &group, name, &mut acc)?;
    }
    let (obs_dim, act_dim) = match acc.dims {
        Some((_, o, a)) => (o, a),
        None => {
            return Err(ctx.err(DataErrorKind::Invalid("every episode is empty".into())));
        }
    };

    let mut metadata = BTreeMap::new();
    ctx.read_attrs(root, "/", &mut metadata)?;
    if let Some(json) = &json_path {
        read_metadata_json(json, &mut metadata)?;
    }
    let (infos, dropped) = merge_infos(acc.infos);
    if !dropped.is_empty() {
        metadata.insert(
            "d3d/dropped_infos".into(),
            MetaValue::Str(dropped.join(",")),
        );
    }

    let dataset = Dataset {
        obs_dim,
        act_dim,
        observations: acc.observations,
        actions: acc.actions,
        rewards: acc.rewards,
        terminals: acc.terminals,
        timeouts: acc.timeouts,
        next_observations: Some(acc.next_observations),
        infos,
        metadata,
    };
    dataset
        .validate()
        .map_err(|e| DataError::from_dataset(&h5_path, e))?;
    Ok(dataset)
}

/// `main_data.hdf5` and, when present, `metadata.json` beside it.
fn locate(path: &Path) -> Result<(PathBuf, Option<PathBuf>), DataError> {
    let not_found = || DataError::new(path, DataErrorKind::NotFound);
    if !path
        .try_exists()
        .map_err(|e| DataError::new(path, DataErrorKind::Io(e.to_string())))?
    {
        return Err(not_found());
    }
    let h5 = if path.is_dir() {
        let candidates = [
            path.join("data").join("main_data.hdf5"),
            path.join("main_data.hdf5"),
        ];
        candidates
            .into_iter()
            .find(|p| p.is_file())
            .ok_or_else(|| {
                DataError::new(
                    path,
                    DataErrorKind::Invalid(
                        "a Minari dataset folder needs data/main_data.hdf5".into(),
                    ),
                )
            })?
    } else {
        path.to_path_buf()
    };
    let json = h5
        .parent()
        .map(|d| d.join("metadata.json"))
        .filter(|p| p.is_file());
    Ok((h5, json))
}

/// The concatenated episodes so far.
#[derive(Default)]
struct Accumulator {
    /// (first non-empty episode's name, obs_dim, act_dim)
    dims: Option<(String, usize, usize)>,
    observations: Vec<f32>,
    next_observations: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminals: Vec<bool>,
    timeouts: Vec<bool>,
    /// Per episode: (T, its infos arrays).
    infos: Vec<(usize, BTreeMap<String, Array>)>,
}

fn read_episode(
    ctx: &Ctx,
    group: &hdf5::Group,
    ep: &str,
    acc: &mut Accumulator,
) -> Result<(), DataError> {
    let box_only = |field: &str, what: &str| -> Result<hdf5::Dataset, DataError> {
        let key = format!("{ep}/{field}");
        match ctx.member_type(group, &key, field)? {
            None => Err(ctx.err(DataErrorKind::MissingKey(key))),
            Some(hdf5::LocationType::Dataset) => {
                group.dataset(field).map_err(|e| ctx.h5_error(&key, &e))
            }
            Some(_) => Err(ctx.err(DataErrorKind::Unsupported(format!(
                "`{key}` is a group (a Dict or Tuple {what} space); only Box {what}s are supported"
            )))),
        }
    };
    let key = |field: &str| format!("{ep}/{field}");
    let obs = ctx.read_f32_rows(
        &box_only("observations", "observation")?,
        &key("observations"),
    )?;
    let act = ctx.read_f32_rows(&box_only("actions", "action")?, &key("actions"))?;
    let rew = ctx.read_f32_rows(
        &ctx.dataset(group, &key("rewards"), "rewards")?,
        &key("rewards"),
    )?;
    if rew.cols != 1 {
        return Err(ctx.err(DataErrorKind::Shape {
            key: key("rewards"),
            shape: vec![rew.rows, rew.cols],
            expected: "[T]".into(),
        }));
    }
    let flags = |field: &str| -> Result<Vec<bool>, DataError> {
        ctx.read_flags(&ctx.dataset(group, &key(field), field)?, &key(field))
    };
    let terminations = flags("terminations")?;
    let mut truncations = flags("truncations")?;

    let t = rew.rows;
    for (field, len) in [
        ("actions", act.rows),
        ("terminations", terminations.len()),
        ("truncations", truncations.len()),
    ] {
        if len != t {
            return Err(ctx.err(DataErrorKind::LengthMismatch {
                key: key(field),
                len,
                other_key: key("rewards"),
                other_len: t,
            }));
        }
    }
    if obs.rows != t + 1 {
        return Err(ctx.err(DataErrorKind::Shape {
            key: key("observations"),
            shape: vec![obs.rows, obs.cols],
            expected: format!("T+1 = {} rows (one more than `{}`)", t + 1, key("rewards")),
        }));
    }
    if t == 0 {
        return Ok(());
    }
    match &acc.dims {
        None => acc.dims = Some((ep.to_string(), obs.cols, act.cols)),
        Some((first, o, a)) => {
            for (field, rows, got, want) in [
                ("observations", &obs, obs.cols, *o),
                ("actions", &act, act.cols, *a),
            ] {
                if got != want {
                    return Err(ctx.err(DataErrorKind::Shape {
                        key: key(field),
                        shape: vec![rows.rows, got],
                        expected: format!("{want} columns like `{first}/{field}`"),
                    }));
                }
            }
        }
    }
    check_finite(ctx, &key("observations"), &obs)?;
    check_finite(ctx, &key("actions"), &act)?;
    check_finite(ctx, &key("rewards"), &rew)?;

    let d = obs.cols;
    acc.observations.extend_from_slice(&obs.data[..t * d]);
    acc.next_observations.extend_from_slice(&obs.data[d..]);
    acc.actions.extend_from_slice(&act.data);
    acc.rewards.extend_from_slice(&rew.data);
    if let (Some(last_term), Some(last_trunc)) = (terminations.last(), truncations.last_mut()) {
        if !*last_term && !*last_trunc {
            *last_trunc = true;
        }
    }
    acc.terminals.extend_from_slice(&terminations);
    acc.timeouts.extend_from_slice(&truncations);
    let infos = match ctx.optional_group(group, &key("infos"), "infos")? {
        Some(g) => ctx.read_arrays(&g, &key("infos"))?,
        None => BTreeMap::new(),
    };
    acc.infos.push((t, infos));
    Ok(())
}

fn check_finite(ctx: &Ctx, key: &str, rows: &Rows<f32>) -> Result<(), DataError> {
    match rows.data.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(ctx.err(DataErrorKind::NonFinite {
            key: key.to_string(),
            row: i / rows.cols.max(1),
            value: f64::from(rows.data[i]),
        })),
        None => Ok(()),
    }
}

/// Concatenates the infos arrays every episode has consistently; returns them and the names
/// of the dropped ones.
fn merge_infos(
    episodes: Vec<(usize, BTreeMap<String, Array>)>,
) -> (BTreeMap<String, Array>, Vec<String>) {
    let mut keys: Vec<String> = episodes
        .iter()
        .flat_map(|(_, m)| m.keys().cloned())
        .collect();
    keys.sort();
    keys.dedup();
    let mut kept = BTreeMap::new();
    let mut dropped = Vec::new();
    for key in keys {
        match merge_one(&episodes, &key) {
            Some(a) => {
                kept.insert(key, a);
            }
            None => dropped.push(key),
        }
    }
    (kept, dropped)
}

fn merge_one(episodes: &[(usize, BTreeMap<String, Array>)], key: &str) -> Option<Array> {
    let first = episodes.first()?.1.get(key)?;
    let tail: Vec<usize> = first.shape.iter().skip(1).copied().collect();
    let row_len = first.row_len();
    let mut data = empty_like(&first.data);
    let mut rows = 0;
    for (t, infos) in episodes {
        let a = infos.get(key)?;
        if a.shape.get(1..) != Some(&tail[..]) || !(a.rows() == *t || a.rows() == t + 1) {
            return None;
        }
        extend(&mut data, &a.data, t * row_len)?;
        rows += t;
    }
    let mut shape = vec![rows];
    shape.extend(tail);
    Array::new(shape, data).ok()
}

fn empty_like(d: &ArrayData) -> ArrayData {
    match d {
        ArrayData::F32(_) => ArrayData::F32(Vec::new()),
        ArrayData::F64(_) => ArrayData::F64(Vec::new()),
        ArrayData::I64(_) => ArrayData::I64(Vec::new()),
        ArrayData::Bool(_) => ArrayData::Bool(Vec::new()),
    }
}

/// Appends the first `n` values of `src` to `dst`; `None` when the dtypes differ.
fn extend(dst: &mut ArrayData, src: &ArrayData, n: usize) -> Option<()> {
    match (dst, src) {
        (ArrayData::F32(d), ArrayData::F32(s)) => d.extend_from_slice(s.get(..n)?),
        (ArrayData::F64(d), ArrayData::F64(s)) => d.extend_from_slice(s.get(..n)?),
        (ArrayData::I64(d), ArrayData::I64(s)) => d.extend_from_slice(s.get(..n)?),
        (ArrayData::Bool(d), ArrayData::Bool(s)) => d.extend_from_slice(s.get(..n)?),
        _ => return None,
    }
    Some(())
}

/// `metadata.json`'s scalar entries (lists and objects as JSON text), plus `env_id` from
/// `env_spec` (a JSON string or object with an `id`).
fn read_metadata_json(path: &Path, out: &mut BTreeMap<String, MetaValue>) -> Result<(), DataError> {
    let fail = |m: String| DataError::new(path, DataErrorKind::Invalid(m));
    let text = std::fs::read_to_string(path)
        .map_err(|e| DataError::new(path, DataErrorKind::Io(e.to_string())))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| fail(format!("invalid JSON: {e}")))?;
    let serde_json::Value::Object(map) = value else {
        return Err(fail("expected a JSON object".into()));
    };
    for (k, v) in &map {
        if let Some(m) = json_meta(v) {
            out.insert(k.clone(), m);
        }
    }
    let spec = match map.get("env_spec") {
        Some(serde_json::Value::String(s)) => serde_json::from_str::<serde_json::Value>(s).ok(),
        Some(v @ serde_json::Value::Object(_)) => Some(v.clone()),
        _ => None,
    };
    if let Some(id) = spec
        .as_ref()
        .and_then(|s| s.get("id"))
        .and_then(|v| v.as_str())
    {
        out.insert("env_id".into(), MetaValue::Str(id.to_string()));
    }
    Ok(())
}

fn json_meta(v: &serde_json::Value) -> Option<MetaValue> {
    use serde_json::Value as J;
    Some(match v {
        J::Null => return None,
        J::Bool(b) => MetaValue::Bool(*b),
        J::Number(n) => match n.as_i64() {
            Some(i) => MetaValue::Int(i),
            None => MetaValue::Float(n.as_f64()?),
        },
        J::String(s) => MetaValue::Str(s.clone()),
        J::Array(_) | J::Object(_) => MetaValue::Str(v.to_string()),
    })
}
