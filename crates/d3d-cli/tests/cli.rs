//! The `d3d` binary end to end: replay output, rollouts under drops, and bad input — every
//! error is one line on stderr naming the file or flag, exit code 2, no panic or backtrace.

use std::path::Path;
use std::process::{Command, Output};

fn d3d(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3d"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("run d3d")
}

/// Asserts a clean failure: exit 2, one stderr line containing every `needle`.
fn assert_bad_input(out: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "exit code; stderr: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line on stderr, got: {err}");
    assert!(
        !err.contains("panicked") && !err.contains("backtrace"),
        "{err}"
    );
    for n in needles {
        assert!(err.contains(n), "stderr should name `{n}`: {err}");
    }
}

/// Asserts a successful run, showing its stderr otherwise.
fn assert_ok(out: &Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A JSON file a run wrote.
fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("read")).expect("json")
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write");
    p.display().to_string()
}

fn hopper_state() -> (Vec<f64>, Vec<f64>) {
    let qpos = vec![0.0, 1.25, 0.01, -0.02, 0.03, 0.01];
    let qvel = vec![0.1, -0.05, 0.0, 0.02, 0.0, -0.01];
    (qpos, qvel)
}

#[test]
fn replay_prints_obs_then_one_line_per_action() {
    let dir = tempfile::tempdir().expect("tmp");
    let (qpos, qvel) = hopper_state();
    let actions: Vec<Vec<f32>> = (0..5).map(|i| vec![0.1 * i as f32, -0.2, 0.3]).collect();
    let body = serde_json::json!({"qpos": qpos, "qvel": qvel, "actions": actions});
    let f = write(dir.path(), "in.json", &body.to_string());
    let out = d3d(&["replay", "--env", "Hopper-v4", "--input", &f]);
    assert_ok(&out);
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect();
    assert_eq!(lines.len(), 6);
    // Hopper-v4 obs = qpos[1:] ++ clip(qvel, -10, 10)
    let first: Vec<f64> = serde_json::from_value(lines[0]["obs"].clone()).expect("obs");
    let want: Vec<f64> = qpos[1..].iter().chain(&qvel).copied().collect();
    assert_eq!(first, want);
    for l in &lines[1..] {
        assert_eq!(l["obs"].as_array().map(Vec::len), Some(11));
        assert!(l["reward"].is_f64());
        assert_eq!(l["terminated"], false);
        assert_eq!(l["truncated"], false);
    }
}

#[test]
fn replay_bad_input() {
    let dir = tempfile::tempdir().expect("tmp");
    let (qpos, qvel) = hopper_state();
    let missing = dir.path().join("nope.json").display().to_string();
    assert_bad_input(
        &d3d(&["replay", "--env", "Hopper-v4", "--input", &missing]),
        &["nope.json"],
    );
    let corrupt = write(dir.path(), "corrupt.json", "{\"qpos\": [1, 2");
    assert_bad_input(
        &d3d(&["replay", "--env", "Hopper-v4", "--input", &corrupt]),
        &["corrupt.json", "JSON"],
    );
    let short = serde_json::json!({"qpos": &qpos[..4], "qvel": qvel, "actions": [[0.0, 0.0, 0.0]]});
    let f = write(dir.path(), "short.json", &short.to_string());
    assert_bad_input(
        &d3d(&["replay", "--env", "Hopper-v4", "--input", &f]),
        &["short.json", "qpos"],
    );
    let wrong_act = serde_json::json!({"qpos": qpos, "qvel": qvel, "actions": [[0.0, 0.0]]});
    let f = write(dir.path(), "act.json", &wrong_act.to_string());
    assert_bad_input(
        &d3d(&["replay", "--env", "Hopper-v4", "--input", &f]),
        &["act.json", "actions[0]"],
    );
    let no_key = serde_json::json!({"qpos": qpos, "actions": []});
    let f = write(dir.path(), "nokey.json", &no_key.to_string());
    assert_bad_input(
        &d3d(&["replay", "--env", "Hopper-v4", "--input", &f]),
        &["nokey.json", "qvel"],
    );
    let ok = serde_json::json!({"qpos": qpos, "qvel": qvel, "actions": []});
    let f = write(dir.path(), "ok.json", &ok.to_string());
    assert_bad_input(
        &d3d(&["replay", "--env", "Hopper-v9", "--input", &f]),
        &["--env", "Hopper-v9"],
    );
}

