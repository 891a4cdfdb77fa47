//! Files made by the reference packages read correctly: an h5py file in D4RL layout (bool
//! enum flags, u8/f32 flags, [N, 1] rewards, metadata as datasets and attributes, infos), a
//! Minari dataset made by `minari.create_dataset_from_buffers` from Hopper-v5 episodes, and
//! h5py reading a file d3d wrote. Layouts: ../shared/design/reference-facts.md "Datasets";
//! the reference files and expected numbers come from tests/ref/make_refs.py.
#![allow(clippy::unwrap_used)] // tests may unwrap; library code never does

mod common;

use common::{f64_of, make_ref, usize_of};
use d3d_core::{ArrayData, MetaValue};
use d3d_data::{read_any, read_d4rl, read_minari, write_d4rl, DataErrorKind, Format};

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-9 * (1.0 + b.abs()),
        "{what}: {a} vs {b}"
    );
}

fn rows(flags: &[bool]) -> Vec<usize> {
    flags
        .iter()
        .enumerate()
        .filter(|(_, f)| **f)
        .map(|(i, _)| i)
        .collect()
}

#[test]
fn h5py_d4rl_file_reads() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("h5py.hdf5");
    let want = make_ref("d4rl", &path);
    let d = read_d4rl(&path).unwrap();

    assert_eq!(d.len(), usize_of(&want, "transitions"));
    assert_eq!(
        (d.obs_dim, d.act_dim),
        (usize_of(&want, "obs_dim"), usize_of(&want, "act_dim"))
    );
    let sum = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>();
    close(sum(&d.observations), f64_of(&want, "obs_sum"), "obs_sum");
    close(sum(&d.actions), f64_of(&want, "act_sum"), "act_sum");
    assert_eq!(d.observation(1), &[0.5, 0.625, 0.75, 0.875]);
    assert_eq!(d.next_observation(1), Some(&[1.0, 1.125, 1.25, 1.375][..]));
    let as_rows = |k: &str| -> Vec<usize> {
        want[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect()
    };
    assert_eq!(rows(&d.terminals), as_rows("terminal_rows"));
    assert_eq!(rows(&d.timeouts), as_rows("timeout_rows"));

    let s = d.stats();
    assert_eq!(s.episodes, usize_of(&want, "episodes"));
    for (got, key) in [
        (s.return_mean, "return_mean"),
        (s.return_std, "return_std"),
        (s.return_min, "return_min"),
        (s.return_max, "return_max"),
    ] {
        close(got, f64_of(&want, key), key);
    }
    assert!(d.episodes().last().unwrap().truncated);

    // infos: numeric datasets kept with their dtype (nested ones by path); strings are not.
    let keys: Vec<&str> = d.infos.keys().map(String::as_str).collect();
    assert_eq!(keys, vec!["action_log_probs", "goal/reached", "qpos"]);
    let qpos = &d.infos["qpos"];
    assert_eq!(qpos.shape, vec![13, 3]);
    match &qpos.data {
        ArrayData::F64(v) => close(v.iter().sum(), f64_of(&want, "qpos_sum"), "qpos_sum"),
        other => panic!("qpos should be float64, got {}", other.dtype_name()),
    }
    assert!(matches!(
        d.infos["action_log_probs"].data,
        ArrayData::F32(_)
    ));
    assert_eq!(
        d.infos["goal/reached"].data,
        ArrayData::Bool(d.terminals.clone())
    );

    // metadata: scalar datasets (fixed and variable-length strings), group and root attributes;
    // the non-scalar `metadata/policy/fc0/weight` is not kept.
    let meta = &want["metadata"];
    let expect = |k: &str| -> MetaValue {
        match &meta[k] {
            serde_json::Value::String(s) => MetaValue::Str(s.clone()),
            serde_json::Value::Bool(b) => MetaValue::Bool(*b),
            v if v.is_i64() => MetaValue::Int(v.as_i64().unwrap()),
            v => MetaValue::Float(v.as_f64().unwrap()),
        }
    };
    let want_keys: Vec<&str> = meta
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    let mut got_keys: Vec<&str> = d.metadata.keys().map(String::as_str).collect();
    got_keys.sort();
    let mut want_sorted = want_keys.clone();
    want_sorted.sort();
    assert_eq!(got_keys, want_sorted);
    for k in want_keys {
        assert_eq!(d.metadata[k], expect(k), "metadata `{k}`");
    }

    let (any, format) = read_any(&path).unwrap();
    assert_eq!(format, Format::D4rl);
    assert_eq!(any, d);

    // The same data with u8 terminals, f32 timeouts and [N, 1] rewards reads the same.
    let path_u8 = dir.path().join("h5py_u8.hdf5");
    make_ref("d4rl-u8", &path_u8);
    assert_eq!(read_d4rl(&path_u8).unwrap(), d);
}

