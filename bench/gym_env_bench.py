"""Gymnasium's env steps/s measured the way `d3d bench env` measures d3d: uniform random float32
actions, reset at episode end; 1 thread = one env in this process, N threads = N envs in
gymnasium's AsyncVectorEnv (one worker process each, the closest Python has to threads).

Usage: .deps/pyref/bin/python bench/gym_env_bench.py [--env Hopper-v4] [--steps 50000]
"""
import argparse
import json
import time

import gymnasium as gym
import numpy as np


def single(env_id, steps):
    env = gym.make(env_id)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    lo, hi = env.action_space.low, env.action_space.high
    t0 = time.perf_counter()
    for _ in range(steps):
        a = rng.uniform(lo, hi).astype(np.float32)
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def vector(env_id, n, steps):
    venv = gym.vector.AsyncVectorEnv([lambda: gym.make(env_id)] * n)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    lo, hi = venv.single_action_space.low, venv.single_action_space.high
    t0 = time.perf_counter()
    for _ in range(steps):
        a = rng.uniform(lo, hi, size=(n, lo.shape[0])).astype(np.float32)
        venv.step(a)  # autoreset on done
    dt = time.perf_counter() - t0
    venv.close()
    return n * steps / dt


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="Hopper-v4")
    p.add_argument("--steps", type=int, default=50000)
    args = p.parse_args()
    rows = [{"threads": 1, "steps_per_sec": single(args.env, args.steps)},
            {"threads": 2, "steps_per_sec": vector(args.env, 2, args.steps)}]
    print(json.dumps({"env": args.env, "gymnasium": gym.__version__, "results": rows}))


if __name__ == "__main__":
    main()