#[test]
fn rollout_under_drops_writes_summary_json() {
    let dir = tempfile::tempdir().expect("tmp");
    let json = dir.path().join("r.json");
    let out = d3d(&[
        "eval",
        "--env",
        "Hopper-v4",
        "--episodes",
        "3",
        "--drop-rates",
        "0,0.5",
        "--json",
        json.to_str().expect("path"),
    ]);
    assert_ok(&out);
    let v = read_json(&json);
    let results = v["results"].as_array().expect("results");
    assert_eq!(results.len(), 2);
    assert_eq!(results[0]["drop_fraction"], 0.0);
    let f = results[1]["drop_fraction"].as_f64().expect("fraction");
    assert!(f > 0.2 && f < 0.8, "{f}");
    for r in results {
        let eps = r["episodes"].as_array().expect("episodes");
        assert_eq!(eps.len(), 3);
        for e in eps {
            let t = e["true_return"].as_f64().expect("return");
            let d = e["delivered_return"].as_f64().expect("delivered");
            assert!((t - d).abs() < 1e-9, "rewards conserved: {t} vs {d}");
        }
    }
}

#[test]
fn drop_rate_outside_range_is_rejected() {
    for rate in ["1.0", "-0.1", "1.5"] {
        let arg = format!("--drop-rates={rate}");
        assert_bad_input(
            &d3d(&["eval", "--episodes", "1", &arg]),
            &["--drop-rates", "[0, 1)"],
        );
    }
    assert_bad_input(
        &d3d(&[
            "eval",
            "--episodes",
            "1",
            "--drop-rates",
            "0.8",
            "--drop-model",
            "gilbert-elliott",
            "--burst-length",
            "2",
        ]),
        &["--burst-length"],
    );
}

#[test]
fn unknown_env_is_rejected() {
    assert_bad_input(
        &d3d(&["eval", "--env", "Nope-v0", "--episodes", "1"]),
        &["--env", "Nope-v0"],
    );
}

/// `--policy expert|medium` for an env that ships no such policy names the envs that do (and an
/// unknown env says so), in eval and collect, instead of a missing-file error.
#[test]
fn a_level_the_env_does_not_ship_is_rejected() {
    assert_bad_input(
        &d3d(&[
            "eval",
            "--env",
            "Hopper-v5",
            "--policy",
            "medium",
            "--episodes",
            "1",
        ]),
        &[
            "--policy medium",
            "no shipped medium policy for Hopper-v5",
            "Hopper-v4",
        ],
    );
    assert_bad_input(
        &d3d(&[
            "eval",
            "--env",
            "Nope-v0",
            "--policy",
            "expert",
            "--episodes",
            "1",
        ]),
        &["--policy expert", "unknown env ID `Nope-v0`"],
    );
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("x.hdf5");
    assert_bad_input(
        &d3d(&[
            "collect",
            "--env",
            "Hopper-v5",
            "--policy",
            "expert",
            "--transitions",
            "10",
            "--seed",
            "0",
            "--out",
            out.to_str().expect("utf-8"),
        ]),
        &[
            "--policy expert",
            "no shipped expert policy for Hopper-v5",
            "Hopper-v4",
        ],
    );
    assert!(!out.exists(), "no file written");
}

/// `collect --out` is checked before the rollouts: a folder in the way, or a parent that is a
/// file, is a one-line error naming --out (with 10M transitions to collect, a late check would
/// only fail after the rollouts); a missing folder is made (collect_cli writes into one).
#[test]
fn collect_out_that_cannot_be_written_is_rejected_first() {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("file");
    std::fs::write(&file, b"").expect("write");
    let collect = |out: &Path| {
        d3d(&[
            "collect",
            "--env",
            "Hopper-v4",
            "--transitions",
            "10000000",
            "--out",
            out.to_str().expect("utf-8"),
        ])
    };
    assert_bad_input(&collect(dir.path()), &["--out", "is a folder"]);
    assert_bad_input(
        &collect(&file.join("x.hdf5")),
        &["--out", "cannot create the folder"],
    );
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .expect("ls")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names, ["file"], "no probe or temporary file left");
}

/// A CUDA device that is not there is a one-line error naming --device, not a libtorch panic
/// (cuda:99: no machine has it; on a CPU-only build every cuda device is refused).
#[test]
fn missing_cuda_device_is_rejected() {
    for cmd in [
        &[
            "eval",
            "--env",
            "Hopper-v4",
            "--episodes",
            "1",
            "--device",
            "cuda:99",
        ][..],
        &["bench", "d3d", "--iters", "1", "--device", "cuda:99"][..],
    ] {
        assert_bad_input(&d3d(cmd), &["--device cuda:99", "CUDA"]);
    }
}

