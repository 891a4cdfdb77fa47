//! BC through the CLI: `d3d train --algo bc` writes a run whose `policy.safetensors` is a policy
//! file for `d3d eval --policy` and `d3d collect --policy/--mix` (how an Adroit `cloned` set is
//! made: BC rollouts mixed 50/50 with expert ones); a run stopped and resumed repeats the
//! uninterrupted one bit for bit; `d3d eval --run` evaluates it as BC; D3D-only flags and
//! another algorithm's --resume into it are one-line errors; Ant-v4 contact-force datasets
//! (111 dims, as D4RL's) train and evaluate without a flag.

mod common;
use common::*;

fn train(data: &str, out: &str, steps: &str, extra: &[&str]) -> std::process::Output {
    let tiny = ["--preset", "tiny", "--steps", steps];
    train_hopper("bc", data, out, &[&tiny[..], extra].concat())
}

#[test]
fn bc_run_is_a_policy_and_resumes_exactly() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = random_hopper(dir.path(), 1500);
    let (whole, parts) = (dir.path().join("whole"), dir.path().join("parts"));
    ok(&train(s(&data), s(&whole), "200", &[]));
    ok(&train(s(&data), s(&parts), "100", &[]));
    ok(&train(s(&data), s(&parts), "200", &["--resume"]));
    let weights = |d: &std::path::Path| std::fs::read(d.join("policy.safetensors")).expect("w");
    assert_eq!(weights(&whole), weights(&parts), "resumed weights differ");
    let metrics = |d: &std::path::Path| {
        std::fs::read_to_string(d.join("metrics.jsonl"))
            .expect("metrics")
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).expect("json");
                (v["step"].as_u64(), v["loss/action"].as_f64())
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(metrics(&whole), metrics(&parts));
    assert_eq!(metrics(&whole).len(), 10);

    // eval --run: a BC result file
    let json = dir.path().join("eval.json");
    ok(&d3d(&[
        "eval",
        "--run",
        s(&whole),
        "--drop-rates",
        "0,0.5",
        "--episodes",
        "2",
        "--json",
        s(&json),
    ]));
    let v = read_json(&json);
    assert_eq!(v["algo"], "bc");
    assert_eq!(v["run"], s(&whole));
    assert_eq!(v["results"][1]["estimation"], "hold");
    let policy = whole.join("policy.safetensors");
    let meta = read_json(&whole.join("policy.json"));
    assert_eq!(meta["env"], "Hopper-v4");
    assert_eq!(meta["step"], 200);

    // collect: the BC policy alone, and mixed with the shipped expert (a `cloned`-style set)
    let cloned = dir.path().join("cloned.hdf5");
    ok(&d3d(&[
        "collect",
        "--env",
        "Hopper-v4",
        "--mix",
        &format!("{},expert", s(&policy)),
        "--transitions",
        "300",
        "--out",
        s(&cloned),
    ]));
    let info = d3d(&[
        "dataset",
        "info",
        s(&cloned),
        "--env",
        "Hopper-v4",
        "--json",
    ]);
    let info: serde_json::Value = serde_json::from_str(&ok(&info)).expect("info json");
    assert_eq!(info["transitions"], 600, "{info}");

    fails(
        &d3d(&["eval", "--run", s(&whole), "--sampler", "ddpm"]),
        "BC run",
    );
    fails(
        &train_hopper("dt", s(&data), s(&whole), &["--resume"]),
        "holds a BC run",
    );
    fails(&train(s(&data), s(&whole), "200", &[]), "--resume");
}

/// D4RL's ant data are Ant-v4 with contact forces (111 dims): `d3d train` takes the layout
/// from the dataset and `d3d eval --run` from the model, with no flag.
#[test]
fn ant_contact_force_datasets_train_and_evaluate() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = dir.path().join("ant.hdf5");
    ok(&d3d(&[
        "collect",
        "--env",
        "Ant-v4",
        "--use-contact-forces",
        "true",
        "--policy",
        "random",
        "--transitions",
        "400",
        "--out",
        s(&data),
    ]));
    for algo in ["bc", "dt"] {
        let run = dir.path().join(algo);
        ok(&d3d(&[
            "train",
            "--algo",
            algo,
            "--env",
            "Ant-v4",
            "--dataset",
            s(&data),
            "--preset",
            "tiny",
            "--steps",
            "20",
            "--out",
            s(&run),
        ]));
        let json = dir.path().join(format!("{algo}.json"));
        ok(&d3d(&[
            "eval",
            "--run",
            s(&run),
            "--drop-rates",
            "0.5",
            "--episodes",
            "1",
            "--json",
            s(&json),
        ]));
        assert_eq!(read_json(&json)["env"], "Ant-v4");
    }
    let meta = read_json(&dir.path().join("bc").join("policy.json"));
    assert_eq!(meta["obs_dim"], 111);
    assert_eq!(meta["use_contact_forces"], true);
    // the 27-dim layout asked for explicitly does not fit the model
    fails(
        &d3d(&[
            "eval",
            "--run",
            s(&dir.path().join("dt")),
            "--use-contact-forces",
            "false",
        ]),
        "obs/act dims",
    );
}
