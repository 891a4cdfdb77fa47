"""CQL in plain PyTorch, structured as CORL's algorithms/offline/cql.py (ContinuousCQL with its
defaults: tanh-Gaussian actor with learned log-std multiplier and offset, twin critics and
targets, importance-sampled CQL(H) penalty, no Lagrange, automatic entropy tuning, no entropy
in the backup), the reference for crates/d3d-nn/src/cql.rs. Its random draws are inputs here
(the sampled actions are mean + std * eps through torch's TanhTransform with its cache, as
rsample computes them), so one update can be repeated exactly.

Usage (run with the test-only reference Python, .deps/pyref/bin/python, which has the full torch):
  torch_cql.py update --weights W.safetensors --inputs IN.safetensors --out OUT.safetensors
      [--gamma 0.99 --tau 0.005 --cql-alpha 10 --temp 1 --policy-lr 3e-5 --critic-lr 3e-4
       --no-importance-sample]
      W: d3d's stores (actor.pi.net.l*, actor.pi.log_std_*, critic.q*.net.l*, target.q*.net.l*,
      alpha.log_alpha); IN: obs, actions, rewards, next_obs, dones and the draws pi, next,
      random, current, next_n (CqlNoise). Writes the losses (`loss.*`), every gradient
      (`grad.<d3d name>`) and every variable after the update (`after.<d3d name>`).
  torch_cql.py bench [--obs 11] [--act 3] [--batch 256,64] [--iters 30]
      ms per update on random data, one thread and two.
  torch_cql.py train --dataset FILE.hdf5 [--steps 5000] [--batch 64] [--seed 0]
      CQL on a dataset with CORL's data handling, a JSON line of mean Q(s, a), losses and α
      every 1000 updates (to compare with a d3d run's metrics.jsonl).
"""
import argparse
import copy
import json
import math
import pathlib
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions import Normal, TanhTransform, TransformedDistribution

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from dd_unet_ref import read_safetensors, write_safetensors  # noqa: E402


def mlp(dims):
    layers = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    def __init__(self, obs, act, hidden):
        super().__init__()
        self.act = act
        self.base_network = mlp([obs, *hidden, 2 * act])
        self.log_std_multiplier = nn.Parameter(torch.tensor(1.0))
        self.log_std_offset = nn.Parameter(torch.tensor(-1.0))

    def forward(self, obs, eps):
        """(action, log-prob) for noise eps of the action's shape; obs is repeated like
        CORL's extend_and_repeat when eps has one more dim."""
        if eps.ndim == 3:
            obs = obs.unsqueeze(1).repeat_interleave(eps.shape[1], dim=1)
        mean, log_std = torch.split(self.base_network(obs), self.act, dim=-1)
        log_std = self.log_std_multiplier * log_std + self.log_std_offset
        std = torch.exp(torch.clamp(log_std, -20.0, 2.0))
        tanh = TanhTransform(cache_size=1)
        dist = TransformedDistribution(Normal(mean, std), [tanh])
        action = tanh(mean + std * eps)  # caches the pre-tanh value, as rsample does
        return action, torch.sum(dist.log_prob(action), dim=-1)


class QFunction(nn.Module):
    def __init__(self, obs, act, hidden):
        super().__init__()
        self.network = mlp([obs + act, *hidden, 1])

    def forward(self, obs, actions):
        if actions.ndim == 3 and obs.ndim == 2:
            n = actions.shape[1]
            obs = obs.unsqueeze(1).repeat_interleave(n, dim=1).reshape(-1, obs.shape[-1])
            q = self.network(torch.cat([obs, actions.reshape(-1, actions.shape[-1])], -1))
            return q.reshape(actions.shape[0], n)
        return torch.squeeze(self.network(torch.cat([obs, actions], -1)), dim=-1)


def linear_names(prefix, seq):
    """d3d name -> parameter of an nn.Sequential of Linear/ReLU (l<i> is the i-th Linear)."""
    out, i = {}, 0
    for m in seq:
        if isinstance(m, nn.Linear):
            out[f"{prefix}.l{i}.weight"] = m.weight
            out[f"{prefix}.l{i}.bias"] = m.bias
            i += 1
    return out


def corl_init(seq, orthogonal):
    """CORL's init_module_weights: hidden layers orthogonal (gain √2, zero bias) when
    `orthogonal`, else PyTorch's default; the last layer orthogonal (gain 1e-2) or
    Xavier-uniform (gain 1e-2), zero bias."""
    linears = [m for m in seq if isinstance(m, nn.Linear)]
    for m in linears[:-1] if orthogonal else []:
        nn.init.orthogonal_(m.weight, gain=math.sqrt(2))
        nn.init.constant_(m.bias, 0.0)
    last = linears[-1]
    (nn.init.orthogonal_ if orthogonal else nn.init.xavier_uniform_)(last.weight, gain=1e-2)
    nn.init.constant_(last.bias, 0.0)


