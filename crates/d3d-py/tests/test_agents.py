"""Agents and evaluation from Python: `d3d.evaluate` equals `d3d eval` bit for bit for a shipped
policy and a run of every offline algorithm; `Agent.reset/act` in a plain loop over the
Gymnasium env gives the evaluator's returns; a Python callable (a PyTorch module among them)
runs under the same protocol and seeds as a plain loop; one libtorch in the process whichever is
imported first; errors are Python exceptions."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

import d3d
from conftest import ALGOS, cli, python_child, read_json

RATES = [0.0, 0.5]


def cli_report(tmp_path, *agent_args):
    out = tmp_path / "cli.json"
    cli("eval", *agent_args, "--drop-rates", ",".join(map(str, RATES)), "--episodes", "2",
        "--seed", "3", "--threads", "1", "--json", str(out))
    return read_json(out)


def same_numbers(ours, theirs):
    for key in ["env", "algo", "seed", "episodes", "drop_model", "mkl_cbwr"]:
        assert ours[key] == theirs[key], key
    assert ours["results"] == theirs["results"]


def test_a_shipped_policy_evaluates_as_the_cli(tmp_path):
    agent = d3d.load_agent("expert", env="Hopper-v4")
    assert (agent.algo, agent.obs_dim, agent.act_dim) == ("td3", 11, 3)
    ours = d3d.evaluate(agent, drop_rates=RATES, episodes=2, seed=3, threads=1, progress=False)
    same_numbers(ours, cli_report(tmp_path, "--policy", "expert", "--env", "Hopper-v4"))


@pytest.mark.parametrize("algo", list(ALGOS))
def test_every_algorithms_run_evaluates_as_the_cli(tmp_path, runs, algo):
    agent = d3d.load_agent(runs[algo])
    assert agent.algo == algo and agent.env == "Hopper-v4"
    ours = d3d.evaluate(agent, drop_rates=RATES, episodes=2, seed=3, threads=1, progress=False)
    same_numbers(ours, cli_report(tmp_path, "--run", str(runs[algo])))
    if algo == "d3d":
        assert agent.estimations == ["iterative", "direct", "hold"]
        assert {r["estimation"] for r in ours["results"]} == set(agent.estimations)


def loop_returns(act, rate, seed, episodes, hold_last=False):
    """Plain per-episode loop over the Gymnasium-native env with `act(obs, dropped, reward)`."""
    env = gym.make("d3d/Hopper-v4", drop_rate=rate, drop_seed=seed)
    out = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        last, dropped, reward, total = obs, False, 0.0, 0.0
        while True:
            seen = last if (dropped and hold_last) else obs
            obs, reward, term, trunc, info = env.step(act(seen, dropped, reward, i))
            dropped = info["dropped"]
            if not dropped:
                last = obs
            if term or trunc:
                out.append(info["true_return"])
                break
    return out


def report_returns(report, rate):
    (s,) = [r for r in report["results"] if r["drop_rate"] == rate]
    return [e["true_return"] for e in s["episodes"]]


def test_agent_act_in_a_plain_loop_gives_the_evaluators_returns(runs):
    """Two episodes batched, as the evaluator runs them (a network's numbers depend on the
    batch); DT reads the delivered rewards, so this also checks eq. (2) reaches it."""
    agent = d3d.load_agent(runs["dt"])
    report = d3d.evaluate(agent, drop_rates=[0.5], episodes=2, seed=3, threads=1, progress=False)
    envs = [gym.make("d3d/Hopper-v4", drop_rate=0.5, drop_seed=3) for _ in range(2)]
    obs = np.stack([e.reset(seed=3 + i)[0] for i, e in enumerate(envs)])
    agent.reset(2, seeds=[3, 4])
    dropped, active = np.zeros(2, bool), np.ones(2, bool)
    rewards, returns = np.zeros(2), [None, None]
    while active.any():
        actions = agent.act(obs, dropped, rewards, active)
        for i, e in enumerate(envs):
            if not active[i]:
                rewards[i] = 0.0
                continue
            obs[i], rewards[i], term, trunc, info = e.step(actions[i])
            dropped[i] = info["dropped"]
            if term or trunc:
                active[i] = False
                returns[i] = info["true_return"]
    assert returns == report_returns(report, 0.5)


class Linear:
    """A deterministic policy computed row by row, so a batch gives each row's own numbers."""

    def __init__(self, seed=0):
        self.w = np.random.default_rng(seed).normal(scale=0.3, size=(11, 3))
        self.resets = []

    def reset(self, n):
        self.resets.append(n)

    def __call__(self, obs, dropped):
        assert obs.dtype == np.float64 and dropped.dtype == bool
        return np.stack([np.tanh(row @ self.w) for row in obs])


@pytest.mark.parametrize("hold_last", [False, True])
def test_a_callable_runs_as_a_plain_loop_would(hold_last):
    policy = Linear()
    report = d3d.evaluate(policy, "Hopper-v4", drop_rates=[0.0, 0.6], episodes=3, seed=5,
                          hold_last=hold_last, progress=False)
    assert report["algo"] == "python" and policy.resets == [3, 3]
    for rate in [0.0, 0.6]:
        ours = loop_returns(lambda o, d, r, i: policy(o[None], np.array([d]))[0], rate, 5, 3,
                            hold_last=hold_last)
        assert ours == report_returns(report, rate)


