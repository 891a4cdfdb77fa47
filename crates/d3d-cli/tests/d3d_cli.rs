//! D3D through the CLI in seconds: `collect` a random Hopper dataset → `train --algo d3d
//! --preset tiny` → `eval --run` at two drop rates × three estimation modes; `--resume`
//! continues a 20-step run to 30; bad inputs (another env's run, a corrupt or missing
//! checkpoint, a dataset of the wrong dims, an out-of-range target return) exit 2 with one line.

use std::path::Path;

mod common;
use common::*;

fn steps_of(metrics: &Path) -> Vec<u64> {
    std::fs::read_to_string(metrics)
        .expect("metrics")
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("json line");
            assert!(v["loss/diffusion"].is_f64() && v["loss/inverse"].is_f64());
            assert!(v["time/it_per_sec"].is_f64());
            v["step"].as_u64().expect("step")
        })
        .collect()
}

#[test]
fn collect_train_resume_eval() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = random_hopper(dir.path(), 3000);
    let run = dir.path().join("run");
    let train = |steps: &str, extra: &[&str]| {
        let mut a = vec![
            "train",
            "--algo",
            "d3d",
            "--env",
            "Hopper-v4",
            "--dataset",
            s(&data),
            "--preset",
            "tiny",
            "--steps",
            steps,
            "--out",
            s(&run),
        ];
        a.extend_from_slice(extra);
        d3d(&a)
    };
    ok(&train("20", &[]));
    assert_eq!(steps_of(&run.join("metrics.jsonl")), [5, 10, 15, 20]);
    // a second start without --resume is refused; --resume continues to 30
    fails(&train("30", &[]), "--resume");
    ok(&train("30", &["--resume"]));
    assert_eq!(
        steps_of(&run.join("metrics.jsonl")),
        [5, 10, 15, 20, 25, 30]
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("model.json")).expect("meta"))
            .expect("json");
    assert_eq!(meta["step"], 30);

    let json = dir.path().join("eval.json");
    ok(&d3d(&[
        "eval",
        "--run",
        s(&run),
        "--drop-rates",
        "0,0.5",
        "--estimation",
        "iterative,direct,hold",
        "--episodes",
        "2",
        "--json",
        s(&json),
    ]));
    let v = read_json(&json);
    assert_eq!(v["algo"], "d3d");
    assert_eq!(v["env"], "Hopper-v4");
    let r = v["results"].as_array().expect("results");
    assert_eq!(r.len(), 6);
    for (i, res) in r.iter().enumerate() {
        let dropped = i >= 3;
        assert_eq!(
            res["drop_rate"].as_f64(),
            Some(if dropped { 0.5 } else { 0.0 })
        );
        assert_eq!(
            res["estimation"],
            ["iterative", "direct", "hold"][i % 3],
            "{res}"
        );
        assert_eq!(res["returns"].as_array().map(Vec::len), Some(2));
        if dropped {
            assert!(res["substitution_mae"].is_f64(), "setting {i}: {res}");
        }
    }

    // a setting's result does not depend on the settings evaluated before it
    let alone = dir.path().join("alone.json");
    ok(&d3d(&[
        "eval",
        "--run",
        s(&run),
        "--drop-rates",
        "0.5",
        "--estimation",
        "direct",
        "--episodes",
        "2",
        "--json",
        s(&alone),
    ]));
    let a = read_json(&alone);
    assert_eq!(a["results"][0]["estimation"], "direct");
    assert_eq!(
        a["results"][0]["returns"], r[4]["returns"],
        "μ 0.5 direct alone vs after four other settings"
    );

    // --config: a run's config.toml, edited, as the starting point of another run
    let cfg_text = std::fs::read_to_string(run.join("config.toml")).expect("config");
    assert!(cfg_text.starts_with("algo = \"d3d\"\n"), "{cfg_text}");
    let custom = dir.path().join("custom.toml");
    std::fs::write(&custom, cfg_text.replace("dim = 8", "dim = 16")).expect("write");
    let run2 = dir.path().join("run2");
    let with_config = |cfg: &Path, out: &Path| {
        d3d(&[
            "train",
            "--algo",
            "d3d",
            "--env",
            "Hopper-v4",
            "--dataset",
            s(&data),
            "--config",
            s(cfg),
            "--steps",
            "5",
            "--out",
            s(out),
        ])
    };
    ok(&with_config(&custom, &run2));
    let saved = std::fs::read_to_string(run2.join("config.toml")).expect("config");
    assert!(saved.contains("dim = 16"), "{saved}");
    let walker = dir.path().join("walker.toml");
    std::fs::write(&walker, cfg_text.replace("Hopper-v4", "Walker2d-v4")).expect("write");
    fails(
        &with_config(&walker, &dir.path().join("run3")),
        "Walker2d-v4",
    );
    // an unknown key, top-level or nested, is refused with its name
    for (from, to, key) in [
        (
            "horizon = ",
            "horizon_typo = 16\nhorizon = ",
            "horizon_typo",
        ),
        ("[unet]\n", "[unet]\ndimm = 64\n", "dimm"),
    ] {
        let typo = dir.path().join(format!("{key}.toml"));
        std::fs::write(&typo, cfg_text.replace(from, to)).expect("write");
        fails(&with_config(&typo, &dir.path().join(key)), key);
    }
    let broken = dir.path().join("broken.toml");
    std::fs::write(&broken, cfg_text.replace("history = 2", "history = 20")).expect("write");
    fails(
        &with_config(&broken, &dir.path().join("run4")),
        "horizon shorter than the history",
    );

    // warm-started DDIM from the CLI with one inpainted state, labelled for the figure
    ok(&d3d(&[
        "eval",
        "--run",
        s(&run),
        "--drop-rates",
        "0.5",
        "--estimation",
        "iterative",
        "--episodes",
        "2",
        "--sampler",
        "ddim:3",
        "--warm-start",
        "4:2",
        "--history",
        "1",
        "--label",
        "D3D-warm",
        "--dataset",
        "random",
        "--json",
        s(&json),
    ]));
    let v = read_json(&json);
    assert_eq!(v["sampler"], "ddim:3");
    assert_eq!(v["warm_start"]["k0"], 4);
    assert_eq!(v["history"], 1);
    assert_eq!(v["label"], "D3D-warm");
    assert_eq!(v["dataset"], "random");
    let base = [
        "eval",
        "--run",
        s(&run),
        "--episodes",
        "1",
        "--drop-rates",
        "0",
    ];
    let with = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        d3d(&a)
    };
    fails(&with(&["--sampler", "ddim"]), "--sampler");
    fails(&with(&["--warm-start", "4"]), "--warm-start");
    fails(&with(&["--history", "0"]), "--history");
    // tiny preset: K = 10
    fails(&with(&["--warm-start", "10:2"]), "warm start k0 = 10");

    // bad inputs: one line, exit 2
    fails(
        &d3d(&[
            "eval",
            "--run",
            s(&run),
            "--env",
            "Walker2d-v4",
            "--episodes",
            "1",
        ]),
        "Hopper-v4",
    );
    fails(
        &d3d(&[
            "eval",
            "--run",
            s(&run),
            "--target-return",
            "2.0",
            "--episodes",
            "1",
        ]),
        "target return",
    );
    // a dataset of other dims than the env's
    fails(
        &d3d(&[
            "train",
            "--algo",
            "d3d",
            "--env",
            "Walker2d-v4",
            "--dataset",
            s(&data),
            "--preset",
            "tiny",
            "--out",
            s(&dir.path().join("w")),
        ]),
        "--dataset",
    );
    // a run folder of another env
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).expect("mkdir");
    for f in [
        "config.toml",
        "model.json",
        "model.safetensors",
        "optim.safetensors",
        "state.json",
    ] {
        std::fs::copy(run.join(f), other.join(f)).expect("copy");
    }
    let cfg = std::fs::read_to_string(other.join("config.toml")).expect("cfg");
    std::fs::write(
        other.join("config.toml"),
        cfg.replace("Hopper-v4", "Walker2d-v4"),
    )
    .expect("write");
    fails(
        &d3d(&[
            "eval",
            "--run",
            s(&other),
            "--env",
            "Hopper-v4",
            "--episodes",
            "1",
        ]),
        "Walker2d-v4",
    );
    fails(
        &d3d(&[
            "train",
            "--algo",
            "d3d",
            "--env",
            "Hopper-v4",
            "--dataset",
            s(&data),
            "--out",
            s(&other),
            "--resume",
        ]),
        "Walker2d-v4",
    );
    // corrupt and missing checkpoints
    std::fs::write(run.join("model.safetensors"), b"garbage").expect("write");
    fails(
        &d3d(&["eval", "--run", s(&run), "--episodes", "1"]),
        "model.safetensors",
    );
    std::fs::remove_file(run.join("model.safetensors")).expect("rm");
    fails(
        &d3d(&["eval", "--run", s(&run), "--episodes", "1"]),
        "checkpoint not found",
    );
    fails(
        &d3d(&[
            "eval",
            "--run",
            s(&dir.path().join("nothing")),
            "--episodes",
            "1",
        ]),
        "config.toml",
    );
}