class Cql:
    def __init__(self, obs, act, actor_hidden, critic_hidden, args):
        self.args = args
        self.actor = Actor(obs, act, actor_hidden)
        self.q1, self.q2 = QFunction(obs, act, critic_hidden), QFunction(obs, act, critic_hidden)
        corl_init(self.actor.base_network, False)
        corl_init(self.q1.network, True)
        corl_init(self.q2.network, True)
        self.t1, self.t2 = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = nn.Parameter(torch.tensor(0.0))
        self.target_entropy = -float(act)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), args.policy_lr)
        self.q1_opt = torch.optim.Adam(self.q1.parameters(), args.critic_lr)
        self.q2_opt = torch.optim.Adam(self.q2.parameters(), args.critic_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], args.policy_lr)

    def params(self):
        p = {}
        p.update(linear_names("actor.pi.net", self.actor.base_network))
        p["actor.pi.log_std_mult"] = self.actor.log_std_multiplier
        p["actor.pi.log_std_offset"] = self.actor.log_std_offset
        for store, nets in (("critic", (self.q1, self.q2)), ("target", (self.t1, self.t2))):
            for k, net in zip(("q1", "q2"), nets):
                p.update(linear_names(f"{store}.{k}.net", net.network))
        p["alpha.log_alpha"] = self.log_alpha
        return p

    def update(self, b):
        a = self.args
        obs, actions, rewards, next_obs, dones = b["obs"], b["actions"], b["rewards"], b["next_obs"], b["dones"]
        new_actions, log_pi = self.actor(obs, b["pi"])
        alpha_loss = -(self.log_alpha * (log_pi + self.target_entropy).detach()).mean()
        alpha = self.log_alpha.exp()
        q_new = torch.min(self.q1(obs, new_actions), self.q2(obs, new_actions))
        policy_loss = (alpha * log_pi - q_new).mean()

        q1_pred, q2_pred = self.q1(obs, actions), self.q2(obs, actions)
        next_actions, _ = self.actor(next_obs, b["next"])
        target_q = torch.min(self.t1(next_obs, next_actions), self.t2(next_obs, next_actions))
        td_target = (rewards + (1.0 - dones) * a.gamma * target_q.detach()).detach()
        qf1_loss, qf2_loss = F.mse_loss(q1_pred, td_target), F.mse_loss(q2_pred, td_target)

        rand = b["random"]
        cur_a, cur_lp = [t.detach() for t in self.actor(obs, b["current"])]
        nxt_a, nxt_lp = [t.detach() for t in self.actor(next_obs, b["next_n"])]
        act_dim = actions.shape[-1]

        def penalty(q, q_pred):
            q_rand, q_cur, q_nxt = q(obs, rand), q(obs, cur_a), q(obs, nxt_a)
            if a.importance_sample:
                density = math.log(0.5 ** act_dim)
                cat = torch.cat([q_rand - density, q_nxt - nxt_lp, q_cur - cur_lp], 1)
            else:
                cat = torch.cat([q_rand, q_pred.unsqueeze(1), q_nxt, q_cur], 1)
            ood = torch.logsumexp(cat / a.temp, dim=1) * a.temp
            return (ood - q_pred).mean() * a.cql_alpha

        cql1, cql2 = penalty(self.q1, q1_pred), penalty(self.q2, q2_pred)
        qf_loss = qf1_loss + qf2_loss + cql1 + cql2

        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        # the gradient the temperature stepped with: the policy loss below (not detached from
        # alpha, as in CORL) adds to it, and that part is cleared unused at the next update
        self.alpha_grad = self.log_alpha.grad.clone()
        self.actor_opt.zero_grad()
        policy_loss.backward()
        self.actor_opt.step()
        self.q1_opt.zero_grad()
        self.q2_opt.zero_grad()
        qf_loss.backward(retain_graph=True)
        self.q1_opt.step()
        self.q2_opt.step()
        with torch.no_grad():
            for t, s in ((self.t1, self.q1), (self.t2, self.q2)):
                for tp, sp in zip(t.parameters(), s.parameters()):
                    tp.copy_((1 - a.tau) * tp + a.tau * sp)
        return {
            "loss.policy": policy_loss, "loss.alpha": alpha_loss, "loss.q1": qf1_loss,
            "loss.q2": qf2_loss, "loss.cql1": cql1, "loss.cql2": cql2,
        }


def dims_of(w):
    """(obs, act, actor hidden, critic hidden) from d3d's weight names."""
    def widths(prefix):
        i, out = 0, []
        while f"{prefix}.l{i}.weight" in w:
            out.append(w[f"{prefix}.l{i}.weight"].shape[0])
            i += 1
        return out
    actor, critic = widths("actor.pi.net"), widths("critic.q1.net")
    obs = w["actor.pi.net.l0.weight"].shape[1]
    return obs, actor[-1] // 2, actor[:-1], critic[:-1]


