//! `d3d sweep` through the CLI in seconds, on a random Hopper dataset (`d3d collect`): a grid
//! of D3D (`tiny`, two estimations), DeFog (`tiny`) and the shipped TD3 expert over 2 seeds ×
//! 2 drop rates runs to results.md / results.json / figures and skips everything when rerun; a
//! sweep killed during training leaves no trainer behind, lists its cells as done / partial /
//! to do, and its rerun skips the finished cells and resumes the killed one from its
//! checkpoint; an algo with `runs` evaluates the given trained run instead of training (with a
//! `preset` too, it trains only the seeds the run was not trained with); bad
//! sweep files exit 2 with one line naming the file and the key. (DT's CLI path is tested in
//! dt_cli.rs; here it is the pretrained run.)

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::*;

/// A random Hopper-v4 dataset of 2000 transitions.
fn dataset(dir: &Path) -> PathBuf {
    random_hopper(dir, 2000)
}

/// The events of `sweep.jsonl` after its `nth` (0-based) `sweep` event, up to the next one.
fn events(out: &Path, nth: usize) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(out.join("sweep.jsonl")).expect("sweep.jsonl");
    let all: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    all.split(|e| e["event"] == "sweep")
        .nth(nth + 1)
        .expect("that many sweeps")
        .to_vec()
}

fn of<'a>(events: &'a [serde_json::Value], event: &str, cell: &str) -> Vec<&'a serde_json::Value> {
    events
        .iter()
        .filter(|e| e["event"] == event && e["cell"] == cell)
        .collect()
}

fn sweep_file(dir: &Path, data: &Path, jobs: usize, d3d_steps: usize, defog: bool) -> PathBuf {
    let defog = if defog {
        "[[algos]]\nlabel = \"DeFog\"\nalgo = \"defog\"\npreset = \"tiny\"\nsteps = 20\n"
    } else {
        ""
    };
    let text = format!(
        "out = \"{out}\"\ndrop_rates = [0, 0.5]\nseeds = [0, 1]\nepisodes = 2\neval_seed = 0\n\
         jobs = {jobs}\n\
         [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ random = \"{data}\" }}\n\
         [[algos]]\nlabel = \"D3D\"\nalgo = \"d3d\"\npreset = \"tiny\"\nsteps = {d3d_steps}\n\
         estimation = [\"iterative\", \"direct\"]\n\
         {defog}\
         [[algos]]\nlabel = \"TD3\"\nalgo = \"td3\"\npolicy = \"expert\"\n",
        out = s(&dir.join("out")),
        data = s(data),
    );
    let path = dir.join("sweep.toml");
    std::fs::write(&path, text).expect("write sweep file");
    path
}

