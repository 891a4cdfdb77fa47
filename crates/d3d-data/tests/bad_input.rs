//! Bad files give an `Err` (never a panic) whose message is one line naming the file: missing,
//! truncated, garbage, empty, missing key, wrong dtype/rank, different lengths, NaN, and the
//! Minari-specific ones (no data/main_data.hdf5, T observations instead of T+1, bad JSON).
//! Layouts: ../shared/design/reference-facts.md "Datasets".
#![allow(clippy::unwrap_used)] // tests may unwrap; library code never does

mod common;

use std::path::{Path, PathBuf};

use d3d_data::{info, read_any, read_d4rl, read_minari, write_d4rl, DataError, DataErrorKind};

/// The error is one line that names `path`; returns it for further checks.
fn one_line(r: Result<impl std::fmt::Debug, DataError>, path: &Path) -> DataError {
    let e = r.expect_err("bad input must be an error");
    let msg = e.to_string();
    assert!(
        !msg.contains('\n') && !msg.contains('\r'),
        "multi-line error: {msg:?}"
    );
    assert!(
        msg.contains(&path.display().to_string()),
        "error does not name {}: {msg}",
        path.display()
    );
    assert!(msg.len() < 600, "error too long: {msg}");
    e
}

/// Every reader on `path` errs with one line naming the file.
fn all_readers_fail(path: &Path) -> DataError {
    one_line(read_any(path), path);
    one_line(info(path, None), path);
    one_line(read_d4rl(path), path)
}

/// A D4RL-layout file written with the hdf5 crate, `edit` choosing what to put in it.
fn h5_file(dir: &Path, name: &str, edit: impl FnOnce(&hdf5::File)) -> PathBuf {
    let path = dir.join(name);
    let f = hdf5::File::create(&path).unwrap();
    edit(&f);
    f.close().unwrap();
    path
}

fn put<T: hdf5::H5Type>(f: &hdf5::Group, name: &str, shape: &[usize], data: &[T]) {
    f.new_dataset::<T>()
        .shape(shape)
        .create(name)
        .unwrap()
        .write_raw(data)
        .unwrap();
}

/// observations [n, 2], actions [n, 1], rewards [n], terminals / timeouts [n] bool.
fn d4rl_parts(f: &hdf5::File, n: usize, skip: &str) {
    type Writer<'a> = Box<dyn Fn() + 'a>;
    let parts: [(&str, Writer); 5] = [
        (
            "observations",
            Box::new(|| put(f, "observations", &[n, 2], &vec![0.5f32; n * 2])),
        ),
        (
            "actions",
            Box::new(|| put(f, "actions", &[n, 1], &vec![0.1f32; n])),
        ),
        (
            "rewards",
            Box::new(|| put(f, "rewards", &[n], &vec![1.0f32; n])),
        ),
        (
            "terminals",
            Box::new(|| put(f, "terminals", &[n], &vec![false; n])),
        ),
        (
            "timeouts",
            Box::new(|| put(f, "timeouts", &[n], &vec![false; n])),
        ),
    ];
    for (name, write) in parts {
        if name != skip {
            write();
        }
    }
}

#[test]
fn missing_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nope.hdf5");
    let e = all_readers_fail(&path);
    assert_eq!(e.kind, DataErrorKind::NotFound);
    assert_eq!(
        one_line(read_minari(&path), &path).kind,
        DataErrorKind::NotFound
    );
}

/// A FIFO or a device is refused before HDF5 opens it (a FIFO would block the open until a
/// writer came).
#[cfg(unix)]
#[test]
fn fifos_and_devices_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("data.hdf5");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    for path in [fifo.as_path(), std::path::Path::new("/dev/zero")] {
        let e = all_readers_fail(path);
        assert!(
            e.to_string().contains("not a regular file"),
            "{}: {e}",
            path.display()
        );
    }
}

#[test]
fn truncated_garbage_and_empty_files() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.hdf5");
    write_d4rl(&good, &common::sample_dataset()).unwrap();
    let bytes = std::fs::read(&good).unwrap();

    let cut = dir.path().join("cut.hdf5");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = all_readers_fail(&cut);
    assert!(matches!(e.kind, DataErrorKind::NotHdf5(_)), "{e}");
    one_line(read_minari(&cut), &cut);

    let garbage = dir.path().join("garbage.hdf5");
    std::fs::write(&garbage, b"this is not an HDF5 file\n\x00\x01\x02 at all").unwrap();
    let e = all_readers_fail(&garbage);
    assert!(matches!(e.kind, DataErrorKind::NotHdf5(_)), "{e}");

    let empty = dir.path().join("empty.hdf5");
    std::fs::write(&empty, b"").unwrap();
    all_readers_fail(&empty);

    // A good header with the middle overwritten by garbage.
    let mut mangled = bytes.clone();
    let n = mangled.len();
    for (i, b) in mangled[n / 8..n / 2].iter_mut().enumerate() {
        *b = (i * 131 % 251) as u8;
    }
    let corrupt = dir.path().join("corrupt.hdf5");
    std::fs::write(&corrupt, &mangled).unwrap();
    let r = read_d4rl(&corrupt);
    if r.is_err() {
        one_line(r, &corrupt);
    }
}

