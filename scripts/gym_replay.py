"""The Gymnasium counterpart of `d3d replay`: same input file, same JSON-lines output, computed
by Python Gymnasium 1.4.0 / gymnasium-robotics 1.4.2 on MuJoCo 3.17.0. Used by the CLI parity
test and by anyone who wants to check d3d against Gymnasium on their own states:

    .deps/pyref/bin/python scripts/gym_replay.py --env Hopper-v4 --input state.json > gym.jsonl
    ./target/release/d3d replay --env Hopper-v4 --input state.json > d3d.jsonl

Input: {"qpos": [...], "qvel": [...], "actions": [[...], ...]} plus, for Adroit, the extra keys
of the env's set_env_state (door_body_pos, desired_orien, obj_pos/target_pos, board_pos).
The state is set after reset(seed=0) (locomotion: env.unwrapped.set_state; Adroit:
set_env_state), the actions are float32 and go through the wrapped env (TimeLimit), and stepping
goes on past termination. AdroitHandPen-v1 uses d3d's 100-step limit (the registered one is 200).
"""
import argparse
import json
import sys
import warnings

import gymnasium as gym
import numpy as np

warnings.filterwarnings("ignore")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", required=True)
    p.add_argument("--input", required=True)
    p.add_argument("--use-contact-forces", choices=["true", "false"])
    args = p.parse_args()
    with open(args.input) as f:
        data = json.load(f)
    kwargs = {}
    adroit = args.env.startswith("AdroitHand")
    if adroit:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        if args.env.startswith("AdroitHandPen"):
            kwargs["max_episode_steps"] = 100
    if args.use_contact_forces is not None:
        key = "include_cfrc_ext_in_observation" if args.env == "Ant-v5" else "use_contact_forces"
        kwargs[key] = args.use_contact_forces == "true"
    env = gym.make(args.env, **kwargs)
    env.reset(seed=0)
    u = env.unwrapped
    qpos = np.array(data.pop("qpos"), dtype=np.float64)
    qvel = np.array(data.pop("qvel"), dtype=np.float64)
    actions = data.pop("actions")
    if adroit:
        state = {"qpos": qpos, "qvel": qvel}
        state.update({k: np.array(v, dtype=np.float64) for k, v in data.items()})
        u.set_env_state(state)
    else:
        u.set_state(qpos, qvel)
    out = sys.stdout
    out.write(json.dumps({"obs": u._get_obs().tolist()}) + "\n")
    for a in actions:
        obs, r, term, trunc, info = env.step(np.array(a, dtype=np.float32))
        line = {"obs": np.asarray(obs).tolist(), "reward": float(r),
                "terminated": bool(term), "truncated": bool(trunc)}
        if "success" in info:
            line["success"] = bool(info["success"])
        out.write(json.dumps(line) + "\n")


if __name__ == "__main__":
    main()