#[test]
fn sweep_runs_the_grid_then_skips_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = dataset(dir.path());
    let config = sweep_file(dir.path(), &data, 2, 30, true);
    let out = dir.path().join("out");
    let run = d3d(&["sweep", "--config", s(&config)]);
    ok(&run);
    let stdout = String::from_utf8_lossy(&run.stdout);
    let cells = [
        "Hopper-v4/TD3",
        "Hopper-v4/random/D3D/seed0",
        "Hopper-v4/random/DeFog/seed0",
        "Hopper-v4/random/D3D/seed1",
        "Hopper-v4/random/DeFog/seed1",
    ];
    let ev = events(&out, 0);
    for c in cells {
        assert!(stdout.contains(&format!("done {c} in")), "{c}: {stdout}");
        assert_eq!(of(&ev, "done", c).len(), 1, "{c}");
        assert!(of(&ev, "done", c)[0]["seconds"].as_f64().expect("seconds") > 0.0);
        assert!(of(&ev, "start", c).iter().all(|e| e["pid"].is_u64()));
        assert!(out.join(c).join("results.json").is_file(), "{c}");
        if c.ends_with("TD3") {
            assert!(out.join(c).join("eval.log").is_file());
        } else {
            for f in ["run/config.toml", "train.log", "eval.log"] {
                assert!(out.join(c).join(f).is_file(), "{c}/{f}");
            }
        }
    }
    // each trained cell: a train and an eval process; TD3: an eval only
    assert_eq!(ev.iter().filter(|e| e["event"] == "start").count(), 9);

    let agg = read_json(&out.join("results.json"));
    let tables = agg["tables"].as_array().expect("tables");
    assert_eq!(tables.len(), 1);
    assert_eq!(tables[0]["env"], "Hopper-v4");
    assert_eq!(tables[0]["dataset"], "random");
    assert_eq!(tables[0]["score"], "normalized");
    let methods = tables[0]["methods"].as_array().expect("methods");
    let names: Vec<&str> = methods
        .iter()
        .map(|m| m["method"].as_str().expect("name"))
        .collect();
    assert_eq!(names, ["D3D-iterative", "D3D-direct", "DeFog", "TD3"]);
    for m in methods {
        let td3 = m["method"] == "TD3";
        let seeds = if td3 { 1 } else { 2 };
        assert_eq!(m["seeds_done"], seeds, "{m}");
        assert_eq!(m["seeds_total"], seeds, "{m}");
        assert_eq!(m["ci"], if td3 { "episodes" } else { "seeds" }, "{m}");
        let want_seeds = if td3 {
            serde_json::json!([null])
        } else {
            serde_json::json!([0, 1])
        };
        assert_eq!(m["seeds"], want_seeds, "{m}");
        let points = m["points"].as_array().expect("points");
        assert_eq!(points.len(), 2);
        for (p, rate) in points.iter().zip([0.0, 0.5]) {
            assert_eq!(p["drop_rate"].as_f64(), Some(rate));
            let per_seed: Vec<f64> = p["per_seed"]
                .as_array()
                .expect("per_seed")
                .iter()
                .map(|v| v.as_f64().expect("number"))
                .collect();
            assert_eq!(per_seed.len(), seeds);
            let mean = p["mean"].as_f64().expect("mean");
            let avg = per_seed.iter().sum::<f64>() / per_seed.len() as f64;
            assert!((mean - avg).abs() < 1e-9, "mean of the seeds' means: {p}");
            assert!(p["ci95"].as_f64().expect("ci") >= 0.0);
        }
    }
    // the mean of the seeds matches the cells' own results.json
    let cell0 = read_json(&out.join("Hopper-v4/random/D3D/seed0/results.json"));
    let cell1 = read_json(&out.join("Hopper-v4/random/D3D/seed1/results.json"));
    let norm = |v: &serde_json::Value, est: &str| {
        v["results"]
            .as_array()
            .expect("results")
            .iter()
            .find(|r| r["estimation"] == est && r["drop_rate"] == 0.5)
            .expect("setting")["normalized_mean"]
            .as_f64()
            .expect("normalized")
    };
    let want = (norm(&cell0, "direct") + norm(&cell1, "direct")) / 2.0;
    let got = methods[1]["points"][1]["mean"].as_f64().expect("mean");
    assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    assert_eq!(cell0["dataset"], "random");
    assert_eq!(cell0["label"], "D3D");

    let md = std::fs::read_to_string(out.join("results.md")).expect("results.md");
    assert!(md.contains("## Hopper-v4 — random"), "{md}");
    assert!(md.contains("| method | μ = 0 | μ = 0.5 | seeds |"), "{md}");
    for name in names {
        assert!(md.contains(&format!("| {name} | ")), "{name}: {md}");
    }
    assert!(md.contains(" 2/2 |"), "{md}");
    assert!(md.contains(" 1/1 (1 seed: CI over episodes) |"), "{md}");
    // the per-seed table: each seed's own mean, as in the cells' results.json
    assert!(
        md.contains("| method | μ = 0 | μ = 0.5 | training seeds |"),
        "{md}"
    );
    let d3d_direct = format!(
        "| D3D-direct | {} | {:.1} / {:.1} | 0, 1 |",
        methods[1]["points"][0]["per_seed"]
            .as_array()
            .expect("per_seed")
            .iter()
            .map(|v| format!("{:.1}", v.as_f64().expect("number")))
            .collect::<Vec<_>>()
            .join(" / "),
        norm(&cell0, "direct"),
        norm(&cell1, "direct"),
    );
    assert!(md.contains(&d3d_direct), "{d3d_direct}: {md}");
    assert_eq!(
        md.matches("| TD3 | ").count(),
        1,
        "one seed: no per-seed row: {md}"
    );
    let png = std::fs::read(out.join("fig-Hopper-v4-random.png")).expect("png");
    assert!(png.starts_with(b"\x89PNG"));
    let svg = std::fs::read_to_string(out.join("fig-Hopper-v4-random.svg")).expect("svg");
    assert!(svg.contains("<svg") && svg.contains("D3D-iterative"));
    // one table: no grid of them
    assert!(!out.join("fig-grid.png").exists());
    assert!(agg.get("figures").is_none(), "{agg}");

    // a second run skips every cell and still writes the results
    std::fs::remove_file(out.join("results.md")).expect("rm");
    let again = d3d(&["sweep", "--config", s(&config)]);
    ok(&again);
    let stdout = String::from_utf8_lossy(&again.stdout);
    let ev = events(&out, 1);
    for c in cells {
        assert!(stdout.contains(&format!("skip {c} (done")), "{c}: {stdout}");
        assert_eq!(of(&ev, "skip", c).len(), 1);
    }
    assert!(!ev.iter().any(|e| e["event"] == "start"));
    assert!(out.join("results.md").is_file());
    let dry = d3d(&["sweep", "--config", s(&config), "--dry-run"]);
    ok(&dry);
    let text = String::from_utf8_lossy(&dry.stdout);
    assert!(text.contains("5 done, 0 partial, 0 to do"), "{text}");
}

