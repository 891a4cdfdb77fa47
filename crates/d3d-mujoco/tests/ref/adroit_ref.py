"""Reference rollouts of the four Adroit tasks for d3d's parity test (tests/parity_adroit.rs).

Run by the test with the interpreter in $D3D_PYREF (default: .deps/pyref/bin/python, the venv
scripts/deps.sh builds with gymnasium 1.4.0, gymnasium-robotics 1.4.2, mujoco 3.17.0):

    python adroit_ref.py OUT.json

For each task: gymnasium.make(id) (pen with max_episode_steps=100, d3d's pen episode length; the
registered default is 200), then cases of reset(seed), optionally a perturbed state set through
the env's own set_env_state (noise, or a state at the goal), and 200 steps of seeded float32 actions through the wrapped env
(TimeLimit, OrderEnforcing, PassiveEnvChecker). The steps continue past truncation, so every
task's last case shows `truncated` firing (door/relocate/hammer at step 200, pen at 100 and on).

Values d3d feeds back in (the state given to set_env_state, the actions) are written as Python
float reprs in strings, so they parse to the same bits; compared values are plain JSON numbers.
Also written: euler2quat/quat2euler test vectors from gymnasium_robotics.utils.rotations.
"""

import json
import sys
import warnings

import gymnasium as gym
import mujoco
import numpy as np

warnings.filterwarnings("ignore")  # the v1-reward notice gymnasium_robotics prints on import

import gymnasium_robotics  # noqa: E402
from gymnasium_robotics.utils import rotations  # noqa: E402

gym.register_envs(gymnasium_robotics)

TASKS = [
    ("AdroitHandDoor-v1", {}),
    ("AdroitHandPen-v1", {"max_episode_steps": 100}),
    ("AdroitHandRelocate-v1", {}),
    ("AdroitHandHammer-v1", {}),
]
STEPS = 200
# (seed, how the reset state is changed before stepping, action range). "noise": uniform noise
# on qpos (±0.02) and qvel (±0.1); "goal": a state at or near success (GOAL below), so the
# success and bonus branches of each reward run. Range 1.2 checks the clip to [-1, 1].
CASES = [
    (0, None, 1.0),
    (1, None, 1.0),
    (2, "noise", 1.0),
    (3, "noise", 1.2),
    (4, "goal", 1.0),
]


def goal_door(u, s):
    s["qpos"][28], s["qvel"][28], s["qpos"][29] = 1.3, 2.0, 1.0  # door_hinge, latch


def goal_pen(u, s):
    s["desired_orien"] = u.data.xquat[u.obj_body_id].copy()  # target = pen orientation


def goal_relocate(u, s):
    s["qpos"][30:33] = s["target_pos"] - s["obj_pos"]  # OBJTx/y/z: ball at the target


def goal_hammer(u, s):
    s["qpos"][26] = 0.09  # nail_dir: nail driven in


GOAL = {
    "AdroitHandDoor-v1": goal_door,
    "AdroitHandPen-v1": goal_pen,
    "AdroitHandRelocate-v1": goal_relocate,
    "AdroitHandHammer-v1": goal_hammer,
}


def exact(values):
    return [repr(float(v)) for v in np.asarray(values, dtype=np.float64).ravel()]


def plain(values):
    return [float(v) for v in np.asarray(values, dtype=np.float64).ravel()]


def run_case(task_index, env_id, kwargs, case_index, seed, perturb, act_range):
    env = gym.make(env_id, **kwargs)
    u = env.unwrapped
    obs, _ = env.reset(seed=seed)
    keys = list(u._state_space.spaces.keys())
    full = u.get_env_state()
    state = {k: np.array(full[k], dtype=np.float64) for k in keys}
    if perturb == "goal":
        GOAL[env_id](u, state)
    elif perturb == "noise":
        noise = np.random.default_rng(10_000 + 100 * task_index + case_index)
        state["qpos"] = state["qpos"] + noise.uniform(-0.02, 0.02, size=state["qpos"].shape)
        state["qvel"] = state["qvel"] + noise.uniform(-0.1, 0.1, size=state["qvel"].shape)
    if perturb is not None:
        u.set_env_state(state)
        obs = u._get_obs()
    env_state = u.get_env_state()

    act_rng = np.random.default_rng(1_000 * task_index + case_index)
    shape = (STEPS,) + env.action_space.shape
    actions = act_rng.uniform(-act_range, act_range, size=shape).astype(np.float32)
    steps = []
    for a in actions:
        o, r, term, trunc, info = env.step(a)
        steps.append(
            {
                "obs": plain(o),
                "reward": float(r),
                "terminated": bool(term),
                "truncated": bool(trunc),
                "success": bool(info["success"]),
            }
        )
    env.close()
    return {
        "id": env_id,
        "seed": seed,
        "setup": perturb,
        "max_episode_steps": env.spec.max_episode_steps,
        "obs_dim": int(env.observation_space.shape[0]),
        "act_dim": int(env.action_space.shape[0]),
        "set_state": {k: exact(v) for k, v in state.items()},
        "env_state": {k: plain(v) for k, v in env_state.items()},
        "initial_obs": plain(obs),
        "actions": [exact(a) for a in actions],
        "steps": steps,
    }


def rotation_vectors():
    rng = np.random.default_rng(7)
    out = []
    for _ in range(16):
        euler = rng.uniform(-3.0, 3.0, size=3)
        quat = rng.normal(size=4) * rng.uniform(0.5, 2.0)  # not normalized, as xquat need not be
        out.append(
            {
                "euler": plain(euler),
                "euler2quat": plain(rotations.euler2quat(euler)),
                "quat": plain(quat),
                "quat2euler": plain(rotations.quat2euler(quat)),
            }
        )
    return out


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: adroit_ref.py OUT.json")
    cases = []
    for t, (env_id, kwargs) in enumerate(TASKS):
        for c, (seed, perturb, act_range) in enumerate(CASES):
            cases.append(run_case(t, env_id, kwargs, c, seed, perturb, act_range))
    out = {
        "versions": {
            "gymnasium": gym.__version__,
            "gymnasium_robotics": gymnasium_robotics.__version__,
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
        },
        "rotations": rotation_vectors(),
        "cases": cases,
    }
    with open(sys.argv[1], "w") as f:
        json.dump(out, f, allow_nan=False)


if __name__ == "__main__":
    main()
