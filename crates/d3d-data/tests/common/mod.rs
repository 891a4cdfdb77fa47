//! Test helpers: the reference Python (h5py, minari) behind `tests/ref/make_refs.py`, and a
//! small D4RL-layout dataset built in Rust (layouts: ../shared/design/reference-facts.md).
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use d3d_core::{Array, ArrayData, Dataset, MetaValue};

/// The reference interpreter: `$D3D_PYREF`, else the project's venv. A missing interpreter
/// fails the test (these tests never skip silently).
pub fn python() -> PathBuf {
    let default = concat!(env!("CARGO_MANIFEST_DIR"), "/../../.deps/pyref/bin/python");
    let py = std::env::var_os("D3D_PYREF")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(default));
    assert!(
        py.exists(),
        "reference Python not found at {} (set D3D_PYREF to a Python with h5py, numpy, minari, \
         gymnasium[mujoco]; `scripts/deps.sh test` makes .deps/pyref)",
        py.display()
    );
    py
}

/// Runs `make_refs.py <cmd> <arg>` and parses the JSON it prints.
pub fn make_ref(cmd: &str, arg: &Path) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/ref/make_refs.py");
    let out = Command::new(python())
        .arg(&script)
        .arg(cmd)
        .arg(arg)
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python().display()));
    assert!(
        out.status.success(),
        "make_refs.py {cmd} failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().unwrap_or_default();
    serde_json::from_str(line)
        .unwrap_or_else(|e| panic!("make_refs.py {cmd}: bad JSON ({e}): {stdout}"))
}

pub fn f64_of(v: &serde_json::Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("`{key}` missing in {v}"))
}

pub fn usize_of(v: &serde_json::Value, key: &str) -> usize {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("`{key}` missing in {v}")) as usize
}

/// 7 transitions, obs 3, act 2: episodes [0,3) terminal, [3,5) timeout, [5,7) unfinished; with
/// next_observations, infos of every dtype (one nested) and metadata of every kind.
pub fn sample_dataset() -> Dataset {
    let n = 7;
    let mut d = Dataset::new(
        3,
        2,
        (0..n * 3).map(|i| i as f32 * 0.5 - 3.0).collect(),
        (0..n * 2).map(|i| (i as f32).sin()).collect(),
        (0..n).map(|i| i as f32 - 2.5).collect(),
        vec![false, false, true, false, false, false, false],
        vec![false, false, false, false, true, false, false],
    )
    .expect("valid sample");
    d.next_observations = Some((0..n * 3).map(|i| i as f32 * 0.5 - 1.5).collect());
    let mut infos = BTreeMap::new();
    infos.insert(
        "qpos".to_string(),
        Array::new(
            vec![n, 4],
            ArrayData::F64((0..n * 4).map(|i| i as f64 / 3.0).collect()),
        )
        .expect("qpos"),
    );
    infos.insert(
        "action_log_probs".to_string(),
        Array::new(
            vec![n],
            ArrayData::F32((0..n).map(|i| -(i as f32)).collect()),
        )
        .expect("alp"),
    );
    infos.insert(
        "goal/id".to_string(),
        Array::new(vec![n, 1], ArrayData::I64((0..n as i64).collect())).expect("id"),
    );
    infos.insert(
        "success".to_string(),
        Array::new(
            vec![n],
            ArrayData::Bool((0..n).map(|i| i % 3 == 0).collect()),
        )
        .expect("success"),
    );
    d.infos = infos;
    d.metadata
        .insert("algorithm".into(), MetaValue::Str("SAC".into()));
    d.metadata
        .insert("iteration".into(), MetaValue::Int(1_000_000));
    d.metadata.insert("discount".into(), MetaValue::Float(0.99));
    d.metadata
        .insert("deterministic".into(), MetaValue::Bool(true));
    d.metadata.insert(
        "policy/nonlinearity".into(),
        MetaValue::Str("relu ünïcode".into()),
    );
    d.validate().expect("valid sample with extras");
    d
}