#[test]
fn missing_key() {
    let dir = tempfile::tempdir().unwrap();
    let path = h5_file(dir.path(), "no_timeouts.hdf5", |f| {
        d4rl_parts(f, 6, "timeouts")
    });
    let e = all_readers_fail(&path);
    assert_eq!(e.kind, DataErrorKind::MissingKey("timeouts".into()));
    assert!(e.to_string().contains("missing `timeouts`"), "{e}");
}

#[test]
fn different_lengths_name_both_keys() {
    let dir = tempfile::tempdir().unwrap();
    let path = h5_file(dir.path(), "lengths.hdf5", |f| {
        d4rl_parts(f, 6, "rewards");
        put(f, "rewards", &[5], &[1.0f32; 5]);
    });
    let e = all_readers_fail(&path);
    let msg = e.to_string();
    assert!(
        msg.contains("`rewards` has 5 rows but `observations` has 6"),
        "{msg}"
    );

    let path = h5_file(dir.path(), "next.hdf5", |f| {
        d4rl_parts(f, 6, "");
        put(f, "next_observations", &[6, 3], &[0.0f32; 18]);
    });
    assert!(all_readers_fail(&path)
        .to_string()
        .contains("next_observations"));

    let path = h5_file(dir.path(), "infos.hdf5", |f| {
        d4rl_parts(f, 6, "");
        let g = f.create_group("infos").unwrap();
        put(&g, "qpos", &[4, 2], &[0.0f64; 8]);
    });
    let msg = all_readers_fail(&path).to_string();
    assert!(
        msg.contains("`infos/qpos` has 4 rows") && msg.contains("6"),
        "{msg}"
    );
}

#[test]
fn non_finite_values_name_key_and_row() {
    let dir = tempfile::tempdir().unwrap();
    let path = h5_file(dir.path(), "nan.hdf5", |f| {
        d4rl_parts(f, 6, "observations");
        let mut obs = vec![0.5f32; 12];
        obs[7] = f32::NAN;
        put(f, "observations", &[6, 2], &obs);
    });
    let e = all_readers_fail(&path);
    assert!(
        matches!(e.kind, DataErrorKind::NonFinite { ref key, row: 3, .. } if key == "observations"),
        "{e}"
    );

    let path = h5_file(dir.path(), "inf.hdf5", |f| {
        d4rl_parts(f, 6, "rewards");
        put(
            f,
            "rewards",
            &[6],
            &[1.0, 1.0, 1.0, 1.0, f32::NEG_INFINITY, 1.0],
        );
    });
    let msg = all_readers_fail(&path).to_string();
    assert!(
        msg.contains("`rewards` row 4 is not finite (-inf)"),
        "{msg}"
    );

    // f64 values beyond f32's range become infinite, and are reported as such.
    let path = h5_file(dir.path(), "big.hdf5", |f| {
        d4rl_parts(f, 6, "actions");
        put(f, "actions", &[6, 1], &[0.0f64, 0.0, 1e300, 0.0, 0.0, 0.0]);
    });
    assert!(all_readers_fail(&path)
        .to_string()
        .contains("`actions` row 2"));
}

#[test]
fn wrong_dtype_and_rank() {
    let dir = tempfile::tempdir().unwrap();
    let path = h5_file(dir.path(), "rank3.hdf5", |f| {
        d4rl_parts(f, 6, "observations");
        put(f, "observations", &[6, 2, 2], &[0.0f32; 24]);
    });
    let e = all_readers_fail(&path);
    assert!(matches!(e.kind, DataErrorKind::Shape { .. }), "{e}");

    let path = h5_file(dir.path(), "rewards2.hdf5", |f| {
        d4rl_parts(f, 6, "rewards");
        put(f, "rewards", &[6, 2], &[0.0f32; 12]);
    });
    assert!(all_readers_fail(&path)
        .to_string()
        .contains("`rewards` has shape [6, 2]"));

    let path = h5_file(dir.path(), "strings.hdf5", |f| {
        d4rl_parts(f, 2, "actions");
        let s: Vec<hdf5::types::VarLenUnicode> = vec!["a".parse().unwrap(), "b".parse().unwrap()];
        put(f, "actions", &[2], &s);
    });
    let e = all_readers_fail(&path);
    assert!(matches!(e.kind, DataErrorKind::Dtype { .. }), "{e}");

    let path = h5_file(dir.path(), "group.hdf5", |f| {
        d4rl_parts(f, 2, "observations");
        f.create_group("observations").unwrap();
    });
    all_readers_fail(&path);
}

