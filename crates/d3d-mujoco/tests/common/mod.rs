//! Shared by the parity tests: runs a reference script under the test-only Python
//! (`$D3D_PYREF`, default `.deps/pyref/bin/python`, made by `scripts/deps.sh test`) and parses
//! the JSON it writes. A missing interpreter fails the test with a clear message (never a skip).

use std::path::PathBuf;
use std::process::Command;

/// Runs `tests/ref/<script>` with the output path as its one argument; returns the parsed JSON.
pub fn run_reference<T: serde::de::DeserializeOwned>(script: &str) -> T {
    let crate_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var_os("D3D_PYREF")
        .map(PathBuf::from)
        .unwrap_or_else(|| crate_dir.join("../../.deps/pyref/bin/python"));
    assert!(
        python.exists(),
        "reference Python `{}` not found: run `make test-deps` (scripts/deps.sh test), or set \
         D3D_PYREF to a Python with gymnasium 1.4.0, gymnasium-robotics 1.4.2, mujoco 3.17.0",
        python.display()
    );
    let dir = tempfile::tempdir().expect("create temp dir");
    let out = dir.path().join("reference.json");
    let script = crate_dir.join("tests/ref").join(script);
    let run = Command::new(&python)
        .arg(&script)
        .arg(&out)
        .current_dir(dir.path())
        .output()
        .unwrap_or_else(|e| panic!("cannot run `{}`: {e}", python.display()));
    assert!(
        run.status.success(),
        "`{} {}` failed ({}):\n{}",
        python.display(),
        script.display(),
        run.status,
        String::from_utf8_lossy(&run.stderr)
    );
    let text = std::fs::read_to_string(&out).expect("read reference JSON");
    serde_json::from_str(&text).expect("parse reference JSON")
}
