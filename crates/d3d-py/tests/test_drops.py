"""The frame-drop protocol through Python: eq. (1) (a dropped observation is zeros, flagged),
eq. (2) (rewards held back and handed over summed; an episode's delivered rewards add up to its
true return), and drop patterns that depend on the seeds only."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import d3d


def run_episode(env, seed, policy_seed=0):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(policy_seed)
    rows = []
    while True:
        a = rng.uniform(-0.3, 0.3, env.action_space.shape).astype(np.float32)
        obs, r, term, trunc, info = env.step(a)
        rows.append((obs, r, term, trunc, dict(info)))
        if term or trunc:
            return rows


@pytest.mark.parametrize("kwargs", [{"drop_rate": 0.6}, {"drop_rate": 0.5, "burst_length": 4.0}])
def test_rewards_are_conserved_and_dropped_frames_are_zeros(kwargs):
    env = gym.make("d3d/Walker2d-v4", **kwargs)
    for seed in range(3):
        rows = run_episode(env, seed)
        flags = np.array([info["dropped"] for *_, info in rows])
        assert 0 < flags.mean() < 1
        delivered = sum(r for _, r, *_ in rows)
        true = sum(info["true_reward"] for *_, info in rows)
        last = rows[-1][4]
        assert delivered == pytest.approx(true, abs=1e-9)
        assert last["true_return"] == pytest.approx(true, abs=1e-9)
        assert last["delivered_return"] == pytest.approx(true, abs=1e-9)
        assert last["pending_reward"] == 0.0
        assert last["dropped_steps"] == flags.sum() and last["steps"] == len(rows)
        pending = 0.0
        for obs, r, term, trunc, info in rows:
            pending += info["true_reward"]
            if info["dropped"] and not (term or trunc):
                assert r == 0.0 and not obs.any()
            else:
                assert r == pytest.approx(pending, abs=1e-9)
                pending = 0.0


def test_same_seeds_same_pattern_other_seeds_other_patterns():
    def pattern(drop_seed, seed):
        env = d3d.D3DEnv("Hopper-v4", drop_rate=0.4, drop_seed=drop_seed)
        env.reset(seed=seed)
        return [env.step(np.zeros(3, np.float32))[4]["dropped"] for _ in range(200)]

    assert pattern(0, 5) == pattern(0, 5)
    assert pattern(0, 5) != pattern(1, 5)
    assert pattern(0, 5) != pattern(0, 6)


def test_no_drops_is_the_plain_task():
    plain, dropless = d3d.D3DEnv("Hopper-v4"), d3d.D3DEnv("Hopper-v4", drop_rate=0.0)
    a, b = run_episode(plain, 3), run_episode(dropless, 3)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert np.array_equal(x[0], y[0]) and x[1:4] == y[1:4]
        assert not x[4]["dropped"] and x[1] == x[4]["true_reward"]


def test_an_explicit_mask_drops_exactly_its_steps():
    mask = [False, True, True, False, True]
    env = d3d.D3DEnv("Hopper-v4", mask=mask)
    env.reset(seed=0)
    got = [env.step(np.zeros(3, np.float32))[4]["dropped"] for _ in range(8)]
    assert got == mask + [False] * 3


def test_the_vector_env_is_n_single_envs_with_next_step_autoreset():
    n = 4
    vec = d3d.VecEnv("Hopper-v4", n, drop_rate=0.3, threads=2)
    singles = [d3d.D3DEnv("Hopper-v4", drop_rate=0.3) for _ in range(n)]
    obs, _ = vec.reset(seed=10)
    for i, e in enumerate(singles):
        o, _ = e.reset(seed=10 + i)
        assert np.array_equal(obs[i], o)
    rng = np.random.default_rng(0)
    ended = np.zeros(n, bool)
    resets = 0
    for _ in range(150):
        actions = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
        obs, rew, term, trunc, info = vec.step(actions)
        for i, e in enumerate(singles):
            if ended[i]:
                assert info["autoreset"][i] and rew[i] == 0 and not (term[i] or trunc[i])
                o, _ = e.reset()  # both streams continue
                assert np.array_equal(obs[i], o)
                resets += 1
                continue
            o, r, te, tr, inf = e.step(actions[i])
            assert np.array_equal(obs[i], o) and r == rew[i]
            assert (te, tr, inf["dropped"]) == (term[i], trunc[i], info["dropped"][i])
        ended = term | trunc
    assert resets > 0, "no episode ended: the autoreset went untested"
    assert vec.observation_space.shape == (n, 11) and vec.action_space.shape == (n, 3)


def test_gymnasium_make_vec_builds_the_native_vector_env():
    vec = gym.make_vec("d3d/Hopper-v4", num_envs=3, vectorization_mode="vector_entry_point",
                       drop_rate=0.2)
    assert isinstance(vec, d3d.VecEnv)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (3, 11)
