//! DT and DeFog through the CLI in seconds: `collect` a random Hopper dataset → `train --algo
//! dt|defog --preset tiny` → `eval --run` at two drop rates (JSON: algo, estimation `hold`,
//! drop fraction); DeFog's fine-tuning phase shows in metrics.jsonl; `--resume` continues a
//! DT run (DeFog's resume across phases is tested bit-exact in d3d-nn's tests/dt.rs); the wrong `--algo` for a run folder, D3D-only eval flags and a config of the other
//! algorithm exit 2 with one line.

use std::path::Path;

mod common;
use common::*;

fn phases(metrics: &Path) -> Vec<(u64, String)> {
    std::fs::read_to_string(metrics)
        .expect("metrics")
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("json line");
            assert!(v["loss/action"].is_f64() && v["lr"].is_f64(), "{l}");
            (
                v["step"].as_u64().expect("step"),
                v["phase"].as_str().expect("phase").to_string(),
            )
        })
        .collect()
}

#[test]
fn train_resume_eval_dt_and_defog() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = random_hopper(dir.path(), 3000);
    for algo in ["dt", "defog"] {
        let run = dir.path().join(algo);
        let train = |steps: &str, resume: bool| {
            let mut a = vec![
                "train",
                "--algo",
                algo,
                "--env",
                "Hopper-v4",
                "--dataset",
                s(&data),
                "--preset",
                "tiny",
                "--steps",
                steps,
                "--seed",
                "3",
                "--out",
                s(&run),
            ];
            if resume {
                a.push("--resume");
            }
            d3d(&a)
        };
        ok(&train("60", false));
        fails(&train("60", false), "already holds a run");
        let other = if algo == "dt" { "defog" } else { "dt" };
        fails(
            &d3d(&[
                "train",
                "--algo",
                other,
                "--env",
                "Hopper-v4",
                "--dataset",
                s(&data),
                "--out",
                s(&run),
                "--resume",
            ]),
            "not --algo",
        );
        let expect: Vec<u64> = if algo == "dt" {
            ok(&train("100", true));
            (1..=10).map(|i| i * 10).collect()
        } else {
            // tiny DeFog: 60 masked steps, then 50 of fine-tuning; once fine-tuning has run,
            // the masked phase cannot grow, and a resume of the finished run changes nothing
            fails(&train("100", true), "fine-tuning already");
            ok(&train("60", true));
            (1..=11).map(|i| i * 10).collect()
        };
        let p = phases(&run.join("metrics.jsonl"));
        let steps: Vec<u64> = p.iter().map(|(s, _)| *s).collect();
        assert_eq!(
            steps, expect,
            "{algo}: each step logged once across the resume"
        );
        assert_eq!(
            p.iter().filter(|(_, ph)| ph == "finetune").count(),
            if algo == "dt" { 0 } else { 5 },
            "{algo}: fine-tuning phase"
        );
        let json = dir.path().join(format!("{algo}.json"));
        let out = ok(&d3d(&[
            "eval",
            "--run",
            s(&run),
            "--drop-rates",
            "0,0.6",
            "--episodes",
            "2",
            "--seed",
            "1",
            "--label",
            algo,
            "--dataset",
            "random",
            "--json",
            s(&json),
        ]));
        assert!(out.contains("hold"), "{out}");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("json");
        assert_eq!(v["algo"], algo);
        assert_eq!(v["dataset"], "random");
        let r = v["results"].as_array().expect("results");
        assert_eq!(r.len(), 2);
        assert_eq!(r[0]["drop_fraction"], 0.0);
        assert!(r[1]["drop_fraction"].as_f64().expect("fraction") > 0.3);
        assert!(r[1]["substitution_mae"].as_f64().expect("held-state error") > 0.0);
        assert!(r.iter().all(|x| x["estimation"] == "hold"));
        fails(
            &d3d(&["eval", "--run", s(&run), "--target-return", "0.5"]),
            "--target-return",
        );
        fails(
            &d3d(&["eval", "--run", s(&run), "--history", "1"]),
            "--history",
        );
    }
    // a DT config given to --algo defog
    let cfg = dir.path().join("dt").join("config.toml");
    let text = std::fs::read_to_string(&cfg).expect("config");
    assert!(text.starts_with("algo = \"dt\"\n"), "{text}");
    fails(
        &d3d(&[
            "train",
            "--algo",
            "defog",
            "--env",
            "Hopper-v4",
            "--dataset",
            s(&data),
            "--config",
            s(&cfg),
            "--out",
            s(&dir.path().join("x")),
        ]),
        "does not make a DeFog model",
    );
    // not a run folder
    fails(
        &d3d(&["eval", "--run", s(&dir.path().join("nothing"))]),
        "not a `d3d train` run folder",
    );
}