#[test]
fn plot_writes_png_and_svg_and_rejects_bad_input() {
    let dir = tempfile::tempdir().expect("tmp");
    let res = dir.path().join("r.json");
    let out = d3d(&[
        "eval",
        "--env",
        "Hopper-v4",
        "--episodes",
        "2",
        "--drop-rates",
        "0,0.4,0.8",
        "--json",
        res.to_str().expect("path"),
    ]);
    assert_ok(&out);
    let png = dir.path().join("f.png");
    let svg = dir.path().join("f.svg");
    let out = d3d(&[
        "plot",
        res.to_str().expect("path"),
        "--out",
        png.to_str().expect("path"),
        "--out",
        svg.to_str().expect("path"),
    ]);
    assert_ok(&out);
    let bytes = std::fs::read(&png).expect("png");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let text = std::fs::read_to_string(&svg).expect("svg");
    assert!(text.contains("drop rate") && text.contains("Hopper-v4") && text.contains("random"));

    let bogus = write(dir.path(), "bogus.json", "{\"hello\": 1}");
    assert_bad_input(
        &d3d(&["plot", &bogus, "--out", png.to_str().expect("path")]),
        &["bogus.json"],
    );
    let gif = dir.path().join("f.gif");
    assert_bad_input(
        &d3d(&[
            "plot",
            res.to_str().expect("path"),
            "--out",
            gif.to_str().expect("path"),
        ]),
        &["f.gif", ".png or .svg"],
    );
}

/// `d3d envs | head -0`: the reader is gone before d3d writes; d3d ends quietly (SIGPIPE, as
/// other Unix tools), with no panic or backtrace on stderr.
#[test]
fn a_closed_stdout_ends_quietly() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_d3d"))
        .arg("envs")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run d3d");
    drop(child.stdout.take());
    let out = child.wait_with_output().expect("wait");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.is_empty(), "stderr: {err}");
    assert!(
        !out.status.success(),
        "a write to a closed pipe is not a success"
    );
}

/// Sizes from flags and files are bounded before anything is allocated: one line, exit 2.
/// More episodes than run batched at once go in turns (the random agent: short episodes).
#[test]
fn sizes_are_bounded_and_many_episodes_run_in_turns() {
    let dir = tempfile::tempdir().expect("tmp");
    let env = ["--env", "Hopper-v4", "--drop-rates", "0"];
    let mut a = vec!["eval"];
    a.extend(env);
    a.extend(["--threads", "100000"]);
    assert_bad_input(&d3d(&a), &["--threads", "1024"]);
    let mut a = vec!["eval"];
    a.extend(env);
    a.extend(["--episodes", "100000000"]);
    assert_bad_input(&d3d(&a), &["--episodes"]);
    let out = dir.path().join("x.hdf5");
    let collect = |envs: &str| {
        d3d(&[
            "collect",
            "--env",
            "Hopper-v4",
            "--transitions",
            "10",
            "--envs",
            envs,
            "--out",
            out.to_str().expect("path"),
        ])
    };
    assert_bad_input(&collect("0"), &["--envs"]);
    assert_bad_input(&collect("100000000"), &["--envs"]);
    let bench = [
        "bench",
        "env",
        "--env",
        "Hopper-v4",
        "--threads",
        "1",
        "--envs-per-thread",
    ];
    let mut a = bench.to_vec();
    a.push("100000000");
    assert_bad_input(&d3d(&a), &["--envs-per-thread", "4096"]);
    // a policy file whose hidden widths would take terabytes
    let meta = serde_json::json!({
        "env": "Hopper-v4", "obs_dim": 11, "act_dim": 3, "hidden": [1_000_000_000i64, 256],
        "action_low": [-1.0, -1.0, -1.0], "action_high": [1.0, 1.0, 1.0], "step": 0, "seed": 0,
        "eval_return": null, "command": "", "use_contact_forces": null,
    });
    write(dir.path(), "huge.json", &meta.to_string());
    let weights = write(dir.path(), "huge.safetensors", "");
    let mut a = vec!["eval"];
    a.extend(env);
    a.extend(["--policy", weights.as_str()]);
    assert_bad_input(&d3d(&a), &["huge.json", "hidden"]);
    // 300 episodes: two turns of the batched evaluator, every episode reported once
    let json = dir.path().join("many.json");
    let mut a = vec!["eval"];
    a.extend(env);
    a.extend(["--episodes", "300", "--json", json.to_str().expect("path")]);
    let out = d3d(&a);
    assert_ok(&out);
    let r = read_json(&json);
    let eps = r["results"][0]["episodes"].as_array().expect("episodes");
    assert_eq!(eps.len(), 300);
    let seeds: Vec<u64> = eps.iter().filter_map(|e| e["seed"].as_u64()).collect();
    assert_eq!(seeds, (0..300).collect::<Vec<u64>>());
}