/// One writer per run folder: a second `train` of a folder that another process is training
/// gets one line naming that process, and the first run goes on untouched.
#[test]
fn a_run_folder_has_one_writer() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = random_hopper(dir.path(), 400);
    let run = dir.path().join("run");
    let args = |steps: &str| {
        vec![
            "train".to_string(),
            "--algo".into(),
            "d3d".into(),
            "--env".into(),
            "Hopper-v4".into(),
            "--dataset".into(),
            s(&data).into(),
            "--preset".into(),
            "tiny".into(),
            "--steps".into(),
            steps.into(),
            "--out".into(),
            s(&run).into(),
        ]
    };
    let mut first = std::process::Command::new(env!("CARGO_BIN_EXE_d3d"))
        .args(args("1000000"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let lock = run.join(".lock");
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&lock).map_or(true, |p| p.trim().is_empty()) {
        assert!(
            t0.elapsed().as_secs() < 60,
            "the first run never locked its folder"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let mut second = args("20");
    second.push("--resume".into());
    let second: Vec<&str> = second.iter().map(String::as_str).collect();
    let out = d3d(&second);
    let _ = first.kill();
    let _ = first.wait();
    fails(
        &out,
        &format!("in use by another d3d process (pid {})", first.id()),
    );
}

/// A resumed run must be given the data it was trained on (`dataset.json` in the run folder).
#[test]
fn resume_on_other_data_is_refused() {
    let dir = tempfile::tempdir().expect("tmp");
    let a = random_hopper(dir.path(), 300);
    let b = dir.path().join("other.hdf5");
    std::fs::copy(&a, &b).expect("copy");
    let c = dir.path().join("sub");
    std::fs::create_dir_all(&c).expect("mkdir");
    let c = random_hopper(&c, 350);
    let run = dir.path().join("run");
    let train = |data: &Path, steps: &str, resume: bool| {
        let mut args = vec![
            "train",
            "--algo",
            "bc",
            "--env",
            "Hopper-v4",
            "--preset",
            "tiny",
            "--steps",
            steps,
            "--dataset",
        ];
        args.extend([s(data), "--out", s(&run)]);
        if resume {
            args.push("--resume");
        }
        d3d(&args)
    };
    ok(&train(&a, "20", false));
    let record = read_json(&run.join("dataset.json"));
    assert_eq!(record["transitions"], 300);
    // the same arrays under another name resume; other arrays do not
    ok(&train(&b, "40", true));
    fails(&train(&c, "60", true), "was trained on");
    assert_eq!(read_json(&run.join("dataset.json")), record);
}
