//! Every results file the repository holds (`d3d eval --json` outputs under results/ and
//! docs/results/, and the sweep cells') reads as an [`EvalReport`] and writes back byte for
//! byte: the one report type is the format those files have, so the sweep sees old cells as
//! done and a re-evaluation can be compared with `cmp`.

use std::path::{Path, PathBuf};

use d3d_algos::EvalReport;

fn results_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            results_files(&p, out);
        } else if p.file_name().is_some_and(|n| n == "results.json")
            || (p.extension().is_some_and(|x| x == "json") && dir.ends_with("docs/results"))
        {
            out.push(p);
        }
    }
}

#[test]
fn committed_results_round_trip_byte_for_byte() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut files = Vec::new();
    results_files(&root.join("results"), &mut files);
    results_files(&root.join("docs/results"), &mut files);
    let cells: Vec<&PathBuf> = files
        .iter()
        .filter(|p| p.components().count() > root.components().count() + 3)
        .collect();
    assert!(cells.len() >= 10, "too few results files found: {files:?}");
    let mut failures = Vec::new();
    for path in &files {
        let text = std::fs::read_to_string(path).expect("read");
        // the sweep's aggregate `<out>/results.json` is another format
        if text.contains("\"tables\"") {
            continue;
        }
        match EvalReport::read(path) {
            Ok(r) => {
                let back = r.to_json().expect("json");
                if back.trim_end() != text.trim_end() {
                    failures.push(format!("{}: differs when written back", path.display()));
                }
            }
            Err(e) => failures.push(e.to_string()),
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Every run config the repository holds (shipped policies' runs, kept checkpoints, the
/// sweeps' config files) reads under the strict readers: no key the configs do not know.
#[test]
fn committed_configs_read_strictly() {
    use d3d_algos::{algo_of, Algo};
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut checked = 0;
    for parent in ["policies", "checkpoints"] {
        for e in std::fs::read_dir(root.join(parent)).expect("ls").flatten() {
            let dir = e.path();
            let mut dirs = vec![dir.clone()];
            dirs.extend(
                std::fs::read_dir(&dir)
                    .into_iter()
                    .flatten()
                    .flatten()
                    .map(|e| e.path()),
            );
            for d in dirs.into_iter().filter(|d| d.join("config.toml").is_file()) {
                let algo = algo_of(&d).expect("algo");
                let ok = match algo {
                    Algo::D3d => d3d_nn::d3d::read_config(&d)
                        .map(drop)
                        .map_err(|e| e.to_string()),
                    Algo::Dt | Algo::Defog => d3d_nn::dt_train::read_config(&d)
                        .map(drop)
                        .map_err(|e| e.to_string()),
                    Algo::Bc => d3d_nn::bc::read_config(&d)
                        .map(drop)
                        .map_err(|e| e.to_string()),
                    Algo::Cql => d3d_nn::cql::read_config(&d)
                        .map(drop)
                        .map_err(|e| e.to_string()),
                    Algo::Rlrd => d3d_nn::rlrd::read_config(&d)
                        .map(drop)
                        .map_err(|e| e.to_string()),
                    Algo::Td3 => {
                        let text = std::fs::read_to_string(d.join("config.toml")).expect("read");
                        d3d_nn::run::parse_config::<d3d_nn::online::OnlineConfig>(&text).map(drop)
                    }
                };
                assert!(ok.is_ok(), "{}: {ok:?}", d.display());
                checked += 1;
            }
        }
    }
    for file in [
        "sweeps/walker2d-d3d-cpu.toml",
        "sweeps/ablation/walker2d-ema9999.toml",
    ] {
        let r = Algo::D3d
            .get()
            .check_config_file("Walker2d-v4", &root.join(file));
        assert!(r.is_ok(), "{file}: {r:?}");
        checked += 1;
    }
    assert!(checked >= 5, "{checked}");
}
