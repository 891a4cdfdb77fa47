"""Reference rollouts of Gymnasium's locomotion envs for tests/parity_locomotion.rs.

Run by the Rust test as `$D3D_PYREF locomotion_ref.py OUT.json` (gymnasium 1.4.0, mujoco
3.17.0, numpy 2). Every case builds `gymnasium.make(id, **kwargs)` (so TimeLimit, OrderEnforcing
and the passive checker wrap it, as users get it), resets with a seed, optionally moves the
state with `env.unwrapped.set_state(qpos, qvel)`, and steps seeded float32 actions through the
wrapped env. The Rust side starts from the recorded (qpos, qvel), since d3d's reset noise is its
own RNG stream, and must then reproduce every observation, reward and flag.

Floats are written as their IEEE bit patterns (f64 -> u64, f32 -> u32) so the JSON round trip
is exact.
"""

import json
import warnings
import sys

import gymnasium as gym
import mujoco
import numpy as np

warnings.filterwarnings("ignore", category=DeprecationWarning)

# (id, gymnasium.make kwargs, the matching d3d EnvOptions)
ENVS = [
    ("Hopper-v4", {}, {}),
    ("Walker2d-v4", {}, {}),
    ("HalfCheetah-v4", {}, {}),
    ("Ant-v4", {}, {}),
    ("Ant-v4", {"use_contact_forces": True}, {"use_contact_forces": True}),
    ("Hopper-v5", {}, {}),
    ("Walker2d-v5", {}, {}),
    ("HalfCheetah-v5", {}, {}),
    ("Ant-v5", {}, {}),
    ("Ant-v5", {"include_cfrc_ext_in_observation": False}, {"use_contact_forces": False}),
]

# Envs that also get a run past the 1000-step time limit.
LONG = {"Hopper-v4", "Walker2d-v5", "HalfCheetah-v4", "Ant-v5"}
LONG_STEPS = 1005
STEPS = 200
LARGE_STEPS = 300


def bits64(x):
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64).tolist()


def bits32(x):
    return np.ascontiguousarray(x, dtype=np.float32).view(np.uint32).tolist()


def run_case(name, env_id, kwargs, options, seed, action_scale, steps, perturb):
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    rng = np.random.default_rng(1000 + seed)
    if perturb:
        qpos = u.init_qpos + rng.normal(0.0, 0.1, u.model.nq)
        qvel = u.init_qvel + rng.normal(0.0, 1.0, u.model.nv)
        u.set_state(qpos, qvel)
        obs = u._get_obs()
    case = {
        "name": name,
        "id": env_id,
        "kwargs": kwargs,
        "options": options,
        "qpos": bits64(u.data.qpos),
        "qvel": bits64(u.data.qvel),
        "obs0": bits64(obs),
        "actions": [],
        "obs": [],
        "reward": [],
        "terminated": [],
        "truncated": [],
    }
    low, high = env.action_space.low, env.action_space.high
    for _ in range(steps):
        a = rng.uniform(low * action_scale, high * action_scale).astype(np.float32)
        obs, reward, terminated, truncated, _ = env.step(a)
        case["actions"].append(bits32(a))
        case["obs"].append(bits64(obs))
        case["reward"].append(bits64([reward])[0])
        case["terminated"].append(bool(terminated))
        case["truncated"].append(bool(truncated))
    env.close()
    return case


def main():
    out = sys.argv[1]
    cases = []
    for env_id, kwargs, options in ENVS:
        tag = env_id + "".join(f"[{k}={v}]" for k, v in kwargs.items())
        for seed in (0, 1, 2):
            cases.append(run_case(f"{tag} seed={seed}", env_id, kwargs, options, seed, 1.0, STEPS, False))
        cases.append(run_case(f"{tag} perturbed", env_id, kwargs, options, 3, 1.0, STEPS, True))
        cases.append(run_case(f"{tag} large actions", env_id, kwargs, options, 4, 4.0, LARGE_STEPS, False))
        if env_id in LONG and not kwargs:
            cases.append(run_case(f"{tag} long", env_id, kwargs, options, 5, 0.5, LONG_STEPS, False))
    meta = {
        "gymnasium": gym.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
    }
    with open(out, "w") as f:
        json.dump({"meta": meta, "cases": cases}, f)


if __name__ == "__main__":
    main()