/// An algo with `runs` has one evaluation-only cell per listed (env, dataset), whatever the
/// seeds: the given run is evaluated, not trained (its files are untouched), and shows as one
/// seed in the table; a run of another algorithm or a dataset the task lacks is refused.
#[test]
fn pretrained_runs_are_evaluated_not_trained() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = dataset(dir.path());
    let run = dir.path().join("dt-run");
    ok(&d3d(&[
        "train",
        "--algo",
        "dt",
        "--env",
        "Hopper-v4",
        "--dataset",
        s(&data),
        "--preset",
        "tiny",
        "--steps",
        "20",
        "--out",
        s(&run),
    ]));
    let before = std::fs::read(run.join("model.safetensors")).expect("weights");
    let write = |algo: &str, key: &str| {
        let text = format!(
            "out = \"{out}\"\ndrop_rates = [0, 0.5]\nseeds = [0, 1]\nepisodes = 2\n\
             [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ random = \"{data}\" }}\n\
             [[algos]]\nlabel = \"DT\"\nalgo = \"{algo}\"\nruns = {{ \"{key}\" = \"{run}\" }}\n",
            out = s(&dir.path().join("out")),
            data = s(&data),
            run = s(&run),
        );
        let path = dir.path().join("pre.toml");
        std::fs::write(&path, text).expect("write");
        path
    };
    let config = write("dt", "Hopper-v4/random");
    let sweep = d3d(&["sweep", "--config", s(&config)]);
    ok(&sweep);
    let out = dir.path().join("out");
    let ev = events(&out, 0);
    let cell = "Hopper-v4/random/DT/pretrained";
    let starts: Vec<_> = ev.iter().filter(|e| e["event"] == "start").collect();
    assert_eq!(starts.len(), 1, "{starts:?}");
    assert_eq!(starts[0]["cell"], cell);
    assert_eq!(starts[0]["phase"], "eval");
    let r = read_json(&out.join(cell).join("results.json"));
    assert_eq!(r["algo"], "dt");
    assert_eq!(r["run"], s(&run));
    assert_eq!(
        std::fs::read(run.join("model.safetensors")).expect("weights"),
        before
    );
    let md = std::fs::read_to_string(out.join("results.md")).expect("results.md");
    assert!(md.contains("| DT | "), "{md}");
    assert!(md.contains(" 1/1 (1 seed: CI over episodes) |"), "{md}");

    // with a preset too, the run stands for its own seed (0) and the sweep trains seed 1 only
    let mixed = dir.path().join("mixed.toml");
    std::fs::write(
        &mixed,
        std::fs::read_to_string(&config)
            .expect("read")
            .replace("out\"", "out-mixed\"")
            .replace(
                "algo = \"dt\"\n",
                "algo = \"dt\"\npreset = \"tiny\"\nsteps = 20\n",
            ),
    )
    .expect("write");
    ok(&d3d(&["sweep", "--config", s(&mixed)]));
    let out = dir.path().join("out-mixed");
    let ev = events(&out, 0);
    let mut started: Vec<(String, String)> = ev
        .iter()
        .filter(|e| e["event"] == "start")
        .map(|e| (e["cell"].to_string(), e["phase"].to_string()))
        .collect();
    started.sort();
    let pre = "\"Hopper-v4/random/DT/pretrained\"".to_string();
    let seed1 = "\"Hopper-v4/random/DT/seed1\"".to_string();
    let (eval, train) = ("\"eval\"".to_string(), "\"train\"".to_string());
    assert_eq!(
        started,
        [(pre, eval.clone()), (seed1.clone(), eval), (seed1, train)]
    );
    let md = std::fs::read_to_string(out.join("results.md")).expect("results.md");
    assert!(md.contains(" 2/2 |"), "{md}");
    // the pretrained run is its config's seed 0 in the per-seed columns, then the trained seed 1
    let agg = read_json(&out.join("results.json"));
    assert_eq!(
        agg["tables"][0]["methods"][0]["seeds"],
        serde_json::json!([0, 1])
    );
    assert!(md.contains(" | 0, 1 |\n"), "{md}");
    assert_eq!(
        std::fs::read(run.join("model.safetensors")).expect("weights"),
        before
    );

    for (algo, key, needle) in [
        ("defog", "Hopper-v4/random", "a DT run, not defog"),
        ("dt", "Hopper-v4/expert", "not a dataset of Hopper-v4"),
        ("dt", "Walker2d-v4/random", "not a task of the sweep"),
        ("dt", "random", "\"ENV/DATASET\""),
    ] {
        let bad = d3d(&["sweep", "--config", s(&write(algo, key))]);
        let err = String::from_utf8_lossy(&bad.stderr);
        assert_eq!(bad.status.code(), Some(2), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(
            err.contains("runs") && err.contains(needle),
            "{needle}: {err}"
        );
    }
}

