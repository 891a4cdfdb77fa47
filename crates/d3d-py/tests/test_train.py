"""Training from Python: `d3d.train` writes the run folder `d3d train` writes, weights equal bit
for bit for every offline algorithm (one thread), and `d3d.train_online` the one of `d3d
train-online` for TD3 and RLRD; Ctrl-C stops either with a checkpoint of the step it reached
and `resume=True` goes on from there; bad arguments raise ValueError."""

from __future__ import annotations

import json
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import pytest

import d3d
from conftest import ALGOS, cli, python_child


def interrupt(call: str, wait_for: Path, within: float) -> tuple[str, str]:
    """Runs `d3d.<call>` in a child Python, sends it SIGINT once `wait_for` exists, and
    returns its stdout and stderr: stdout is `interrupted` where KeyboardInterrupt came."""
    code = textwrap.dedent(f"""
        import d3d
        print("ready", flush=True)
        try:
            d3d.{call}
            print("finished")
        except KeyboardInterrupt:
            print("interrupted", flush=True)
    """)
    proc = python_child(code)
    assert proc.stdout.readline().strip() == "ready"
    t0 = time.time()
    while not wait_for.exists():
        assert time.time() - t0 < within, f"no {wait_for.name} within {within} s"
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("training did not stop within 30 s of SIGINT")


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
    stdout, stderr = interrupt(
        f"train('bc', 'Hopper-v4', {str(hopper_data)!r}, {str(out)!r}, preset='tiny', "
        "steps=10**9, threads=1, progress=False)", out / "metrics.jsonl", 30)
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


# short online runs: the CLI's flags and the same settings as `d3d.train_online` arguments
ONLINE = {
    "td3": dict(steps=400, start_steps=100, eval_interval=200, eval_episodes=1,
                checkpoint_interval=200),
    "rlrd": dict(preset="tiny", drop_rate=0.4),
}


def flags(kwargs: dict) -> list[str]:
    return [a for k, v in kwargs.items() for a in (f"--{k.replace('_', '-')}", str(v))]


@pytest.mark.parametrize("algo", sorted(ONLINE))
def test_train_online_writes_the_clis_run(tmp_path, algo):
    cli_out, out = tmp_path / "cli", tmp_path / "py"
    cli("train-online", algo, "--env", "Hopper-v4", "--threads", "1", "--out", str(cli_out),
        *flags(ONLINE[algo]))
    r = d3d.train_online(algo, "Hopper-v4", out, threads=1, progress=False, **ONLINE[algo])
    records = [json.loads(line) for line in (cli_out / "checkpoints.jsonl").read_text().split()]
    assert len(records) == 2 and r["steps"] == records[-1]["step"], (r, records)
    assert [c["step"] for c in r["checkpoints"]] == [c["step"] for c in records]
    assert [c["eval_return_mean"] for c in r["checkpoints"]] == \
        [c["eval_return_mean"] for c in records]
    policies = sorted(p.name for p in cli_out.glob("policy_*.safetensors"))
    assert len(policies) == 2, policies
    for name in policies + ["state/nets.safetensors"]:
        assert (out / name).read_bytes() == (cli_out / name).read_bytes(), name
    assert r["summary"].startswith(f"Hopper-v4 {algo.upper()} seed 0"), r["summary"]
    agent = d3d.load_agent(str(out))
    assert agent.algo == algo


def test_ctrl_c_stops_online_training_and_resume_goes_on(tmp_path):
    out = tmp_path / "td3"
    settings = dict(ONLINE["td3"], steps=10**9)
    stdout, stderr = interrupt(
        f"train_online('td3', 'Hopper-v4', {str(out)!r}, threads=1, progress=False, "
        f"**{settings!r})", out / "checkpoints.jsonl", 60)
    assert stdout.strip() == "interrupted", (stdout, stderr)
    assert "checkpoint saved there" in stderr, stderr
    step = json.loads((out / "state" / "state.json").read_text())["step"]
    assert f"interrupted at step {step}," in stderr, stderr
    r = d3d.train_online("td3", "Hopper-v4", out, resume=True, threads=1, progress=False,
                         **dict(settings, steps=step + 200))
    assert r["steps"] == step + 200, r


def test_train_online_bad_arguments_raise_value_error(tmp_path):
    cases = [
        (dict(algo="bc"), "algo bc: not td3 or rlrd"),
        (dict(algo="td3", preset=None, drop_rate=0.2), "drop_rate: not a TD3 setting"),
        (dict(save_replay=tmp_path / "r.hdf5"), "save_replay: not an RLRD setting"),
        (dict(drop_rate=1.0), "--drop-rate 1: must be in"),
        (dict(drop_rate=0.2, random_delays=True), "--random-delays: not with --drop-rate"),
        (dict(backup="td"), "backup td: not reference or n-step"),
        (dict(preset="huge"), "preset huge"),
        (dict(env="Nope-v0"), "--env"),
    ]
    for change, needle in cases:
        args = dict(algo="rlrd", env="Hopper-v4", out=tmp_path / "run", preset="tiny",
                    progress=False)
        args.update(change)
        with pytest.raises(ValueError, match=needle):
            d3d.train_online(**args)
    assert not (tmp_path / "run").exists()
