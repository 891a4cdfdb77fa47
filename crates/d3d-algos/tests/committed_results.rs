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