/// A sweep whose binary is replaced on disk while it runs (a rebuild) still starts its later
/// cells: its children run the parent's own file, not a path that is gone.
#[test]
fn sweep_survives_its_binary_being_replaced() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = dataset(dir.path());
    // the copy sits beside the real binary, so its rpath finds the native libraries
    let real = Path::new(env!("CARGO_BIN_EXE_d3d"));
    let copy = real.with_file_name(format!("d3d-replaced-{}", std::process::id()));
    std::fs::copy(real, &copy).expect("copy the binary");
    let config = sweep_file(dir.path(), &data, 1, 200, false);
    let child = Command::new(&copy)
        .args(["sweep", "--config", s(&config)])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the sweep");
    // gone once the first cell runs: later cells must still start
    let out = dir.path().join("out");
    let t0 = Instant::now();
    while !out.join("sweep.jsonl").is_file() && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::fs::remove_file(&copy).expect("remove the copy");
    let done = child.wait_with_output().expect("wait");
    ok(&done);
    let ev = events(&out, 0);
    assert_eq!(
        ev.iter().filter(|e| e["event"] == "done").count(),
        3,
        "{ev:?}"
    );
}

/// Whether process `pid` is gone (or a zombie: killed, not yet reaped).
fn dead(pid: u64) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        // "pid (comm) S ...": the state follows the last ')'
        Ok(stat) => stat
            .rsplit(')')
            .next()
            .is_some_and(|rest| rest.trim_start().starts_with(['Z', 'X'])),
    }
}