#[test]
fn h5py_reads_what_d3d_writes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d3d.hdf5");
    let d = common::sample_dataset();
    write_d4rl(&path, &d).unwrap();
    let seen = make_ref("check", &path);
    let ds = &seen["datasets"];
    let dtype = |k: &str| {
        ds[k]["dtype"]
            .as_str()
            .unwrap_or_else(|| panic!("h5py sees no `{k}`: {ds}"))
            .to_string()
    };
    assert_eq!(dtype("observations"), "float32");
    assert_eq!(dtype("actions"), "float32");
    assert_eq!(dtype("rewards"), "float32");
    assert_eq!(dtype("terminals"), "bool");
    assert_eq!(dtype("timeouts"), "bool");
    assert_eq!(dtype("next_observations"), "float32");
    assert_eq!(dtype("infos/qpos"), "float64");
    assert_eq!(dtype("infos/success"), "bool");
    assert_eq!(dtype("infos/goal/id"), "int64");
    assert_eq!(ds["observations"]["shape"], serde_json::json!([7, 3]));
    assert_eq!(ds["rewards"]["shape"], serde_json::json!([7]));
    assert_eq!(seen["terminal_rows"], serde_json::json!([2]));
    assert_eq!(seen["timeout_rows"], serde_json::json!([4]));
    assert_eq!(seen["algorithm"], "SAC");
    let obs_sum: f64 = d.observations.iter().map(|&x| f64::from(x)).sum();
    close(seen["obs_sum"].as_f64().unwrap(), obs_sum, "obs_sum");
}

#[test]
fn minari_dataset_reads() {
    let dir = tempfile::tempdir().unwrap();
    let want = make_ref("minari", dir.path());
    let folder = std::path::PathBuf::from(want["path"].as_str().unwrap());
    let d = read_minari(&folder).unwrap();

    let lengths: Vec<usize> = want["lengths"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(d.len(), usize_of(&want, "transitions"));
    assert_eq!(d.len(), lengths.iter().sum::<usize>());
    assert_eq!(
        (d.obs_dim, d.act_dim),
        (usize_of(&want, "obs_dim"), usize_of(&want, "act_dim"))
    );
    let eps = d.episodes();
    assert_eq!(eps.len(), usize_of(&want, "episodes"));
    assert_eq!(eps.iter().map(|e| e.len()).collect::<Vec<_>>(), lengths);
    assert_eq!(
        eps.iter().filter(|e| e.terminated).count(),
        usize_of(&want, "terminated_episodes")
    );
    let s = d.stats();
    for (got, key) in [
        (s.return_mean, "return_mean"),
        (s.return_std, "return_std"),
        (s.return_min, "return_min"),
        (s.return_max, "return_max"),
    ] {
        close(got, f64_of(&want, key), key);
    }
    // next_observations[t] is observations[t + 1] inside an episode.
    for e in &eps {
        for t in e.start..e.end - 1 {
            assert_eq!(d.next_observation(t).unwrap(), d.observation(t + 1));
        }
    }
    assert_eq!(
        d.metadata["env_id"],
        MetaValue::Str(want["env_id"].as_str().unwrap().into())
    );
    assert_eq!(
        d.metadata["dataset_id"],
        MetaValue::Str(want["dataset_id"].as_str().unwrap().into())
    );
    assert_eq!(d.metadata["total_steps"], MetaValue::Int(d.len() as i64));
    // infos had T+1 rows (reset info first): row t is the info of observation t.
    let step = &d.infos["step"];
    assert_eq!(step.shape, vec![d.len()]);
    let ArrayData::I64(step) = &step.data else {
        panic!("infos/step should be int64")
    };
    for e in &eps {
        let within: Vec<i64> = (0..e.len() as i64).collect();
        assert_eq!(&step[e.start..e.end], &within[..]);
    }
    assert!(matches!(d.infos["x"].data, ArrayData::F64(_)));
    assert!(!d.metadata.contains_key("d3d/dropped_infos"));

    // The same dataset through its data folder, its main_data.hdf5, and read_any.
    let h5 = folder.join("data/main_data.hdf5");
    assert_eq!(read_minari(folder.join("data")).unwrap(), d);
    assert_eq!(read_minari(&h5).unwrap(), d);
    assert_eq!(read_any(&folder).unwrap(), (d.clone(), Format::Minari));
    assert_eq!(read_any(&h5).unwrap(), (d.clone(), Format::Minari));
    let info = d3d_data::info(&folder, Some("Hopper-v5")).unwrap();
    assert_eq!(info.format, Format::Minari);
    assert_eq!(info.stats.episodes, eps.len());
}

#[test]
fn minari_dict_observations_are_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let want = make_ref("minari-dict", dir.path());
    let folder = std::path::PathBuf::from(want["path"].as_str().unwrap());
    let e = read_minari(&folder).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e.kind, DataErrorKind::Unsupported(_)), "{msg}");
    assert!(
        msg.contains("main_data.hdf5") && msg.contains("episode_0/observations"),
        "{msg}"
    );
    assert!(msg.contains("only Box observations are supported"), "{msg}");
    assert!(!msg.contains('\n'));
    assert!(read_any(&folder).is_err());
}
