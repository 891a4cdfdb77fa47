"""Replays a DelayEnv trace (crates/d3d-core/tests/delay_reference.rs) through rmst/rlrd's own
`RandomDelayWrapper` (`rlrd/wrappers_rd.py`, from a checkout of the reference; its `gym`
import is stubbed here, it needs only `gym.Wrapper` and two space classes) fed the same delay
draws and actions, on the same counter env (observation: step count and the action applied;
reward: the step count), and checks every augmented state and reward against the trace.

Usage (the test runs it): rlrd_wrapper_check.py --reference PATH/wrappers_rd.py --trace T.json
Prints one JSON line: the steps compared and the first mismatch, if any; exit 1 on a mismatch.
"""
import argparse
import importlib.util
import json
import sys
import types
from collections import deque

import numpy as np


def stub_gym():
    gym = types.ModuleType("gym")
    spaces = types.ModuleType("gym.spaces")

    class Wrapper:
        def __init__(self, env):
            self.env = env
            self.action_space = env.action_space
            self.observation_space = env.observation_space

        def reset(self, **kw):
            return self.env.reset(**kw)

    class Tuple(tuple):
        def __new__(cls, parts):
            return super().__new__(cls, parts)

    class Discrete:
        def __init__(self, n):
            self.n = n

    gym.Wrapper, spaces.Tuple, spaces.Discrete, gym.spaces = Wrapper, Tuple, Discrete, spaces
    sys.modules["gym"], sys.modules["gym.spaces"] = gym, spaces


class Counter:
    """The trace's env: observation (t, action applied), reward t, never done."""
    action_space = "Box(1)"
    observation_space = "Box(2)"

    def reset(self, **kw):
        self.t = 0
        return np.array([0.0, 0.0])

    def step(self, a):
        self.t += 1
        return np.array([float(self.t), float(a[0])]), float(self.t), False, {}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reference", required=True)
    ap.add_argument("--trace", required=True)
    args = ap.parse_args()
    tr = json.load(open(args.trace))
    stub_gym()
    spec = importlib.util.spec_from_file_location("wrappers_rd", args.reference)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    draws = deque(tr["draws"])
    mod.sample = lambda population, k: [draws.popleft()]
    w = mod.RandomDelayWrapper(Counter(), obs_delay_range=range(0, tr["sup_obs"]),
                               act_delay_range=range(0, tr["sup_act"]),
                               initial_action=np.zeros(1, dtype=np.float32))

    def same(ref, ours, what, step):
        (m, buf, alpha, kappa, beta), r = ref
        got = {"obs": [float(x) for x in m], "actions": [[float(x) for x in a] for a in buf],
               "alpha": int(alpha), "kappa": int(kappa), "beta": int(beta)}
        if r is not None:
            got["reward"] = float(r)
        for key, v in got.items():
            want = ours[key]
            if key in ("obs", "actions", "reward"):
                ok = np.allclose(np.array(v, dtype=float), np.array(want, dtype=float), atol=1e-6)
            else:
                ok = v == want
            if not ok:
                return {"step": step, "what": what, "key": key, "reference": v, "d3d": want}
        return None

    bad = same((w.reset(), None), tr["reset"], "reset", 0)
    n = 0
    for i, (a, st) in enumerate(zip(tr["actions"], tr["states"])):
        if bad:
            break
        aug, r, _, _ = w.step(np.array(a, dtype=np.float32))
        bad = same((aug, r), st, "step", i + 1)
        n += 1
    print(json.dumps({"steps": n, "draws_left": len(draws), "mismatch": bad}))
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