#[test]
fn killed_sweep_resumes_only_unfinished_cells() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = dataset(dir.path());
    // one cell at a time, D3D long enough (300 steps, a checkpoint every 10) to be killed
    let config = sweep_file(dir.path(), &data, 1, 300, false);
    let out = dir.path().join("out");
    let seed0 = out.join("Hopper-v4/random/D3D/seed0");
    let mut sweep = Command::new(env!("CARGO_BIN_EXE_d3d"))
        .args(["sweep", "--config", s(&config)])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start sweep");
    // the first cell (TD3) finished and the second has a checkpoint: kill the sweep
    let t0 = Instant::now();
    while !(out.join("Hopper-v4/TD3/results.json").is_file()
        && seed0.join("run/state.json").is_file())
    {
        assert!(t0.elapsed() < Duration::from_secs(60), "no checkpoint");
        assert!(sweep.try_wait().expect("wait").is_none(), "sweep ended");
        std::thread::sleep(Duration::from_millis(20));
    }
    sweep.kill().expect("kill");
    sweep.wait().expect("reap");
    let ev = events(&out, 0);
    let starts = of(&ev, "start", "Hopper-v4/random/D3D/seed0");
    assert_eq!(starts.len(), 1, "{ev:?}");
    assert_eq!(starts[0]["phase"], "train");
    let trainer = starts[0]["pid"].as_u64().expect("pid");
    let t0 = Instant::now();
    while !dead(trainer) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "trainer {trainer} outlived the sweep"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!seed0.join("results.json").exists());
    let step = |run: &Path| -> u64 {
        read_json(&run.join("state.json"))["step"]
            .as_u64()
            .expect("step")
    };
    let killed_at = step(&seed0.join("run"));
    assert!((10..300).contains(&killed_at), "{killed_at}");
    let metrics_before: Vec<String> = std::fs::read_to_string(seed0.join("run/metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(str::to_string)
        .filter(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("json");
            v["step"].as_u64().expect("step") <= killed_at
        })
        .collect();
    assert!(!metrics_before.is_empty());

    let dry = d3d(&["sweep", "--config", s(&config), "--dry-run"]);
    ok(&dry);
    let text = String::from_utf8_lossy(&dry.stdout);
    let line = |cell: &str| -> String {
        text.lines()
            .find(|l| l.ends_with(cell))
            .unwrap_or_else(|| panic!("{cell} not listed: {text}"))
            .to_string()
    };
    assert!(line("Hopper-v4/TD3").starts_with("done"), "{text}");
    assert!(
        line("D3D/seed0").starts_with(&format!("partial (step {killed_at} of 300)")),
        "{text}"
    );
    assert!(line("D3D/seed1").starts_with("to do"), "{text}");
    assert!(text.contains("1 done, 1 partial, 1 to do"), "{text}");

    // --report: the tables of the done cells, nothing run (no events, the partial run untouched)
    let log = || std::fs::read_to_string(out.join("sweep.jsonl")).expect("sweep.jsonl");
    let log_before = log();
    ok(&d3d(&["sweep", "--config", s(&config), "--report"]));
    let md = std::fs::read_to_string(out.join("results.md")).expect("results.md");
    assert!(md.contains("| TD3"), "{md}");
    assert_eq!(log(), log_before, "--report logged events");
    assert_eq!(step(&seed0.join("run")), killed_at);
    assert!(!seed0.join("results.json").exists());

    ok(&d3d(&["sweep", "--config", s(&config)]));
    let ev = events(&out, 1);
    assert_eq!(of(&ev, "skip", "Hopper-v4/TD3").len(), 1);
    assert!(of(&ev, "start", "Hopper-v4/TD3").is_empty());
    let resumed = of(&ev, "start", "Hopper-v4/random/D3D/seed0");
    assert_eq!(resumed[0]["phase"], "train");
    assert_eq!(resumed[0]["resume"], true);
    let fresh = of(&ev, "start", "Hopper-v4/random/D3D/seed1");
    assert_eq!(fresh[0]["resume"], false);
    for c in ["Hopper-v4/random/D3D/seed0", "Hopper-v4/random/D3D/seed1"] {
        assert_eq!(of(&ev, "done", c).len(), 1, "{c}");
    }
    // the resumed run kept its metrics up to the checkpoint and continued to the end
    let train_log = std::fs::read_to_string(seed0.join("train.log")).expect("train.log");
    let attempts: Vec<&str> = train_log
        .lines()
        .filter(|l| l.starts_with("# d3d train"))
        .collect();
    assert_eq!(attempts.len(), 2, "{train_log}");
    assert!(!attempts[0].contains("--resume") && attempts[1].ends_with("--resume"));
    let metrics_after = std::fs::read_to_string(seed0.join("run/metrics.jsonl")).expect("metrics");
    let after: Vec<&str> = metrics_after.lines().collect();
    assert_eq!(&after[..metrics_before.len()], &metrics_before[..]);
    assert_eq!(step(&seed0.join("run")), 300);
    assert!(seed0.join("results.json").is_file());
}

