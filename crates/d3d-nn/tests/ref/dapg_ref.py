"""The DAPG policies' mean action, computed with NumPy from the JSON exports in
policies/adroit-dapg/ by their documented forward pass (mjrl's FCNetwork), on observations drawn
here: the reference `tests/dapg.rs` compares d3d's policy with. Writes JSON to argv[1]."""

import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[4]


def mean_action(p, obs):
    x = (obs - np.array(p["in_shift"]["data"])) / (np.array(p["in_scale"]["data"]) + 1e-8)
    layers = p["layers"]
    for i, layer in enumerate(layers):
        w = np.array(layer["weight"]["data"]).reshape(layer["weight"]["shape"])
        x = w @ x + np.array(layer["bias"]["data"])
        if i + 1 < len(layers):
            x = np.tanh(x)
    return x * np.array(p["out_scale"]["data"]) + np.array(p["out_shift"]["data"])


def main():
    rng = np.random.default_rng(0)
    cases = []
    for task in ["door", "pen", "relocate", "hammer"]:
        p = json.loads((ROOT / "policies/adroit-dapg" / f"{task}.json").read_text())
        shift = np.array(p["in_shift"]["data"])
        scale = np.array(p["in_scale"]["data"])
        for _ in range(5):
            obs = shift + scale * rng.standard_normal(p["obs_dim"])
            cases.append(
                {"task": task, "obs": obs.tolist(), "mean": mean_action(p, obs).tolist()}
            )
    pathlib.Path(sys.argv[1]).write_text(json.dumps({"numpy": np.__version__, "cases": cases}))


if __name__ == "__main__":
    main()
