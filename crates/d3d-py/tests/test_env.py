"""The Gymnasium-native tasks: Gymnasium's env checker, and parity with the CLI's `d3d replay`
(exact) and with Gymnasium's own env (observations within 1e-9, rewards within 1e-6, same
flags) from the same state under the same actions."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import d3d
from conftest import REPO, cli

warnings.filterwarnings("ignore", category=DeprecationWarning)


@pytest.mark.parametrize("env_id", d3d.env_ids())
@pytest.mark.parametrize("drop_rate", [0.0, 0.5])
def test_check_env_passes(env_id, drop_rate):
    env = gym.make(f"d3d/{env_id}", drop_rate=drop_rate)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    # Gymnasium's own MuJoCo envs get the same two: their observation bounds are ±inf too
    other = [str(w.message) for w in caught
             if "infinity" not in str(w.message) and w.category is not DeprecationWarning]
    assert not other, other
    obs, _ = env.reset(seed=1)
    assert obs.dtype == np.float64 and obs.shape == env.observation_space.shape
    assert env.action_space.dtype == np.float32


def replay_input(env_id: str, seed: int, steps: int, scale: float) -> dict:
    env = d3d.D3DEnv(env_id)
    env.reset(seed=seed)
    state = {k: v.tolist() for k, v in env.get_state().items()}
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    actions = (rng.uniform(low, high, size=(steps, len(low))) * scale).astype(np.float32)
    return {**state, "actions": actions.tolist()}


def python_replay(env_id: str, data: dict) -> list[dict]:
    env = d3d.D3DEnv(env_id)
    env.reset(seed=0)
    state = dict(data)
    actions = state.pop("actions")
    out = [{"obs": env.set_state(**state).tolist()}]
    for a in actions:
        obs, r, term, trunc, info = env.step(np.asarray(a, np.float32))
        line = {"obs": obs.tolist(), "reward": r, "terminated": term, "truncated": trunc}
        if "success" in info:
            line["success"] = info["success"]
        out.append(line)
    return out


def jsonl(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


# Hopper's scaled-up actions make it fall, so stepping goes on past termination; the Adroit
# cases are -v1 (gymnasium-robotics 1.4.2 has no -v2, d3d's D4RL-sign reward)
CASES = [("Hopper-v4", 3, 300, 3.0), ("Walker2d-v4", 4, 120, 1.0), ("Ant-v4", 5, 60, 1.0),
         ("HalfCheetah-v5", 6, 60, 1.0), ("AdroitHandPen-v1", 7, 110, 1.0),
         ("AdroitHandDoor-v1", 8, 40, 1.0)]


@pytest.mark.parametrize("env_id,seed,steps,scale", CASES)
def test_same_steps_as_the_cli_and_gymnasium(tmp_path, env_id, seed, steps, scale):
    data = replay_input(env_id, seed, steps, scale)
    path = tmp_path / "input.json"
    path.write_text(json.dumps(data))
    ours = python_replay(env_id, data)
    theirs = jsonl(cli("replay", "--env", env_id, "--input", str(path)).stdout)
    assert ours == theirs, "the Python env differs from `d3d replay`"
    gym_out = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "gym_replay.py"), "--env", env_id,
         "--input", str(path)], capture_output=True, text=True, check=True).stdout
    ref = jsonl(gym_out)
    assert len(ref) == len(ours)
    assert any(line.get("terminated") for line in ours[1:]) or not env_id.startswith("Hopper")
    for t, (a, b) in enumerate(zip(ours, ref)):
        np.testing.assert_allclose(a["obs"], b["obs"], rtol=0, atol=1e-9, err_msg=f"step {t}")
        if t:
            assert abs(a["reward"] - b["reward"]) <= 1e-6, f"step {t}"
            assert (a["terminated"], a["truncated"]) == (b["terminated"], b["truncated"])
            assert a.get("success") == b.get("success")


def test_time_limit_truncates():
    env = gym.make("d3d/AdroitHandPen-v2")
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, np.float32)
    for t in range(1, 101):
        _, _, term, trunc, _ = env.step(zero)
        assert trunc == (t == 100)
    assert env.unwrapped.max_episode_steps == 100


def test_unseeded_resets_differ_and_seeded_ones_repeat():
    env = d3d.D3DEnv("Hopper-v4")
    a, _ = env.reset()
    b, _ = env.reset()
    assert not np.array_equal(a, b)
    c, _ = env.reset(seed=9)
    d, _ = env.reset(seed=9)
    assert np.array_equal(c, d)


def test_bad_arguments_raise_one_line_value_errors():
    cases = [
        (lambda: gym.make("d3d/Hopper-v4", drop_rate=1.5), "drop_rate: drop rate must be in [0, 1)"),
        (lambda: d3d.D3DEnv("Swimmer-v4"), "unknown env ID `Swimmer-v4`"),
        (lambda: d3d.D3DEnv("Hopper-v4", drop_rate=0.2, mask=[True]), "mask:"),
        (lambda: d3d.D3DEnv("Hopper-v4", drop_rate=0.5, burst_length=0.5), "burst_length:"),
        (lambda: d3d.D3DEnv("Hopper-v4").step(np.zeros(2)), "action: "),
        (lambda: d3d.VecEnv("Hopper-v4", 0), "num_envs: must be at least 1"),
    ]
    for make, message in cases:
        with pytest.raises(ValueError) as e:
            make()
        assert message in str(e.value), str(e.value)
        assert "\n" not in str(e.value)
