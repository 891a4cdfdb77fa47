"""Reference files for d3d-data's tests, made by the reference Python packages (h5py, minari).

D4RL layout and Minari layout: ../shared/design/reference-facts.md, "Datasets". Run by the
Rust tests through the interpreter at $D3D_PYREF (default /work/main/.deps/pyref/bin/python):

    python make_refs.py d4rl OUT.hdf5           # h5py file in D4RL layout, bool flags, metadata
    python make_refs.py d4rl-u8 OUT.hdf5        # same data; u8 terminals, f32 timeouts, [N,1] rewards
    python make_refs.py minari DIR              # minari dataset of Hopper-v5 episodes under DIR
    python make_refs.py minari-dict DIR         # minari dataset with a Dict observation space
    python make_refs.py check IN.hdf5           # h5py reads a D4RL file (written by d3d)

Each command prints one JSON object on stdout: what the Rust side must find in the file.
Everything is seeded; no network is used (MINARI_DATASETS_PATH points into DIR).
"""

import json
import os
import sys

import numpy as np


def d4rl_arrays():
    """N = 13 transitions, obs 4, act 2; episodes end at 4 (terminal), 9 (timeout), and
    10..13 is unfinished (kept as a truncated last episode)."""
    n, obs_dim, act_dim = 13, 4, 2
    obs = (np.arange(n * obs_dim, dtype=np.float32).reshape(n, obs_dim) / 8.0).astype(np.float32)
    next_obs = obs + np.float32(0.5)
    act = (np.arange(n * act_dim, dtype=np.float32).reshape(n, act_dim) / -4.0).astype(np.float32)
    rew = (np.arange(n, dtype=np.float32) * 0.25 - 1.0).astype(np.float32)
    term = np.zeros(n, dtype=bool)
    term[4] = True
    tout = np.zeros(n, dtype=bool)
    tout[9] = True
    qpos = np.linspace(-1.0, 1.0, n * 3).reshape(n, 3)  # float64, as D4RL's infos/qpos
    return obs, next_obs, act, rew, term, tout, qpos


def d4rl_expected(obs, act, rew, term, tout):
    ends = np.flatnonzero(term | tout)
    bounds = [0] + [int(e) + 1 for e in ends]
    if bounds[-1] < len(rew):
        bounds.append(len(rew))
    rets = [float(np.sum(rew[a:b], dtype=np.float64)) for a, b in zip(bounds[:-1], bounds[1:])]
    return {
        "transitions": int(len(rew)),
        "episodes": len(rets),
        "obs_dim": int(obs.shape[1]),
        "act_dim": int(act.shape[1]),
        "return_mean": float(np.mean(rets)),
        "return_std": float(np.std(rets)),
        "return_min": float(np.min(rets)),
        "return_max": float(np.max(rets)),
        "obs_sum": float(obs.astype(np.float64).sum()),
        "act_sum": float(act.astype(np.float64).sum()),
        "terminal_rows": [int(i) for i in np.flatnonzero(term)],
        "timeout_rows": [int(i) for i in np.flatnonzero(tout)],
    }


def make_d4rl(path, variant):
    import h5py

    obs, next_obs, act, rew, term, tout, qpos = d4rl_arrays()
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["next_observations"] = next_obs
        f["actions"] = act
        if variant == "u8":
            f["rewards"] = rew.reshape(-1, 1)
            f["terminals"] = term.astype(np.uint8)
            f["timeouts"] = tout.astype(np.float32)
        else:
            f["rewards"] = rew
            f["terminals"] = term  # h5py stores numpy bool as an enum {FALSE, TRUE}
            f["timeouts"] = tout
        f["infos/qpos"] = qpos
        f["infos/action_log_probs"] = rew * np.float32(2.0)
        f["infos/goal/reached"] = term.copy()
        f["infos/label"] = np.array([b"x"] * len(rew))  # strings: not kept by d3d
        # D4RL's metadata: scalar datasets, non-scalar ones (policy weights) and attributes.
        f["metadata/algorithm"] = np.bytes_("SAC")  # fixed-length ASCII, as D4RL's files
        f["metadata/iteration"] = np.int64(1000000)
        f["metadata/policy/nonlinearity"] = "relu"  # variable-length UTF-8
        f["metadata/policy/fc0/weight"] = np.ones((3, 2), dtype=np.float32)
        f["metadata"].attrs["env_id"] = "Hopper-v4"
        f["metadata"].attrs["deterministic"] = np.bool_(False)
        f["metadata"].attrs["discount"] = 0.99
        f.attrs["source"] = "make_refs.py"
    out = d4rl_expected(obs, act, rew, term, tout)
    out["qpos_sum"] = float(qpos.sum())
    out["metadata"] = {
        "algorithm": "SAC",
        "iteration": 1000000,
        "policy/nonlinearity": "relu",
        "env_id": "Hopper-v4",
        "deterministic": False,
        "discount": 0.99,
        "source": "make_refs.py",
    }
    return out