#[test]
fn minari_problems() {
    let dir = tempfile::tempdir().unwrap();
    // A folder without data/main_data.hdf5.
    let empty = dir.path().join("empty_dataset");
    std::fs::create_dir(&empty).unwrap();
    one_line(read_minari(&empty), &empty);
    one_line(read_any(&empty), &empty);

    // observations with T rows instead of T+1.
    let folder = dir.path().join("short/data");
    std::fs::create_dir_all(&folder).unwrap();
    let h5 = h5_file(&folder, "main_data.hdf5", |f| {
        let g = f.create_group("episode_0").unwrap();
        put(&g, "observations", &[4, 2], &[0.0f64; 8]);
        put(&g, "actions", &[4, 1], &[0.0f32; 4]);
        put(&g, "rewards", &[4], &[1.0f64; 4]);
        put(&g, "terminations", &[4], &[false; 4]);
        put(&g, "truncations", &[4], &[false, false, false, true]);
    });
    let e = one_line(read_minari(dir.path().join("short")), &h5);
    assert!(
        e.to_string().contains("episode_0/observations") && e.to_string().contains("T+1 = 5"),
        "{e}"
    );
    one_line(read_any(&h5), &h5);

    // A good episode but broken metadata.json: the error names the JSON file.
    let folder = dir.path().join("badjson/data");
    std::fs::create_dir_all(&folder).unwrap();
    h5_file(&folder, "main_data.hdf5", |f| {
        let g = f.create_group("episode_0").unwrap();
        put(&g, "observations", &[3, 2], &[0.0f64; 6]);
        put(&g, "actions", &[2, 1], &[0.0f32; 2]);
        put(&g, "rewards", &[2], &[1.0f64; 2]);
        put(&g, "terminations", &[2], &[false, true]);
        put(&g, "truncations", &[2], &[false; 2]);
    });
    let json = folder.join("metadata.json");
    std::fs::write(&json, "{ not json").unwrap();
    one_line(read_minari(dir.path().join("badjson")), &json);
    std::fs::write(
        &json,
        r#"{"env_spec": "{\"id\": \"Hopper-v5\"}", "total_steps": 2}"#,
    )
    .unwrap();
    let d = read_minari(dir.path().join("badjson")).unwrap();
    assert_eq!(d.len(), 2);
    assert_eq!(
        d.metadata["env_id"],
        d3d_core::MetaValue::Str("Hopper-v5".into())
    );

    // Episodes whose last step has neither flag stay separate episodes (marked truncated).
    let folder = dir.path().join("noflags/data");
    std::fs::create_dir_all(&folder).unwrap();
    h5_file(&folder, "main_data.hdf5", |f| {
        for (id, t) in [(0, 3), (1, 2), (10, 4)] {
            let g = f.create_group(&format!("episode_{id}")).unwrap();
            put(
                &g,
                "observations",
                &[t + 1, 2],
                &vec![id as f64; 2 * (t + 1)],
            );
            put(&g, "actions", &[t, 1], &vec![0.0f32; t]);
            put(&g, "rewards", &[t], &vec![1.0f64; t]);
            put(&g, "terminations", &[t], &vec![false; t]);
            put(&g, "truncations", &[t], &vec![false; t]);
        }
    });
    let d = read_minari(dir.path().join("noflags")).unwrap();
    let eps = d.episodes();
    assert_eq!(
        eps.iter().map(|e| e.len()).collect::<Vec<_>>(),
        vec![3, 2, 4]
    );
    assert!(eps.iter().all(|e| e.truncated && !e.terminated));
    // Numeric id order: episode_10 comes last.
    assert_eq!(d.observation(8), &[10.0, 10.0]);

    // A D4RL file given to the Minari reader.
    let d4rl = h5_file(dir.path(), "d4rl.hdf5", |f| d4rl_parts(f, 3, ""));
    assert!(one_line(read_minari(&d4rl), &d4rl)
        .to_string()
        .contains("no `episode_{id}` groups"));
}