def update(args):
    torch.set_num_threads(1)
    w = read_safetensors(args.weights)
    b = read_safetensors(args.inputs)
    obs, act, ah, ch = dims_of(w)
    cql = Cql(obs, act, ah, ch, args)
    params = cql.params()
    missing = set(params) ^ set(w)
    assert not missing, f"names differ: {sorted(missing)}"
    with torch.no_grad():
        for k, p in params.items():
            p.copy_(w[k].reshape(p.shape))
    losses = cql.update(b)
    out = {k: v.reshape(1) for k, v in losses.items()}
    for k, p in params.items():
        if not k.startswith("target.") and p.grad is not None:
            out[f"grad.{k}"] = p.grad.reshape(p.shape)
        out[f"after.{k}"] = p.detach()
    out["grad.alpha.log_alpha"] = cql.alpha_grad
    write_safetensors(args.out, out)


def bench(args):
    res = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for batch in [int(x) for x in args.batch.split(",")]:
            cql = Cql(args.obs, args.act, [256] * 3, [256] * 3, args)
            n = 10
            b = {
                "obs": torch.randn(batch, args.obs), "actions": torch.rand(batch, args.act) * 2 - 1,
                "rewards": torch.randn(batch), "next_obs": torch.randn(batch, args.obs),
                "dones": torch.zeros(batch),
            }

            def step():
                b.update({
                    "pi": torch.randn(batch, args.act), "next": torch.randn(batch, args.act),
                    "random": torch.rand(batch, n, args.act) * 2 - 1,
                    "current": torch.randn(batch, n, args.act), "next_n": torch.randn(batch, n, args.act),
                })
                cql.update(b)

            for _ in range(5):
                step()
            t0 = time.perf_counter()
            for _ in range(args.iters):
                step()
            ms = (time.perf_counter() - t0) / args.iters * 1e3
            res.append({"threads": threads, "batch": batch, "update_ms": ms})
    print(json.dumps({"torch": torch.__version__, "obs": args.obs, "act": args.act, "results": res}))


def train(args):
    """CQL on a D4RL-layout HDF5 file with CORL's data handling (qlearning_dataset pairs,
    states normalized by mean and std + 1e-3), printing the mean Q(s, a) of the data and the
    losses every 1000 updates: the trajectory d3d's metrics.jsonl logs, for comparison."""
    import h5py
    import numpy as np
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    f = h5py.File(args.dataset, "r")
    obs, act = f["observations"][:], f["actions"][:]
    rew, term, tout = f["rewards"][:], f["terminals"][:], f["timeouts"][:]
    keep = np.array([i for i in range(len(rew) - 1) if term[i] or not tout[i]])
    s, a, r, s2, d = obs[keep], act[keep], rew[keep], obs[keep + 1], term[keep].astype(np.float32)
    mean, std = s.mean(0), s.std(0) + 1e-3
    t = lambda x: torch.tensor(x, dtype=torch.float32)
    s, s2, a, r, d = t((s - mean) / std), t((s2 - mean) / std), t(a), t(r), t(d)
    cql = Cql(s.shape[1], a.shape[1], [256] * 3, [256] * 3, args)
    n, A, B = 10, a.shape[1], args.batch
    for step in range(1, args.steps + 1):
        idx = torch.randint(0, len(r), (B,))
        b = {"obs": s[idx], "actions": a[idx], "rewards": r[idx], "next_obs": s2[idx], "dones": d[idx],
             "pi": torch.randn(B, A), "next": torch.randn(B, A), "random": torch.rand(B, n, A) * 2 - 1,
             "current": torch.randn(B, n, A), "next_n": torch.randn(B, n, A)}
        losses = cql.update(b)
        if step % 1000 == 0:
            with torch.no_grad():
                q = cql.q1(b["obs"], b["actions"]).mean().item()
            print(json.dumps({"step": step, "q/data": q, "loss/q": 0.5 * (losses["loss.q1"] + losses["loss.q2"]).item(),
                              "loss/cql": 0.5 * (losses["loss.cql1"] + losses["loss.cql2"]).item(),
                              "alpha": cql.log_alpha.exp().item()}), flush=True)


def main():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("update", "bench", "train"):
        s = sub.add_parser(name)
        s.add_argument("--gamma", type=float, default=0.99)
        s.add_argument("--tau", type=float, default=5e-3)
        s.add_argument("--cql-alpha", type=float, default=10.0)
        s.add_argument("--temp", type=float, default=1.0)
        s.add_argument("--policy-lr", type=float, default=3e-5)
        s.add_argument("--critic-lr", type=float, default=3e-4)
        s.add_argument("--no-importance-sample", dest="importance_sample", action="store_false")
        if name == "update":
            s.add_argument("--weights", required=True)
            s.add_argument("--inputs", required=True)
            s.add_argument("--out", required=True)
        elif name == "train":
            s.add_argument("--dataset", required=True)
            s.add_argument("--steps", type=int, default=5000)
            s.add_argument("--batch", type=int, default=64)
            s.add_argument("--seed", type=int, default=0)
        else:
            s.add_argument("--obs", type=int, default=11)
            s.add_argument("--act", type=int, default=3)
            s.add_argument("--batch", default="256,64")
            s.add_argument("--iters", type=int, default=30)
    args = p.parse_args()
    {"update": update, "bench": bench, "train": train}[args.cmd](args)


if __name__ == "__main__":
    main()
