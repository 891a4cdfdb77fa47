//! `d3d collect` writes D4RL layout (observations, actions, rewards, terminals, timeouts,
//! next_observations, infos/qpos, infos/qvel, metadata) with exactly --transitions rows per
//! policy, and the same seed gives identical arrays.

use std::process::Command;

use d3d_core::MetaValue;

fn collect(out: &std::path::Path, extra: &[&str]) {
    collect_with(out, extra, None);
}

/// `d3d collect` with `MKL_CBWR` unset (None) or set to a value.
fn collect_with(out: &std::path::Path, extra: &[&str], mkl_cbwr: Option<&str>) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_d3d"));
    match mkl_cbwr {
        Some(v) => cmd.env("MKL_CBWR", v),
        None => cmd.env_remove("MKL_CBWR"),
    };
    let o = cmd
        .args([
            "collect",
            "--env",
            "Hopper-v4",
            "--transitions",
            "3000",
            "--envs",
            "4",
        ])
        .args(["--out", out.to_str().expect("path")])
        .args(extra)
        .output()
        .expect("run d3d");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn collect_is_reproducible_and_complete() {
    let dir = tempfile::tempdir().expect("tmp");
    let (a, b, c, m) = (
        dir.path().join("a.hdf5"),
        dir.path().join("b.hdf5"),
        // a folder that does not exist yet is made
        dir.path().join("new").join("c.hdf5"),
        dir.path().join("m.hdf5"),
    );
    collect(&a, &["--policy", "random", "--seed", "5", "--noise", "0.1"]);
    collect(&b, &["--policy", "random", "--seed", "5", "--noise", "0.1"]);
    collect(&c, &["--policy", "random", "--seed", "6", "--noise", "0.1"]);
    let (da, db, dc) = (
        d3d_data::read_d4rl(&a).expect("a"),
        d3d_data::read_d4rl(&b).expect("b"),
        d3d_data::read_d4rl(&c).expect("c"),
    );
    assert_eq!(da, db, "same seed, same arrays");
    assert_ne!(da.observations, dc.observations, "another seed, other data");
    assert_eq!(da.len(), 3000);
    assert_eq!((da.obs_dim, da.act_dim), (11, 3));
    let next = da.next_observations.as_ref().expect("next_observations");
    // within an episode, next_observations[t] == observations[t + 1]
    for e in da.episodes() {
        for t in e.start..e.end - 1 {
            assert_eq!(&next[t * 11..(t + 1) * 11], da.observation(t + 1));
        }
    }
    assert_eq!(da.infos["qpos"].shape, vec![3000, 6]);
    assert_eq!(da.infos["qvel"].shape, vec![3000, 6]);
    assert_eq!(da.metadata["env"], MetaValue::Str("Hopper-v4".into()));
    assert_eq!(da.metadata["policy"], MetaValue::Str("random".into()));
    // random Hopper episodes end by termination
    assert!(da.terminals.iter().filter(|t| **t).count() > 10);
    // obs[1..] of the hopper observation are qpos[1..] (exclude_current_positions)
    if let d3d_core::ArrayData::F64(q) = &da.infos["qpos"].data {
        for t in [0usize, 17, 2999] {
            for k in 0..5 {
                assert!((f64::from(da.observation(t)[k]) - q[t * 6 + k + 1]).abs() < 1e-6);
            }
        }
    }
    collect(&m, &["--mix", "random,random", "--seed", "5"]);
    let dm = d3d_data::read_d4rl(&m).expect("m");
    assert_eq!(dm.len(), 6000);
    assert_eq!(
        dm.metadata["policy"],
        MetaValue::Str("random,random".into())
    );
}

/// The thread count changes who steps which env, not the data: the shipped expert (a libtorch
/// forward per step) on one thread and on two gives identical arrays.
#[test]
fn collect_does_not_depend_on_threads() {
    let dir = tempfile::tempdir().expect("tmp");
    let (a, b) = (dir.path().join("a.hdf5"), dir.path().join("b.hdf5"));
    collect(&a, &["--policy", "expert", "--seed", "3", "--threads", "1"]);
    collect(&b, &["--policy", "expert", "--seed", "3", "--threads", "2"]);
    let (da, db) = (
        d3d_data::read_d4rl(&a).expect("a"),
        d3d_data::read_d4rl(&b).expect("b"),
    );
    assert_eq!(da.len(), 3000);
    assert_eq!(da, db, "same seed, same arrays on 1 and 2 threads");
}

/// Collect pins MKL's code path (`MKL_CBWR=COMPATIBLE`, the same on every x86-64 CPU) unless
/// the caller chose one: a run with it unset gives the arrays of a run that sets it, and the
/// file records the path. On the 2-core AMD EPYC VM the CPU's own path (`AUTO`) gives other
/// arrays for the same seed (100k Hopper expert transitions: return 2947.5 ± 292.4 against
/// 2944.6 ± 382.3 pinned), which this test does not assert: on some CPU the two may agree.
#[test]
fn collect_pins_the_mkl_path() {
    let dir = tempfile::tempdir().expect("tmp");
    let (a, b, c) = (
        dir.path().join("a.hdf5"),
        dir.path().join("b.hdf5"),
        dir.path().join("c.hdf5"),
    );
    let args = ["--policy", "expert", "--seed", "4", "--threads", "1"];
    collect_with(&a, &args, None);
    collect_with(&b, &args, Some("COMPATIBLE"));
    collect_with(&c, &args, Some("AUTO"));
    let (da, db, dc) = (
        d3d_data::read_d4rl(&a).expect("a"),
        d3d_data::read_d4rl(&b).expect("b"),
        d3d_data::read_d4rl(&c).expect("c"),
    );
    assert_eq!(da, db, "MKL_CBWR unset runs as COMPATIBLE");
    assert_eq!(da.metadata["mkl_cbwr"], MetaValue::Str("COMPATIBLE".into()));
    assert_eq!(dc.metadata["mkl_cbwr"], MetaValue::Str("AUTO".into()));
}
