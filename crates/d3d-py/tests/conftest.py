"""Shared fixtures of the Python package's tests: the repository, the `d3d` binary (the CLI the
package must agree with), a small Hopper dataset and tiny runs of every registered algorithm,
made once per session with the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

# the CLI pins MKL's code path for reproducible numbers; the same here, before torch loads
os.environ.setdefault("MKL_CBWR", "COMPATIBLE")

REPO = Path(os.environ.get("D3D_REPO", Path(__file__).resolve().parents[3]))
BIN = Path(os.environ.get("D3D_BIN", REPO / "target" / "release" / "d3d"))

# every algorithm of the registry that trains offline, with the steps of its tiny run
ALGOS = {"bc": 50, "dt": 30, "defog": 30, "cql": 30, "d3d": 30}


def cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Runs the d3d binary (one thread) and returns the finished process."""
    if not BIN.exists():
        pytest.fail(f"{BIN} not found: run `make build` or set D3D_BIN")
    out = subprocess.run([str(BIN), *args], capture_output=True, text=True)
    if check and out.returncode != 0:
        pytest.fail(f"d3d {' '.join(args)} failed ({out.returncode}): {out.stderr}")
    return out


def python_child(code: str) -> subprocess.Popen:
    """Starts `python -c code` with pipes and SIGINT's default disposition: a test run from a
    non-interactive shell's background job inherits SIGINT ignored, and a Python started so
    ignores it too (no KeyboardInterrupt)."""
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


@pytest.fixture(scope="session")
def hopper_data(tmp_path_factory) -> Path:
    """1,500 transitions of random actions on Hopper-v4 (D4RL layout)."""
    path = tmp_path_factory.mktemp("data") / "hopper-random.hdf5"
    cli("collect", "--env", "Hopper-v4", "--policy", "random", "--transitions", "1500",
        "--seed", "0", "--threads", "1", "--out", str(path))
    return path


@pytest.fixture(scope="session")
def runs(tmp_path_factory, hopper_data) -> dict[str, Path]:
    """A tiny run folder of every offline algorithm, trained on `hopper_data`."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for algo, steps in ALGOS.items():
        run = root / algo
        cli("train", "--algo", algo, "--env", "Hopper-v4", "--dataset", str(hopper_data),
            "--preset", "tiny", "--steps", str(steps), "--threads", "1", "--out", str(run))
        out[algo] = run
    return out