def test_a_pytorch_policy_trains_on_a_dataset_and_evaluates(hopper_data):
    data = d3d.load_dataset(hopper_data)
    obs = torch.from_numpy(data["observations"])
    act = torch.from_numpy(data["actions"])
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(11, 64), torch.nn.Tanh(), torch.nn.Linear(64, 3))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(20):
        loss = torch.nn.functional.mse_loss(net(obs), act)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]

    def policy(o, dropped):
        with torch.no_grad():
            return torch.tanh(net(torch.from_numpy(o).float())).numpy()

    report = d3d.evaluate(policy, "Hopper-v4", drop_rates=[0.0, 0.8], episodes=2,
                          progress=False)
    assert [r["drop_rate"] for r in report["results"]] == [0.0, 0.8]
    assert all(np.isfinite(r["return_mean"]) for r in report["results"])


@pytest.mark.parametrize("first", ["torch", "d3d"])
def test_one_libtorch_whichever_is_imported_first(first):
    second = "d3d" if first == "torch" else "torch"
    code = textwrap.dedent(f"""
        import {first}, {second}
        import numpy as np
        libs = {{line.split()[-1] for line in open("/proc/self/maps")
                 if "libtorch_cpu.so" in line or "libmujoco" in line}}
        torch_libs = [l for l in libs if "libtorch_cpu" in l]
        assert len(torch_libs) == 1, libs
        assert torch_libs[0].startswith(torch.__path__[0]), (torch_libs, torch.__path__)
        assert len([l for l in libs if "libmujoco" in l]) == 1, libs
        net = torch.nn.Linear(11, 3)
        pol = lambda o, d: net(torch.from_numpy(o).float()).detach().numpy()
        r = d3d.evaluate(pol, "Hopper-v4", drop_rates=[0.3], episodes=1, progress=False)
        print(r["results"][0]["episodes"][0]["steps"])
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip()) > 0


def test_errors_are_python_exceptions_with_one_line(runs, tmp_path):
    with pytest.raises(FileNotFoundError, match="policy .*missing.safetensors"):
        d3d.load_agent(tmp_path / "missing.safetensors", env="Hopper-v4")
    with pytest.raises(ValueError, match="no shipped expert policy for AdroitHandPen-v2"):
        d3d.load_agent("expert", env="AdroitHandPen-v2")
    with pytest.raises(ValueError, match="estimation: DT runs only hold"):
        d3d.load_agent(runs["dt"], estimation="iterative")
    with pytest.raises(ValueError, match="made for Hopper-v4 .*, not Walker2d-v4"):
        d3d.load_agent(runs["bc"], env="Walker2d-v4")
    with pytest.raises(ValueError, match="sampler:"):
        d3d.load_agent(runs["d3d"], sampler="euler:3")
    with pytest.raises(ValueError, match="--history: .*history 0 must lie in 1..="):
        d3d.load_agent(runs["d3d"], history=0)
    with pytest.raises(ValueError, match="--history: D3D's"):
        d3d.load_agent(runs["dt"], history=1)
    with pytest.raises(ValueError, match="drop_rate"):
        d3d.evaluate(Linear(), "Hopper-v4", drop_rates=[1.0], progress=False)
    with pytest.raises(ValueError, match="env: a callable policy needs env"):
        d3d.evaluate(Linear(), progress=False)
    with pytest.raises(TypeError, match="expected a d3d.Agent or a callable"):
        d3d.evaluate(42, "Hopper-v4", progress=False)
    with pytest.raises(ValueError, match=r"actions of shape \[2, 2\], expected \[2, 3\]"):
        d3d.evaluate(lambda o, d: np.zeros((len(o), 2)), "Hopper-v4", episodes=2,
                     progress=False)

    class Boom(Exception):
        pass

    def boom(o, d):
        raise Boom("inside the policy")

    with pytest.raises(Boom, match="inside the policy"):
        d3d.evaluate(boom, "Hopper-v4", progress=False)

    agent = d3d.load_agent(runs["dt"])
    with pytest.raises(ValueError, match="call reset"):
        agent.act(np.zeros((1, 11)))
    agent.reset(2)
    with pytest.raises(ValueError, match=r"observations: shape \[1, 11\], expected \[2, 11\]"):
        agent.act(np.zeros((1, 11)))
    agent.act(np.zeros((2, 11)), rewards=np.zeros(2))
    with pytest.raises(ValueError, match="rewards: DT conditions on the return to go"):
        agent.act(np.zeros((2, 11)))


@pytest.mark.parametrize("call", [
    'd3d.evaluate(d3d.load_agent("expert", env="Hopper-v4"), episodes=500, progress=False)',
    'd3d.collect("Hopper-v4", out, transitions=5_000_000, envs=4, progress=False)',
])
def test_ctrl_c_stops_a_long_call_and_python_threads_run_meanwhile(tmp_path, call):
    """SIGINT two seconds into the call: it raises KeyboardInterrupt at once (collect writes
    nothing) instead of running to its end; a Python thread kept running meanwhile (the GIL is
    released)."""
    out = tmp_path / "never.hdf5"
    code = textwrap.dedent(f"""
        import threading, time
        import d3d
        out = {str(out)!r}
        ticks = [0]
        def tick():
            while True:
                ticks[0] += 1
                time.sleep(0.01)
        threading.Thread(target=tick, daemon=True).start()
        print("ready", flush=True)
        t0 = time.time()
        try:
            {call}
            print("finished")
        except KeyboardInterrupt:
            print("interrupted", round(time.time() - t0, 1), ticks[0], flush=True)
    """)
    proc = python_child(code)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    try:
        stdout, stderr = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the call did not stop within 30 s of SIGINT")
    assert proc.returncode == 0, stderr
    word, seconds, ticks = stdout.split()
    assert word == "interrupted", stdout
    assert float(seconds) < 10.0, stdout
    assert int(ticks) > 20, f"the ticking thread stalled: {stdout}"
    assert not out.exists()
