//! write_d4rl → read_d4rl gives back the identical dataset (D4RL layout, reference-facts.md
//! "Datasets"): arrays, next_observations, infos of every dtype, metadata, and a trailing
//! unfinished episode; the write is atomic; `info` reports the documented JSON keys.
#![allow(clippy::unwrap_used)] // tests may unwrap; library code never does

mod common;

use d3d_data::{info, read_any, read_d4rl, write_d4rl, DataErrorKind, Format};

#[test]
fn write_then_read_is_identical() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sample.hdf5");
    let d = common::sample_dataset();
    write_d4rl(&path, &d).unwrap();
    let back = read_d4rl(&path).unwrap();
    assert_eq!(back, d);
    let (any, format) = read_any(&path).unwrap();
    assert_eq!((any, format), (d.clone(), Format::D4rl));

    let eps = back.episodes();
    assert_eq!(eps.len(), 3);
    let last = eps[2];
    assert_eq!(
        (last.start, last.end, last.terminated, last.truncated),
        (5, 7, false, true)
    );
    // Only the final file is left in the folder: no temporary files.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("sample.hdf5")]);
    // The file has the mode of any newly created file (not the temporary file's 0600).
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let plain = dir.path().join("plain");
        std::fs::write(&plain, b"").unwrap();
        let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode();
        assert_eq!(mode(&path), mode(&plain));
    }
}

#[test]
fn without_optional_parts() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("plain.hdf5");
    let mut d = common::sample_dataset();
    d.next_observations = None;
    d.infos.clear();
    d.metadata.clear();
    write_d4rl(&path, &d).unwrap();
    assert_eq!(read_d4rl(&path).unwrap(), d);
}

#[test]
fn a_missing_folder_is_made() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("data").join("sub").join("new.hdf5");
    let d = common::sample_dataset();
    write_d4rl(&path, &d).unwrap();
    assert_eq!(read_d4rl(&path).unwrap(), d);
}

#[test]
fn a_failed_write_leaves_the_old_file_and_no_temporary() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("keep.hdf5");
    let good = common::sample_dataset();
    write_d4rl(&path, &good).unwrap();
    let before = std::fs::read(&path).unwrap();

    let mut bad = good.clone();
    bad.actions[5] = f32::NAN;
    let e = write_d4rl(&path, &bad).unwrap_err();
    assert!(
        matches!(e.kind, DataErrorKind::NonFinite { ref key, row: 2, .. } if key == "actions"),
        "{e}"
    );
    assert!(
        e.to_string().starts_with(&path.display().to_string()),
        "{e}"
    );

    let mut bad = good.clone();
    bad.metadata
        .insert("a//b".into(), d3d_core::MetaValue::Int(1));
    assert!(write_d4rl(&path, &bad).is_err());
    let mut bad = good.clone();
    bad.metadata
        .insert("nul".into(), d3d_core::MetaValue::Str("a\0b".into()));
    let e = write_d4rl(&path, &bad).unwrap_err();
    assert!(!e.to_string().contains('\n'), "{e}");

    assert_eq!(std::fs::read(&path).unwrap(), before);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);

    // Overwriting with a valid dataset replaces the file.
    let mut other = good.clone();
    other.rewards[0] = 42.0;
    write_d4rl(&path, &other).unwrap();
    assert_eq!(read_d4rl(&path).unwrap().rewards[0], 42.0);

    // a folder that cannot be made (a file is in the way) is an error naming the path
    let under_file = path.join("x.hdf5");
    let e = write_d4rl(&under_file, &good).unwrap_err();
    assert!(
        e.to_string().starts_with(&under_file.display().to_string()),
        "{e}"
    );
    assert!(e.to_string().contains("cannot create the folder"), "{e}");
    assert!(!e.to_string().contains('\n'));
}

#[test]
fn info_reports_the_documented_keys() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sample.hdf5");
    let d = common::sample_dataset();
    write_d4rl(&path, &d).unwrap();

    let plain = serde_json::to_value(info(&path, None).unwrap()).unwrap();
    let keys: Vec<&str> = plain
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    let mut expected = vec![
        "format",
        "transitions",
        "episodes",
        "obs_dim",
        "act_dim",
        "return_mean",
        "return_std",
        "return_min",
        "return_max",
        // the sample has infos/success: its episodes have 1 success step each, none > 25
        "success_rate",
    ];
    let mut sorted = keys.clone();
    sorted.sort();
    expected.sort();
    assert_eq!(sorted, expected);
    assert_eq!(plain["format"], "d4rl");
    assert_eq!(plain["transitions"], 7);
    assert_eq!(plain["episodes"], 3);
    assert_eq!(plain["obs_dim"], 3);
    assert_eq!(plain["act_dim"], 2);
    assert_eq!(plain["success_rate"], 0.0);
    // rewards i - 2.5: episode returns -4.5 ([0,3)), 2.0 ([3,5)), 6.0 ([5,7), unfinished).
    assert_eq!(plain["return_min"].as_f64().unwrap(), -4.5);
    assert_eq!(plain["return_max"].as_f64().unwrap(), 6.0);
    let s = d.stats();
    assert!((s.return_mean - 3.5 / 3.0).abs() < 1e-12);
    assert_eq!(plain["return_mean"].as_f64().unwrap(), s.return_mean);
    assert_eq!(plain["return_std"].as_f64().unwrap(), s.return_std);

    let scored = info(&path, Some("Hopper-v4")).unwrap();
    let want = d3d_core::scores::normalized_score("Hopper-v4", s.return_mean).unwrap();
    assert_eq!(scored.normalized_score, Some(want));
    let v = serde_json::to_value(&scored).unwrap();
    assert_eq!(v.as_object().unwrap().len(), 11);
    assert_eq!(v["normalized_score"].as_f64().unwrap(), want);

    let e = info(&path, Some("CartPole-v1")).unwrap_err();
    assert_eq!(e.kind, DataErrorKind::UnknownEnv("CartPole-v1".into()));
    assert!(e.to_string().contains("sample.hdf5"));
}