def hopper_buffers(n_episodes, max_steps, dict_obs=False):
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    env = gym.make("Hopper-v5", max_episode_steps=max_steps)
    env.action_space.seed(0)
    buffers, returns, lengths = [], [], []
    for ep in range(n_episodes):
        o, _ = env.reset(seed=ep)
        obs, acts, rews, terms, truncs = [o], [], [], [], []
        while True:
            a = env.action_space.sample() * (2.0 if ep % 2 else 0.2)
            o, r, te, tr, _ = env.step(a)
            obs.append(o)
            acts.append(a)
            rews.append(r)
            terms.append(te)
            truncs.append(tr)
            if te or tr:
                break
        obs_field = obs
        if dict_obs:
            obs_field = {"pos": [x[:5] for x in obs], "vel": [x[5:] for x in obs]}
        infos = {"step": np.arange(len(obs), dtype=np.int64), "x": np.linspace(0, 1, len(obs))}
        buffers.append(
            EpisodeBuffer(
                id=ep, seed=ep, observations=obs_field, actions=acts, rewards=rews,
                terminations=terms, truncations=truncs, infos=infos,
            )
        )
        # d3d keeps rewards as float32: sum the float32 rewards in float64.
        returns.append(float(np.sum(np.asarray(rews, dtype=np.float32), dtype=np.float64)))
        lengths.append(len(rews))
    return env, buffers, returns, lengths


def make_minari(root, dict_obs):
    root = os.path.abspath(root)
    os.environ["MINARI_DATASETS_PATH"] = root
    import warnings

    warnings.filterwarnings("ignore")
    import gymnasium as gym
    import minari

    env, buffers, returns, lengths = hopper_buffers(5, 15, dict_obs)
    dataset_id = "d3dtest/hopper/dict-v0" if dict_obs else "d3dtest/hopper/random-v0"
    kwargs = {}
    if dict_obs:
        box = env.observation_space
        kwargs = dict(
            observation_space=gym.spaces.Dict(
                {
                    "pos": gym.spaces.Box(box.low[:5], box.high[:5], dtype=box.dtype),
                    "vel": gym.spaces.Box(box.low[5:], box.high[5:], dtype=box.dtype),
                }
            ),
            action_space=env.action_space,
        )
    ds = minari.create_dataset_from_buffers(
        dataset_id, buffers, env=env, algorithm_name="random", data_format="hdf5", **kwargs
    )
    terms = sum(int(b.terminations[-1]) for b in buffers)
    return {
        "path": os.path.join(root, *dataset_id.split("/")),
        "episodes": int(ds.total_episodes),
        "transitions": int(ds.total_steps),
        "obs_dim": 11,
        "act_dim": 3,
        "lengths": lengths,
        "terminated_episodes": terms,
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "return_min": float(np.min(returns)),
        "return_max": float(np.max(returns)),
        "env_id": "Hopper-v5",
        "dataset_id": dataset_id,
    }


def check(path):
    """What h5py (and so D4RL's get_dataset) sees in a file d3d wrote."""
    import h5py

    out = {"datasets": {}}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            out["datasets"][name] = {"dtype": str(obj.dtype), "shape": list(obj.shape)}

    with h5py.File(path, "r") as f:
        f.visititems(visit)
        out["obs_sum"] = float(f["observations"][:].astype(np.float64).sum())
        out["terminal_rows"] = [int(i) for i in np.flatnonzero(f["terminals"][:])]
        out["timeout_rows"] = [int(i) for i in np.flatnonzero(f["timeouts"][:])]
        alg = f["metadata/algorithm"][()]
        out["algorithm"] = alg.decode() if isinstance(alg, bytes) else str(alg)
    return out


def main():
    cmd, arg = sys.argv[1], sys.argv[2]
    if cmd == "d4rl":
        out = make_d4rl(arg, "bool")
    elif cmd == "d4rl-u8":
        out = make_d4rl(arg, "u8")
    elif cmd == "minari":
        out = make_minari(arg, dict_obs=False)
    elif cmd == "minari-dict":
        out = make_minari(arg, dict_obs=True)
    elif cmd == "check":
        out = check(arg)
    else:
        raise SystemExit(f"unknown command {cmd}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