/// The DAPG experts: `eval --policy dapg` on an Adroit task reports both success rates, and
/// `collect --policy dapg-sample` writes D4RL's extra keys; `dapg` elsewhere is one line.
#[test]
fn dapg_policies_evaluate_and_collect() {
    let dir = tempfile::tempdir().expect("tmp");
    let json = dir.path().join("r.json");
    let out = d3d(&[
        "eval",
        "--env",
        "AdroitHandDoor-v2",
        "--policy",
        "dapg",
        "--drop-rates",
        "0",
        "--episodes",
        "2",
        "--threads",
        "1",
        "--json",
        json.to_str().expect("utf-8"),
    ]);
    assert_ok(&out);
    let r = read_json(&json);
    assert_eq!(r["algo"], "dapg");
    let setting = &r["results"][0];
    assert_eq!(setting["episode_success_rate"], 1.0, "{setting}");
    assert!(
        setting["episodes"][0]["success_steps"]
            .as_u64()
            .expect("steps")
            > 25
    );

    let data = dir.path().join("door.hdf5");
    let out = d3d(&[
        "collect",
        "--env",
        "AdroitHandDoor-v2",
        "--policy",
        "dapg-sample",
        "--transitions",
        "300",
        "--envs",
        "2",
        "--threads",
        "1",
        "--out",
        data.to_str().expect("utf-8"),
    ]);
    assert_ok(&out);
    let f = hdf5::File::open(&data).expect("open");
    let mean: Vec<f32> = f
        .dataset("infos/action_mean")
        .expect("mean")
        .read_raw()
        .expect("r");
    let act: Vec<f32> = f
        .dataset("actions")
        .expect("actions")
        .read_raw()
        .expect("r");
    let std: Vec<f32> = f
        .dataset("infos/action_log_std")
        .expect("std")
        .read_raw()
        .expect("r");
    assert_eq!((mean.len(), std.len()), (300 * 28, 300 * 28));
    assert!(
        mean.iter().zip(&act).any(|(m, a)| m != a),
        "sampled, not the mean"
    );
    let success: Vec<bool> = f
        .dataset("infos/success")
        .expect("success")
        .read_raw()
        .expect("r");
    assert_eq!(success.len(), 300);

    assert_bad_input(
        &d3d(&[
            "eval",
            "--env",
            "Hopper-v4",
            "--policy",
            "dapg",
            "--episodes",
            "1",
        ]),
        &["--policy dapg", "Adroit"],
    );
}

/// `--mix ...,dataset:PATH`: an existing dataset's transitions, repeated and cut to
/// --transitions, after the rolled-out part, whose cut last episode ends where the part does.
#[test]
fn a_mix_part_repeats_an_existing_dataset() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = |n: &str| dir.path().join(n).display().to_string();
    let collect = |extra: &[&str], out: &str| {
        let mut a = vec![
            "collect",
            "--env",
            "Hopper-v4",
            "--envs",
            "2",
            "--threads",
            "1",
        ];
        a.extend(extra);
        a.extend(["--out", out]);
        d3d(&a)
    };
    let src = path("src.hdf5");
    let out = collect(&["--policy", "random", "--transitions", "30"], &src);
    assert_ok(&out);
    let mixed = path("mix.hdf5");
    let part = format!("random,dataset:{src}");
    let out = collect(
        &["--mix", &part, "--transitions", "70", "--seed", "3"],
        &mixed,
    );
    assert_ok(&out);
    let read = |p: &str, key: &str| -> Vec<f32> {
        hdf5::File::open(p)
            .expect("open")
            .dataset(key)
            .expect(key)
            .read_raw()
            .expect("read")
    };
    let flags = |p: &str, key: &str| -> Vec<bool> {
        hdf5::File::open(p)
            .expect("open")
            .dataset(key)
            .expect(key)
            .read_raw()
            .expect("read")
    };
    let (a, m) = (read(&src, "observations"), read(&mixed, "observations"));
    assert_eq!(m.len(), 140 * 11);
    // rows 70.. are the source twice over, then its first 10 rows
    for k in 0..70 {
        let s = k % 30;
        assert_eq!(
            &m[(70 + k) * 11..(71 + k) * 11],
            &a[s * 11..(s + 1) * 11],
            "row {k}"
        );
    }
    let (t, term) = (flags(&mixed, "timeouts"), flags(&mixed, "terminals"));
    for end in [69, 99, 129] {
        assert!(t[end] || term[end], "an episode ends at row {end}");
    }
    let bad = path("bad.hdf5");
    let out = d3d(&[
        "collect",
        "--env",
        "Walker2d-v4",
        "--mix",
        &format!("dataset:{src}"),
        "--transitions",
        "10",
        "--out",
        &bad,
    ]);
    assert_bad_input(&out, &["--mix dataset:", "obs/act dims"]);
    assert!(!Path::new(&bad).exists());
}
