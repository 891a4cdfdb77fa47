"""Steps/s of 16 Hopper-v4 envs from Python: `d3d.VecEnv` (native threads, the GIL released) on
1 and 2 threads against Gymnasium's own Hopper-v4 in `SyncVectorEnv` (one process) and
`AsyncVectorEnv` (a worker process per env), each with uniform random float32 actions and
next-step autoreset, measured in the same run. Prints one JSON line per vector env.

Usage: .deps/pyref/bin/python bench/py_vec_env.py [--envs 16] [--steps 500] [--drop-rate 0]
(with the wheel installed: make test, or pip install target/wheels/d3d-*.whl)
"""
import argparse
import json
import time
import warnings

import gymnasium as gym
import numpy as np

import d3d

warnings.filterwarnings("ignore")


def measure(vec, steps, seed=0):
    vec.reset(seed=seed)
    rng = np.random.default_rng(seed)
    low, high = vec.single_action_space.low, vec.single_action_space.high
    actions = rng.uniform(low, high, size=(steps, vec.num_envs, len(low))).astype(np.float32)
    vec.step(actions[0])  # warm-up
    t0 = time.perf_counter()
    for a in actions:
        vec.step(a)
    return steps * vec.num_envs / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--drop-rate", type=float, default=0.0)
    args = p.parse_args()
    n = args.envs
    rows = []
    for threads in (1, 2):
        vec = d3d.VecEnv("Hopper-v4", n, drop_rate=args.drop_rate, threads=threads)
        rows.append((f"d3d.VecEnv threads={threads}", measure(vec, args.steps)))
    sync = gym.vector.SyncVectorEnv([lambda: gym.make("Hopper-v4") for _ in range(n)])
    rows.append(("gymnasium SyncVectorEnv", measure(sync, args.steps)))
    sync.close()
    async_ = gym.vector.AsyncVectorEnv([lambda: gym.make("Hopper-v4") for _ in range(n)])
    rows.append((f"gymnasium AsyncVectorEnv ({n} processes)", measure(async_, args.steps)))
    async_.close()
    base = rows[2][1]
    for name, sps in rows:
        print(json.dumps({"vector_env": name, "envs": n, "steps_per_s": round(sps),
                          "vs_sync": round(sps / base, 2)}))


if __name__ == "__main__":
    main()