#[test]
fn bad_sweep_files_exit_2_with_one_line() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = dir.path().join("d.hdf5");
    std::fs::write(&data, b"not read by the check").expect("write");
    let good = format!(
        "out = \"o\"\ndrop_rates = [0, 0.5]\nseeds = [0]\n\
         [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ random = \"{}\" }}\n\
         [[algos]]\nlabel = \"D3D\"\nalgo = \"d3d\"\npreset = \"tiny\"\n\
         [[algos]]\nlabel = \"TD3\"\nalgo = \"td3\"\npolicy = \"expert\"\n",
        s(&data)
    );
    let path = dir.path().join("bad.toml");
    let check = |text: &str, needle: &str| {
        std::fs::write(&path, text).expect("write");
        let out = d3d(&["sweep", "--config", s(&path), "--dry-run"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{needle}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
        assert!(err.contains(s(&path)), "names the file: {err}");
        assert!(err.contains(needle), "`{needle}` not in: {err}");
    };
    std::fs::write(&path, &good).expect("write");
    ok(&d3d(&["sweep", "--config", s(&path), "--dry-run"]));
    check(&good.replace("out = \"o\"\n", ""), "key `out`: missing");
    check(
        &good.replace("algo = \"d3d\"", "algo = \"ppo\""),
        "key `algos[0].algo`: unknown variant `ppo`",
    );
    // a missing dataset: `--dry-run` lists its cells as `no data` and names the key; running
    // the sweep or the cell stops with one line, writing nothing
    let gone = "key `tasks[0].datasets.random`: /nonexistent/x.hdf5: no such file";
    let out_dir = dir.path().join("o");
    let missing = good
        .replace(s(&data), "/nonexistent/x.hdf5")
        .replace("out = \"o\"", &format!("out = \"{}\"", s(&out_dir)));
    std::fs::write(&path, missing).expect("write");
    let dry = ok(&d3d(&["sweep", "--config", s(&path), "--dry-run"]));
    assert!(
        dry.contains("to do, no data") && dry.contains("Hopper-v4/random/D3D/seed0"),
        "{dry}"
    );
    for args in [
        vec!["sweep", "--config", s(&path)],
        vec![
            "sweep",
            "--config",
            s(&path),
            "--cell",
            "Hopper-v4/random/D3D/seed0",
        ],
    ] {
        let out = d3d(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
        assert!(err.contains(gone), "{args:?}: {err}");
    }
    assert!(!out_dir.exists(), "nothing written");
    check(
        &good.replace("[0, 0.5]", "[0, \"half\"]"),
        "key `drop_rates[1]`: invalid type: string \"half\"",
    );
    check(
        &good.replace("[0, 0.5]", "[0, 1.0]"),
        "key `drop_rates[1]`: 1 is outside [0, 1)",
    );
    check(
        &good.replace("[0, 0.5]", "[-0.2]"),
        "key `drop_rates[0]`: -0.2 is outside [0, 1)",
    );
    check(
        &good.replace("preset = \"tiny\"", "presett = \"tiny\""),
        "key `algos[0].presett`: unknown key",
    );
    check(
        &good.replace("policy = \"expert\"\n", ""),
        "key `algos[1].policy`: missing",
    );
    check(
        &good.replace(
            "preset = \"tiny\"",
            "preset = \"tiny\"\npolicy = \"expert\"",
        ),
        "key `algos[0].policy`: only for algo = \"td3\"",
    );
    check(
        &good.replace("Hopper-v4", "Hopper-v9"),
        "key `tasks[0].env`: unknown env `Hopper-v9`",
    );
    check(&good.replace("seeds = [0]", "seeds = [0"), "line 4: ");
    std::fs::remove_file(&path).expect("rm");
    let out = d3d(&["sweep", "--config", s(&path)]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read"));
}

/// `train_drop = "per-rate"`: a model per (seed, drop rate), trained on the dataset masked at
/// that rate and evaluated there, gathered into one row beside the model trained once.
#[test]
fn per_rate_cells_train_on_masked_data_and_share_a_row() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = dataset(dir.path());
    let out = dir.path().join("out");
    let text = format!(
        "out = \"{out}\"\ndrop_rates = [0, 0.5]\nseeds = [0]\nepisodes = 2\njobs = 2\n\
         [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ random = \"{data}\" }}\n\
         [[algos]]\nlabel = \"BC\"\nalgo = \"bc\"\npreset = \"tiny\"\nsteps = 30\n\
         [[algos]]\nlabel = \"BC-masked\"\nalgo = \"bc\"\npreset = \"tiny\"\nsteps = 30\n\
         train_drop = \"per-rate\"\n",
        out = s(&out),
        data = s(&data),
    );
    let file = dir.path().join("sweep.toml");
    std::fs::write(&file, &text).expect("write");
    let dry = ok(&d3d(&["sweep", "--config", s(&file), "--dry-run"]));
    assert!(dry.contains("BC-masked/seed0/mu0.5"), "{dry}");
    ok(&d3d(&["sweep", "--config", s(&file)]));
    let cell = |name: &str| out.join("Hopper-v4/random").join(name);
    for (name, rate) in [("BC-masked/seed0/mu0", 0.0), ("BC-masked/seed0/mu0.5", 0.5)] {
        let r = read_json(&cell(name).join("results.json"));
        let rates: Vec<f64> = r["results"]
            .as_array()
            .expect("results")
            .iter()
            .map(|x| x["drop_rate"].as_f64().expect("rate"))
            .collect();
        assert_eq!(rates, [rate], "{name} is evaluated at its rate only");
        let rec = read_json(&cell(name).join("run/dataset.json"));
        assert_eq!(rec["train_drop"]["rate"], rate, "{rec}");
        assert_eq!(rec["train_drop"]["seed"], 0, "{rec}");
    }
    assert!(read_json(&cell("BC/seed0/run/dataset.json"))
        .get("train_drop")
        .is_none());
    // the masked data differ from the complete data
    let fp = |name: &str| read_json(&cell(name).join("run/dataset.json"))["fingerprint"].clone();
    assert_ne!(fp("BC-masked/seed0/mu0.5"), fp("BC/seed0"));
    assert_eq!(
        fp("BC-masked/seed0/mu0"),
        fp("BC/seed0"),
        "rate 0 masks nothing"
    );
    let report = read_json(&out.join("results.json"));
    let row = report["tables"][0]["methods"]
        .as_array()
        .expect("methods")
        .iter()
        .find(|m| m["label"] == "BC-masked")
        .expect("a BC-masked row")
        .clone();
    assert_eq!(row["seeds_done"], 1, "{row}");
    assert_eq!(row["seeds"], serde_json::json!([0]));
    for p in row["points"].as_array().expect("points") {
        assert!(
            p["mean"].as_f64().is_some(),
            "every rate has its model: {row}"
        );
    }
    let again = ok(&d3d(&["sweep", "--config", s(&file)]));
    assert!(
        again.contains("nothing to run") || !again.contains("done "),
        "{again}"
    );

    // only for the algorithms that take masked data
    let bad = text.replace(
        "label = \"BC-masked\"\nalgo = \"bc\"",
        "label = \"BC-masked\"\nalgo = \"defog\"",
    );
    std::fs::write(&file, bad).expect("write");
    fails(
        &d3d(&["sweep", "--config", s(&file), "--dry-run"]),
        "key `algos[1].train_drop`: \"per-rate\" is for algo",
    );
}

/// `algo = "rlrd"`: a run per (task, seed, drop rate), trained online under that rate by
/// `d3d train-online rlrd` and evaluated there, no dataset; its row is in each dataset's table.
#[test]
fn rlrd_cells_train_online_per_rate_and_share_a_row() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = dataset(dir.path());
    let out = dir.path().join("out");
    let text = format!(
        "out = \"{out}\"\ndrop_rates = [0, 0.5]\nseeds = [0]\nepisodes = 2\njobs = 2\n\
         [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ random = \"{data}\" }}\n\
         [[algos]]\nlabel = \"BC\"\nalgo = \"bc\"\npreset = \"tiny\"\nsteps = 30\n\
         [[algos]]\nlabel = \"RLRD\"\nalgo = \"rlrd\"\npreset = \"tiny\"\nsteps = 300\n",
        out = s(&out),
        data = s(&data),
    );
    let file = dir.path().join("sweep.toml");
    std::fs::write(&file, &text).expect("write");
    let dry = ok(&d3d(&["sweep", "--config", s(&file), "--dry-run"]));
    assert!(dry.contains("Hopper-v4/RLRD/seed0/mu0.5"), "{dry}");
    ok(&d3d(&["sweep", "--config", s(&file)]));
    for (name, rate) in [("mu0", 0.0), ("mu0.5", 0.5)] {
        let cell = out.join("Hopper-v4/RLRD/seed0").join(name);
        let r = read_json(&cell.join("results.json"));
        assert_eq!(r["algo"], "rlrd");
        let rates: Vec<f64> = r["results"]
            .as_array()
            .expect("results")
            .iter()
            .map(|x| x["drop_rate"].as_f64().expect("rate"))
            .collect();
        assert_eq!(rates, [rate], "{name} is evaluated at its rate only");
        let config = std::fs::read_to_string(cell.join("run/config.toml")).expect("config");
        assert!(
            config.contains(&format!("drop_rate = {rate:?}")),
            "{config}"
        );
        assert!(config.contains("steps = 300"), "{config}");
    }
    let report = read_json(&out.join("results.json"));
    let row = report["tables"][0]["methods"]
        .as_array()
        .expect("methods")
        .iter()
        .find(|m| m["label"] == "RLRD")
        .expect("an RLRD row")
        .clone();
    assert_eq!(row["seeds_done"], 1, "{row}");
    assert!(
        row["points"]
            .as_array()
            .expect("points")
            .iter()
            .all(|p| p["mean"].as_f64().is_some()),
        "every rate has its run: {row}"
    );
    // `--cell` needs only its own cell's dataset: none for an RLRD cell
    let out2 = dir.path().join("out2");
    let gone = text
        .replace(s(&out), s(&out2))
        .replace(s(&data), s(&dir.path().join("gone.hdf5")))
        .replace("drop_rates = [0, 0.5]", "drop_rates = [0.5]");
    let file2 = dir.path().join("gone.toml");
    std::fs::write(&file2, &gone).expect("write");
    ok(&d3d(&[
        "sweep",
        "--config",
        s(&file2),
        "--cell",
        "Hopper-v4/RLRD/seed0/mu0.5",
    ]));
    assert!(out2
        .join("Hopper-v4/RLRD/seed0/mu0.5/results.json")
        .is_file());
    fails(
        &d3d(&[
            "sweep",
            "--config",
            s(&file2),
            "--cell",
            "Hopper-v4/random/BC/seed0",
        ]),
        "key `tasks[0].datasets.random`",
    );

    let bad = text.replace("steps = 300\n", "steps = 300\nestimation = [\"hold\"]\n");
    std::fs::write(&file, bad).expect("write");
    fails(
        &d3d(&["sweep", "--config", s(&file), "--dry-run"]),
        "key `algos[1].estimation`: not for algo = \"rlrd\"",
    );
}

/// What a Slurm array task runs, without Slurm: `--cell NAME` trains and evaluates that one
/// cell in the foreground (then skips it), `--status` lists each cell, and `--runner slurm
/// --dry-run` prints the job-array script of the cells left, submitting nothing.
#[test]
fn one_cell_status_and_the_slurm_script() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = dataset(dir.path());
    let out = dir.path().join("out");
    let text = format!(
        "out = \"{out}\"\ndrop_rates = [0, 0.5]\nseeds = [0, 1]\nepisodes = 2\n\
         [slurm]\npartition = \"short\"\nmem = \"2G\"\n\
         [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ random = \"{data}\" }}\n\
         [[algos]]\nlabel = \"BC\"\nalgo = \"bc\"\npreset = \"tiny\"\nsteps = 30\n",
        out = s(&out),
        data = s(&data),
    );
    let file = dir.path().join("sweep.toml");
    std::fs::write(&file, &text).expect("write");
    let cfg = s(&file);
    let cell = "Hopper-v4/random/BC/seed1";
    ok(&d3d(&["sweep", "--config", cfg, "--cell", cell]));
    assert!(out.join(cell).join("results.json").is_file());
    assert!(
        !out.join("Hopper-v4/random/BC/seed0").exists(),
        "only that cell ran"
    );
    let again = ok(&d3d(&["sweep", "--config", cfg, "--cell", cell]));
    assert!(again.contains("skip"), "{again}");
    let status = ok(&d3d(&["sweep", "--config", cfg, "--status"]));
    assert!(
        status.contains("to do      -                Hopper-v4/random/BC/seed0"),
        "{status}"
    );
    assert!(
        status.contains(&format!("done       -                {cell}")),
        "{status}"
    );
    assert!(status.contains("2 cells: 1 to do, 1 done"), "{status}");

    let script = ok(&d3d(&[
        "sweep",
        "--config",
        cfg,
        "--runner",
        "slurm",
        "--dry-run",
        "--mem",
        "4G",
        "--extra",
        "--qos=low",
    ]));
    for line in [
        "#SBATCH --array=0-0",
        "#SBATCH --requeue",
        "#SBATCH --partition=short",
        "#SBATCH --mem=4G",
        "#SBATCH --qos=low",
        "  'Hopper-v4/random/BC/seed0'",
        "--cell \"${cells[$SLURM_ARRAY_TASK_ID]}\"",
    ] {
        assert!(script.contains(line), "`{line}` not in:\n{script}");
    }
    assert!(
        !script.contains(cell),
        "a done cell is not submitted:\n{script}"
    );
    assert!(!out.join("slurm").exists(), "--dry-run writes nothing");

    fails(
        &d3d(&[
            "sweep",
            "--config",
            cfg,
            "--cell",
            "Hopper-v4/random/BC/seed7",
        ]),
        "--cell Hopper-v4/random/BC/seed7: not a cell of sweep file",
    );
    fails(
        &d3d(&["sweep", "--config", cfg, "--partition", "short"]),
        "go with --runner slurm",
    );
    let bad = text.replace("mem = \"2G\"", "memory = \"2G\"");
    std::fs::write(&file, bad).expect("write");
    fails(
        &d3d(&["sweep", "--config", cfg, "--dry-run"]),
        "key `slurm.memory`: unknown key",
    );
}
