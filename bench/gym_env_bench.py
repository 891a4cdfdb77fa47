"""Gymnasium's env steps/s measured the way `d3d bench env` measures d3d: uniform random
float32 actions, reset at episode end, for thread counts 1 and 2 and two modes:
- lockstep: N envs stepped together (1 thread: SyncVectorEnv in this process; 2: AsyncVectorEnv,
  one worker process per env, the closest Python has to threads), autoreset on episode end;
- free: each env runs its steps in its own process (multiprocessing), no synchronisation.

Usage: .deps/pyref/bin/python bench/gym_env_bench.py [--env Hopper-v4] [--steps 20000]
           [--envs-per-thread 1]
"""
import argparse
import json
import multiprocessing as mp
import time
import warnings

import gymnasium as gym
import numpy as np

warnings.filterwarnings("ignore")


def free_loop(args):
    env_id, steps, seed = args
    env = gym.make(env_id)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    lo, hi = env.action_space.low, env.action_space.high
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(lo, hi).astype(np.float32))
        if term or trunc:
            env.reset()
    return time.perf_counter() - t0


def free(env_id, threads, n, steps):
    if threads == 1:
        dt = sum(free_loop((env_id, steps, i)) for i in range(n))
    else:
        with mp.Pool(threads) as pool:
            t0 = time.perf_counter()
            pool.map(free_loop, [(env_id, steps, i) for i in range(n)])
            dt = time.perf_counter() - t0
    return n * steps / dt


def lockstep(env_id, threads, n, steps):
    fns = [lambda: gym.make(env_id)] * n
    venv = gym.vector.SyncVectorEnv(fns) if threads == 1 else gym.vector.AsyncVectorEnv(fns)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    lo, hi = venv.single_action_space.low, venv.single_action_space.high
    t0 = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.uniform(lo, hi, size=(n, lo.shape[0])).astype(np.float32))
    dt = time.perf_counter() - t0
    venv.close()
    return n * steps / dt


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="Hopper-v4")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--envs-per-thread", type=int, default=1)
    args = p.parse_args()
    rows = []
    for mode, fn in (("lockstep", lockstep), ("free", free)):
        for threads in (1, 2):
            n = threads * args.envs_per_thread
            rows.append({"mode": mode, "threads": threads, "envs": n,
                         "steps_per_sec": fn(args.env, threads, n, args.steps)})
    print(json.dumps({"env": args.env, "gymnasium": gym.__version__, "results": rows}))


if __name__ == "__main__":
    main()
