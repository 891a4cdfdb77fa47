"""Training from Python: `d3d.train` writes the run folder `d3d train` writes, weights equal bit
for bit for every offline algorithm (one thread); Ctrl-C stops it with a checkpoint of the step
it reached and `resume=True` goes on from there; bad arguments raise ValueError."""

from __future__ import annotations

import json
import signal
import subprocess
import textwrap
import time

import pytest

import d3d
from conftest import ALGOS, python_child


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_train_writes_the_clis_run(tmp_path, hopper_data, runs, algo):
    out = tmp_path / algo
    r = d3d.train(algo, "Hopper-v4", hopper_data, out, preset="tiny", steps=ALGOS[algo],
                  threads=1, progress=False)
    # the model's steps (DeFog: the masked phase, then its fine-tuning) are the CLI run's
    cli_steps = json.loads((runs[algo] / "state.json").read_text())["step"]
    assert r["steps"] == cli_steps and r["algo"] == algo, r
    weights = sorted(p.name for p in runs[algo].glob("*.safetensors"))
    assert weights, f"no weights in {runs[algo]}"
    for name in weights:
        assert (out / name).read_bytes() == (runs[algo] / name).read_bytes(), name
    # the folder is a run for the evaluator
    agent = d3d.load_agent(str(out))
    assert agent.algo == algo


def test_ctrl_c_stops_training_at_a_checkpoint_and_resume_goes_on(tmp_path, hopper_data):
    out = tmp_path / "bc"
    code = textwrap.dedent(f"""
        import d3d
        print("ready", flush=True)
        try:
            d3d.train("bc", "Hopper-v4", {str(hopper_data)!r}, {str(out)!r}, preset="tiny",
                      steps=10**9, threads=1, progress=False)
            print("finished")
        except KeyboardInterrupt:
            print("interrupted", flush=True)
    """)
    proc = python_child(code)
    assert proc.stdout.readline().strip() == "ready"
    t0 = time.time()
    while not (out / "metrics.jsonl").exists():
        assert time.time() - t0 < 30, "no training within 30 s"
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    try:
        stdout, stderr = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("training did not stop within 30 s of SIGINT")
    assert stdout.strip() == "interrupted", (stdout, stderr)
    assert "checkpoint saved there" in stderr, stderr
    step = json.loads((out / "state.json").read_text())["step"]
    assert f"interrupted at step {step}," in stderr, stderr
    r = d3d.train("bc", "Hopper-v4", hopper_data, out, steps=step + 10, resume=True,
                  threads=1, progress=False)
    assert r["steps"] == step + 10


def test_bad_arguments_raise_value_error(tmp_path, hopper_data):
    cases = [
        (dict(algo="ppo"), "algo ppo: not one of"),
        (dict(preset="huge"), "preset huge"),
        (dict(preset="tiny", config=tmp_path / "c.toml"), "give one of them"),
        (dict(algo="td3"), "trains online"),
        (dict(steps=0), "--steps: must be at least 1"),
    ]
    for change, needle in cases:
        args = dict(algo="bc", env="Hopper-v4", dataset=hopper_data, out=tmp_path / "run",
                    preset="tiny", progress=False)
        args.update(change)
        with pytest.raises(ValueError, match=needle):
            d3d.train(**args)
    with pytest.raises(FileNotFoundError, match="none.hdf5"):
        d3d.train("bc", "Hopper-v4", tmp_path / "none.hdf5", tmp_path / "run", progress=False)
