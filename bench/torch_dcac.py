"""DC/AC in plain PyTorch, structured as rmst/rlrd's `rlrd/dcac.py` (`Agent.train`) with its
models (`dcac_models.Mlp`: one Linear over [obs, action buffer, one-hot obs delay, one-hot
action delay], ReLU, Linear, ReLU, then a TanhNormal head or a value), the reference for
crates/d3d-nn/src/rlrd.rs. The policy's reparameterized draws are inputs here (rsample's z =
mean + std * eps), so one update can be repeated exactly.

Usage (run with the test-only reference Python, .deps/pyref/bin/python, which has torch):
  torch_dcac.py update --weights W.safetensors --inputs IN.safetensors --out OUT.safetensors
      [--lr 3e-4 --gamma 0.99 --tau 0.005 --reward-scale 5 --entropy-scale 1 --loss-alpha 0.2]
      W: d3d's stores (model.actor.{l0,l1,mean,log_std}, model.critic{0,1}.l{0,1,2},
      target.critic{0,1}.l{0,1,2}); IN: obs [K+1,B,O], actions [K+1,B,K,A] (newest first),
      alpha, kappa, beta [K+1,B] (as floats), rewards [K,B], terminals [B], eps [K,B,A].
      Writes the losses (`loss.critic`, `loss.actor`), every gradient (`grad.<d3d name>`) and
      every variable after the update (`after.<d3d name>`).
  torch_dcac.py bench [--obs 11] [--act 3] [--buffer 1,8] [--batch 128] [--iters 30]
      ms per update on random sub-trajectories (the reference's 2 x 256 nets), one thread and
      two, as `d3d bench rlrd` times ours.
"""
import argparse
import json
import pathlib
import sys
import time

import torch
import torch.nn as nn
from torch.nn.functional import mse_loss

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from dd_unet_ref import read_safetensors, write_safetensors  # noqa: E402


class Delayed(nn.Module):
    """DelayedMlpModule: the augmented state's parts concatenated, one Linear."""

    def __init__(self, obs, act, k, hidden):
        super().__init__()
        self.k = k
        self.lin = nn.Linear(obs + (act + 2) * k, hidden)

    def forward(self, x):
        obs, buf, od, ad = x
        b = obs.shape[0]
        inp = torch.cat((obs, torch.cat(buf, dim=1)), dim=1)
        oh = torch.zeros(b, self.k).scatter_(1, od.unsqueeze(1).long(), 1.0)
        ah = torch.zeros(b, self.k).scatter_(1, ad.unsqueeze(1).long(), 1.0)
        return self.lin(torch.cat((inp, oh, ah), dim=1))


