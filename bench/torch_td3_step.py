"""PyTorch's time for one TD3 update (sfujim/TD3 TD3.py: actor and twin critics 256-256 ReLU,
batch 256, Adam 3e-4, target smoothing, actor + Polyak update every 2nd step), the reference for
`d3d bench td3`. Random data with the task's dims; CPU; thread counts as given.

Usage: .deps/pyref/bin/python bench/torch_td3_step.py [--obs 11] [--act 3] [--iters 300]
"""
import argparse
import copy
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Actor(nn.Module):
    def __init__(self, s, a):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(s, 256), nn.Linear(256, 256), nn.Linear(256, a)

    def forward(self, x):
        return torch.tanh(self.l3(F.relu(self.l2(F.relu(self.l1(x))))))


class Critic(nn.Module):
    def __init__(self, s, a):
        super().__init__()
        self.q1 = nn.Sequential(nn.Linear(s + a, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))
        self.q2 = nn.Sequential(nn.Linear(s + a, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))

    def forward(self, s, a):
        x = torch.cat([s, a], 1)
        return self.q1(x), self.q2(x)


def bench(obs, act, iters, threads):
    torch.set_num_threads(threads)
    actor, critic = Actor(obs, act), Critic(obs, act)
    actor_t, critic_t = copy.deepcopy(actor), copy.deepcopy(critic)
    ao, co = torch.optim.Adam(actor.parameters(), 3e-4), torch.optim.Adam(critic.parameters(), 3e-4)
    b = 256
    s, a, r, s2, nd = torch.randn(b, obs), torch.rand(b, act) * 2 - 1, torch.randn(b, 1), torch.randn(b, obs), torch.ones(b, 1)

    def step(it):
        with torch.no_grad():
            noise = (torch.randn_like(a) * 0.2).clamp(-0.5, 0.5)
            a2 = (actor_t(s2) + noise).clamp(-1, 1)
            t1, t2 = critic_t(s2, a2)
            target = r + nd * 0.99 * torch.min(t1, t2)
        q1, q2 = critic(s, a)
        loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        co.zero_grad(); loss.backward(); co.step()
        if it % 2 == 0:
            al = -critic(s, actor(s))[0].mean()
            ao.zero_grad(); al.backward(); ao.step()
            with torch.no_grad():
                for p, tp in zip(critic.parameters(), critic_t.parameters()):
                    tp.mul_(0.995).add_(p, alpha=0.005)
                for p, tp in zip(actor.parameters(), actor_t.parameters()):
                    tp.mul_(0.995).add_(p, alpha=0.005)

    for i in range(30):
        step(i)
    t0 = time.perf_counter()
    for i in range(iters):
        step(i)
    return (time.perf_counter() - t0) / iters * 1e3


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs", type=int, default=11)
    p.add_argument("--act", type=int, default=3)
    p.add_argument("--iters", type=int, default=300)
    args = p.parse_args()
    rows = [{"threads": t, "update_ms": bench(args.obs, args.act, args.iters, t)} for t in (1, 2)]
    print(json.dumps({"torch": torch.__version__, "obs": args.obs, "act": args.act, "results": rows}))


if __name__ == "__main__":
    main()
