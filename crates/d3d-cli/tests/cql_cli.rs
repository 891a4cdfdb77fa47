//! CQL through the CLI: `d3d train --algo cql` writes a run that resumes bit for bit, whose
//! `policy.safetensors` is a policy file for `d3d eval --policy`, and which `d3d eval --run`
//! evaluates as CQL (the same actions either way); a CQL run folder given to another
//! algorithm, D3D-only flags, and a bad config value are one-line errors.

mod common;
use common::*;

fn train(data: &str, out: &str, steps: &str, extra: &[&str]) -> std::process::Output {
    let tiny = ["--preset", "tiny", "--steps", steps];
    train_hopper("cql", data, out, &[&tiny[..], extra].concat())
}

#[test]
fn cql_run_resumes_exactly_and_evaluates_as_its_policy_file() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = random_hopper(dir.path(), 1500);
    let (whole, parts) = (dir.path().join("whole"), dir.path().join("parts"));
    ok(&train(s(&data), s(&whole), "200", &[]));
    ok(&train(s(&data), s(&parts), "100", &[]));
    ok(&train(s(&data), s(&parts), "200", &["--resume"]));
    for file in ["policy.safetensors", "cql.safetensors", "optim.safetensors"] {
        let bytes = |d: &std::path::Path| std::fs::read(d.join(file)).expect("file");
        assert_eq!(bytes(&whole), bytes(&parts), "{file} differs after resume");
    }
    let lines = std::fs::read_to_string(whole.join("metrics.jsonl")).expect("metrics");
    let last: serde_json::Value =
        serde_json::from_str(lines.lines().last().expect("a line")).expect("json");
    assert_eq!(last["step"], 200);
    for key in ["loss/q", "loss/cql", "loss/policy", "alpha", "q/data"] {
        assert!(
            last[key].as_f64().is_some_and(f64::is_finite),
            "{key}: {last}"
        );
    }

    let eval = |what: &[&str], name: &str| {
        let json = dir.path().join(name);
        let args = [
            "eval",
            "--drop-rates",
            "0,0.5",
            "--episodes",
            "2",
            "--json",
            s(&json),
        ];
        ok(&d3d(&[&args[..], what].concat()));
        read_json(&json)
    };
    let by_run = eval(&["--run", s(&whole)], "run.json");
    assert_eq!(by_run["algo"], "cql");
    assert_eq!(by_run["results"][1]["estimation"], "hold");
    let policy = whole.join("policy.safetensors");
    let by_policy = eval(
        &["--policy", s(&policy), "--env", "Hopper-v4"],
        "policy.json",
    );
    for i in 0..2 {
        assert_eq!(
            by_run["results"][i]["returns"], by_policy["results"][i]["returns"],
            "the run and its policy file act alike"
        );
    }
    assert_eq!(read_json(&whole.join("policy.json"))["step"], 200);

    fails(
        &d3d(&["eval", "--run", s(&whole), "--sampler", "ddpm"]),
        "CQL run",
    );
    let other = |algo: &str| train_hopper(algo, s(&data), s(&whole), &["--resume"]);
    fails(&other("bc"), "holds a CQL run");
    fails(&other("d3d"), "holds a CQL run");
    let cfg = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(whole.join("config.toml")).expect("config");
    std::fs::write(&cfg, text.replace("cql_alpha = 10.0", "cql_alpha = -1.0")).expect("cfg");
    let bad = train_hopper(
        "cql",
        s(&data),
        s(&dir.path().join("bad")),
        &["--config", s(&cfg)],
    );
    fails(&bad, "cql_alpha must be a number ≥ 0");
    let err = String::from_utf8_lossy(&bad.stderr).to_string();
    assert_eq!(err.matches("cql_alpha").count(), 1, "said once: {err}");
    assert!(err.contains("--config"), "{err}");
}

/// `--train-drop-rate`: the offline baselines train on the masked dataset (recorded in the
/// run's dataset.json, kept on resume); a rate outside [0, 1), D3D or DeFog, and a resume with
/// another rate are one-line errors.
#[test]
fn train_drop_rate_masks_the_training_data() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = random_hopper(dir.path(), 1500);
    let run = dir.path().join("masked");
    let masked = |extra: &[&str]| {
        let mut args = vec!["--train-drop-rate", "0.4", "--train-drop-seed", "3"];
        args.extend_from_slice(extra);
        train(s(&data), s(&run), "40", &args)
    };
    let out = masked(&[]);
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("of its observations dropped (rate 0.4, seed 3)"),
        "{err}"
    );
    let rec = read_json(&run.join("dataset.json"));
    assert_eq!(
        rec["train_drop"],
        serde_json::json!({ "rate": 0.4, "seed": 3 })
    );
    ok(&train(
        s(&data),
        s(&run),
        "60",
        &[
            "--resume",
            "--train-drop-rate",
            "0.4",
            "--train-drop-seed",
            "3",
        ],
    ));
    let json = dir.path().join("masked.json");
    ok(&d3d(&[
        "eval",
        "--run",
        s(&run),
        "--drop-rates",
        "0.4",
        "--episodes",
        "1",
        "--json",
        s(&json),
    ]));
    assert_eq!(
        read_json(&json)["train_drop"],
        rec["train_drop"],
        "the report says so"
    );
    fails(
        &train(s(&data), s(&run), "80", &["--resume"]),
        "was trained with --train-drop-rate 0.4 (seed 3)",
    );
    fails(
        &train(
            s(&data),
            s(&run),
            "80",
            &["--resume", "--train-drop-rate", "0.2"],
        ),
        "resume it the same way",
    );
    fails(
        &train(
            s(&data),
            s(&dir.path().join("x")),
            "10",
            &["--train-drop-rate", "1.5"],
        ),
        "--train-drop-rate: drop rate must be in [0, 1), got 1.5",
    );
    for algo in ["d3d", "defog"] {
        let out = dir.path().join(algo);
        let flags = ["--preset", "tiny", "--train-drop-rate", "0.4"];
        fails(
            &train_hopper(algo, s(&data), s(&out), &flags),
            "does not train on a masked dataset",
        );
    }
}