class Value(nn.Sequential):
    def __init__(self, obs, act, k, hidden):
        super().__init__(Delayed(obs, act, k, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                         nn.ReLU(), nn.Linear(hidden, 1))


class Actor(nn.Module):
    def __init__(self, obs, act, k, hidden):
        super().__init__()
        self.trunk = nn.Sequential(Delayed(obs, act, k, hidden), nn.ReLU(),
                                   nn.Linear(hidden, hidden), nn.ReLU())
        self.lin_mean = nn.Linear(hidden, act)
        self.lin_std = nn.Linear(hidden, act)

    def forward(self, x, eps):
        """rsample with the given eps, and Independent(TanhNormal).log_prob of it (its
        pre-tanh value kept, as rsample's output carries it)."""
        h = self.trunk(x)
        mean = self.lin_mean(h)
        std = torch.exp(torch.clamp(self.lin_std(h), -20, 2))
        z = mean + std * eps
        a = torch.tanh(z)
        normal = torch.distributions.Normal(mean, std)
        lp = (normal.log_prob(z) - torch.log(1 - a * a + 1e-6)).sum(-1)
        return a, lp


class Model(nn.Module):
    def __init__(self, obs, act, k, hidden):
        super().__init__()
        self.critics = nn.ModuleList(Value(obs, act, k, hidden) for _ in range(2))
        self.actor = Actor(obs, act, k, hidden)


def names(model, store):
    """Our variable name of each reference parameter."""
    out = {}
    for c in range(2):
        for i, j in enumerate([0, 2, 4]):
            layer = model.critics[c][j]
            lin = layer.lin if j == 0 else layer
            out[f"{store}.critic{c}.l{i}.weight"] = lin.weight
            out[f"{store}.critic{c}.l{i}.bias"] = lin.bias
    if store == "model":
        a = model.actor
        for key, lin in [("l0", a.trunk[0].lin), ("l1", a.trunk[2]), ("mean", a.lin_mean),
                         ("log_std", a.lin_std)]:
            out[f"model.actor.{key}.weight"] = lin.weight
            out[f"model.actor.{key}.bias"] = lin.bias
    return out


def update(args):
    w = read_safetensors(args.weights)
    inp = read_safetensors(args.inputs)
    obs, acts = inp["obs"], inp["actions"]
    k1, b, o = obs.shape
    k, a_dim = k1 - 1, acts.shape[3]
    hidden = w["model.actor.l0.weight"].shape[0]
    model, target = Model(o, a_dim, k, hidden), Model(o, a_dim, k, hidden)
    ours, theirs = names(model, "model"), names(target, "target")
    with torch.no_grad():
        for n, p in {**ours, **theirs}.items():
            p.copy_(w[n])
    for p in target.parameters():
        p.requires_grad = False
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    out = train_step(model, target, opt, inp, args)
    for n, p in {**ours, **names(target, "target")}.items():
        out[f"after.{n}"] = p.detach().clone()
    write_safetensors(args.out, out)


def train_step(model, target, opt, inp, args):
    """One `Agent.train`: the losses, one Adam step, the Polyak step of the target critics;
    returns the losses and the gradients by d3d name."""
    obs, acts = inp["obs"], inp["actions"]
    k1, b, o = obs.shape
    k, a_dim = k1 - 1, acts.shape[3]
    hidden = model.actor.lin_mean.in_features
    ours = names(model, "model")
    od, ad, beta = (inp[n].long() for n in ("alpha", "kappa", "beta"))
    rew, terminals, eps = inp["rewards"], inp["terminals"], inp["eps"]
    # the sampled trajectory as the reference's memory gives it: tuples of batched parts
    traj = [(obs[i], tuple(acts[i, :, j] for j in range(k)), od[i], ad[i], beta[i])
            for i in range(k1)]

    values = [c(traj[0][:4]).squeeze() for c in model.critics]
    ones = torch.ones(b, dtype=torch.long)
    nstep_len = ones * (k - 1)
    for i in reversed(range(k)):
        tot = traj[i + 1][2] + traj[i + 1][4]
        nstep_len = torch.where(tot <= i, ones * (i - 1), nstep_len)
    nmax = int(nstep_len.max())
    onehot = torch.zeros(b, nmax + 1).scatter_(1, nstep_len.unsqueeze(1), 1.0)

    new_actions = [None] * k
    log_probs = [None] * k
    new_obs = [None] * k1
    for i in range(k1):
        x = traj[i]
        if i > 0:
            x = x[:1] + (tuple(new_actions[k - i:k]) + x[1][i:],) + x[2:]
        if i < k:
            act, lp = model.actor(x[:4], eps[i])
            new_actions[k - i - 1] = act
            log_probs[i] = lp
        new_obs[i] = x

    def at_cut(part, inner=None):
        rows = []
        for ib, i in enumerate(nstep_len.tolist()):
            t = new_obs[i + 1][part] if inner is None else new_obs[i + 1][part][inner]
            rows.append(t[ib])
        return torch.stack(rows)

    mod = (at_cut(0), tuple(at_cut(1, j) for j in range(k)), at_cut(2), at_cut(3))
    with torch.no_grad():
        tv = torch.stack([c(mod) for c in target.critics]).min(0).values.squeeze()
        tv = tv * (1.0 - terminals)
        target_v = torch.zeros(b)
        started = torch.zeros(b)
        for i in reversed(range(nmax + 1)):
            s = onehot[:, i]
            started += s
            target_v = (args.reward_scale * rew[i] - args.entropy_scale * log_probs[i].detach()
                        + started * args.gamma * (target_v + s * tv))
    loss_critic = sum(mse_loss(v, target_v) for v in values)

    # the reference's model_nograd: the same weights, no gradient into them
    frozen = Model(o, a_dim, k, hidden)
    frozen.load_state_dict(model.state_dict())
    for p in frozen.parameters():
        p.requires_grad = False
    mv = torch.stack([c(mod) for c in frozen.critics]).min(0).values.squeeze()
    mv = mv * (1.0 - terminals)
    loss_actor = torch.zeros(b)
    started = torch.zeros(b)
    for i in reversed(range(nmax + 1)):
        s = onehot[:, i]
        started += s
        loss_actor = (-args.entropy_scale * log_probs[i]
                      + started * args.gamma * (loss_actor + s * mv))
    loss_actor = -loss_actor.mean(0)

    opt.zero_grad()
    total = args.loss_alpha * loss_actor + (1 - args.loss_alpha) * loss_critic
    total.backward()
    out = {"loss.critic": loss_critic.detach().reshape(1),
           "loss.actor": loss_actor.detach().reshape(1)}
    for n, p in ours.items():
        out[f"grad.{n}"] = p.grad.clone()
    opt.step()
    with torch.no_grad():
        tgt = names(target, "target")
        for c in range(2):
            for i in range(3):
                for part in ("weight", "bias"):
                    t = tgt[f"target.critic{c}.l{i}.{part}"]
                    t += args.tau * (ours[f"model.critic{c}.l{i}.{part}"] - t)
    return out


def bench(args):
    """ms per update at each buffer length, batch and thread count, on random inputs shaped
    as `d3d bench rlrd` makes them (delays that grow by one a step: cuts of every length)."""
    res = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for k in [int(x) for x in args.buffer.split(",")]:
            model, target = Model(args.obs, args.act, k, 256), Model(args.obs, args.act, k, 256)
            target.load_state_dict(model.state_dict())
            for p in target.parameters():
                p.requires_grad = False
            opt = torch.optim.Adam(model.parameters(), lr=3e-4)
            b = args.batch
            alpha = torch.tensor([[(j + i) % k for j in range(b)] for i in range(k + 1)])
            inp = {
                "obs": torch.randn(k + 1, b, args.obs),
                "actions": torch.rand(k + 1, b, k, args.act) * 2 - 1,
                "alpha": alpha.float(), "kappa": torch.zeros(k + 1, b),
                "beta": torch.ones(k + 1, b), "rewards": torch.randn(k, b),
                "terminals": torch.zeros(b),
            }

            def step():
                inp["eps"] = torch.randn(k, b, args.act)
                train_step(model, target, opt, inp, args)

            for _ in range(5):
                step()
            t0 = time.perf_counter()
            for _ in range(args.iters):
                step()
            ms = (time.perf_counter() - t0) / args.iters * 1e3
            res.append({"threads": threads, "buffer": k, "batch": b, "update_ms": ms})
    print(json.dumps({"torch": torch.__version__, "obs": args.obs, "act": args.act,
                      "results": res}))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    u = sub.add_parser("update")
    u.add_argument("--weights", required=True)
    u.add_argument("--inputs", required=True)
    u.add_argument("--out", required=True)
    for flag, d in [("--lr", 3e-4), ("--gamma", 0.99), ("--tau", 0.005),
                    ("--reward-scale", 5.0), ("--entropy-scale", 1.0), ("--loss-alpha", 0.2)]:
        u.add_argument(flag, type=float, default=d)
    bn = sub.add_parser("bench")
    bn.add_argument("--obs", type=int, default=11)
    bn.add_argument("--act", type=int, default=3)
    bn.add_argument("--buffer", default="1,8")
    bn.add_argument("--batch", type=int, default=128)
    bn.add_argument("--iters", type=int, default=30)
    for flag, d in [("--gamma", 0.99), ("--tau", 0.005), ("--reward-scale", 5.0),
                    ("--entropy-scale", 1.0), ("--loss-alpha", 0.2)]:
        bn.add_argument(flag, type=float, default=d)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.cmd == "update":
        update(args)
    else:
        bench(args)


if __name__ == "__main__":
    main()
