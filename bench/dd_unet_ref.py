"""Decision Diffuser's TemporalUnet in plain PyTorch (no einops), the reference for d3d's
crates/d3d-nn/src/unet.rs: anuragajay/decision-diffuser code/diffuser/models/temporal.py
(TemporalUnet, ResidualTemporalBlock with returns_condition=True, calc_energy=False) and helpers.py
(SinusoidalPosEmb, Downsample1d, Upsample1d, Conv1dBlock), rewritten module for module so that
the parameter names and count are DD's.

Usage (run with the test-only reference Python, .deps/pyref/bin/python, which has the full torch):
  dd_unet_ref.py count   [--transition-dim 11] [--dim 128] [--dim-mults 1,4,8] [--kernel 5] [--no-returns]
      prints `params N` for that net (defaults: the paper preset on Hopper).
  dd_unet_ref.py train-bench [--horizon 100] [--batch 32] [--threads 1] [net options]
      ms per train step (U-Net ε-loss + inverse dynamics, Adam) on the same networks.
  dd_unet_ref.py decision-bench [--steps 5] [--rows 2] [--horizon 32] [--threads 1] [net options]
      ms per decision (--steps U-Net calls on --rows rows + the inverse dynamics).
  dd_unet_ref.py forward --weights W.safetensors --inputs IN.safetensors --out OUT.safetensors [net options]
      loads d3d's U-Net weights (d3d parameter names, mapped by `dd_name`), reads x [B,H,obs] f32,
      t [B] i64, returns [B,1] f32 from IN and writes `cond` (use_dropout=False) and `uncond`
      (force_dropout=True), both [B,H,obs] f32, to OUT.

Safetensors files are read and written here with json + torch.frombuffer (no safetensors or numpy
package needed).
"""
import argparse
import json
import math
import re
import struct

import torch
import torch.nn as nn
import torch.nn.functional as F


# ----------------------------------------------------------------------------------- helpers.py


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        half_dim = self.dim // 2
        emb = math.log(10000) / (half_dim - 1)
        emb = torch.exp(torch.arange(half_dim, device=x.device) * -emb)
        emb = x[:, None] * emb[None, :]
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class Downsample1d(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x):
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x):
        return self.conv(x)


class Unsqueeze(nn.Module):
    """Stands in for einops' Rearrange (no parameters, keeps DD's Sequential indices)."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        return x.unsqueeze(self.dim)


class Squeeze(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        return x.squeeze(self.dim)


class Conv1dBlock(nn.Module):
    """Conv1d --> GroupNorm --> Mish"""

    def __init__(self, inp_channels, out_channels, kernel_size, n_groups=8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(inp_channels, out_channels, kernel_size, padding=kernel_size // 2),
            Unsqueeze(2),  # 'batch channels horizon -> batch channels 1 horizon'
            nn.GroupNorm(n_groups, out_channels),
            Squeeze(2),
            nn.Mish(),
        )

    def forward(self, x):
        return self.block(x)


# ---------------------------------------------------------------------------------- temporal.py


class ResidualTemporalBlock(nn.Module):
    def __init__(self, inp_channels, out_channels, embed_dim, kernel_size=5):
        super().__init__()
        self.blocks = nn.ModuleList([
            Conv1dBlock(inp_channels, out_channels, kernel_size),
            Conv1dBlock(out_channels, out_channels, kernel_size),
        ])
        self.time_mlp = nn.Sequential(
            nn.Mish(),
            nn.Linear(embed_dim, out_channels),
            Unsqueeze(-1),  # 'batch t -> batch t 1'
        )
        self.residual_conv = (nn.Conv1d(inp_channels, out_channels, 1)
                              if inp_channels != out_channels else nn.Identity())

    def forward(self, x, t):
        out = self.blocks[0](x) + self.time_mlp(t)
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class TemporalUnet(nn.Module):
    def __init__(self, transition_dim, dim=128, dim_mults=(1, 4, 8), returns_condition=True,
                 condition_dropout=0.25, kernel_size=5):
        super().__init__()
        dims = [transition_dim, *map(lambda m: dim * m, dim_mults)]
        in_out = list(zip(dims[:-1], dims[1:]))
        act_fn = nn.Mish()
        self.time_mlp = nn.Sequential(
            SinusoidalPosEmb(dim),
            nn.Linear(dim, dim * 4),
            act_fn,
            nn.Linear(dim * 4, dim),
        )
        self.returns_condition = returns_condition
        self.condition_dropout = condition_dropout
        if returns_condition:
            self.returns_mlp = nn.Sequential(
                nn.Linear(1, dim),
                act_fn,
                nn.Linear(dim, dim * 4),
                act_fn,
                nn.Linear(dim * 4, dim),
            )
            self.mask_dist = torch.distributions.Bernoulli(probs=1 - condition_dropout)
            embed_dim = 2 * dim
        else:
            embed_dim = dim

        self.downs = nn.ModuleList([])
        self.ups = nn.ModuleList([])
        num_resolutions = len(in_out)
        for ind, (dim_in, dim_out) in enumerate(in_out):
            is_last = ind >= (num_resolutions - 1)
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(dim_in, dim_out, embed_dim, kernel_size),
                ResidualTemporalBlock(dim_out, dim_out, embed_dim, kernel_size),
                Downsample1d(dim_out) if not is_last else nn.Identity(),
            ]))

        mid_dim = dims[-1]
        self.mid_block1 = ResidualTemporalBlock(mid_dim, mid_dim, embed_dim, kernel_size)
        self.mid_block2 = ResidualTemporalBlock(mid_dim, mid_dim, embed_dim, kernel_size)

        for ind, (dim_in, dim_out) in enumerate(reversed(in_out[1:])):
            is_last = ind >= (num_resolutions - 1)  # as in DD: never true here
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(dim_out * 2, dim_in, embed_dim, kernel_size),
                ResidualTemporalBlock(dim_in, dim_in, embed_dim, kernel_size),
                Upsample1d(dim_in) if not is_last else nn.Identity(),
            ]))

        self.final_conv = nn.Sequential(
            Conv1dBlock(dim, dim, kernel_size=kernel_size),
            nn.Conv1d(dim, transition_dim, 1),
        )

    def forward(self, x, cond, time, returns=None, use_dropout=True, force_dropout=False):
        """x : [ batch x horizon x transition ], returns : [batch x 1]"""
        x = x.transpose(1, 2)  # 'b h t -> b t h'
        t = self.time_mlp(time)
        if self.returns_condition:
            assert returns is not None
            returns_embed = self.returns_mlp(returns)
            if use_dropout:
                mask = self.mask_dist.sample(sample_shape=(returns_embed.size(0), 1)).to(returns_embed.device)
                returns_embed = mask * returns_embed
            if force_dropout:
                returns_embed = 0 * returns_embed
            t = torch.cat([t, returns_embed], dim=-1)

        h = []
        for resnet, resnet2, downsample in self.downs:
            x = resnet(x, t)
            x = resnet2(x, t)
            h.append(x)
            x = downsample(x)

        x = self.mid_block1(x, t)
        x = self.mid_block2(x, t)

        for resnet, resnet2, upsample in self.ups:
            x = torch.cat((x, h.pop()), dim=1)
            x = resnet(x, t)
            x = resnet2(x, t)
            x = upsample(x)

        x = self.final_conv(x)
        return x.transpose(1, 2)  # 'b t h -> b h t'


# ------------------------------------------------------------------------ d3d names -> DD names

RULES = [
    (r"^time_mlp\.fc1\.", "time_mlp.1."),
    (r"^time_mlp\.fc2\.", "time_mlp.3."),
    (r"^returns_mlp\.fc1\.", "returns_mlp.0."),
    (r"^returns_mlp\.fc2\.", "returns_mlp.2."),
    (r"^returns_mlp\.fc3\.", "returns_mlp.4."),
    (r"^final_conv\.block\.conv\.", "final_conv.0.block.0."),
    (r"^final_conv\.block\.norm\.", "final_conv.0.block.2."),
    (r"^final_conv\.out\.", "final_conv.1."),
    (r"\.blocks\.(\d+)\.conv\.", r".blocks.\1.block.0."),
    (r"\.blocks\.(\d+)\.norm\.", r".blocks.\1.block.2."),
    (r"\.time_mlp\.fc\.", ".time_mlp.1."),
]


def dd_name(name):
    """d3d's parameter path (unet.rs) -> the DD module's state_dict key."""
    for pat, rep in RULES:
        name = re.sub(pat, rep, name)
    return name


# ---------------------------------------------------------------------------------- safetensors

DTYPES = {"F32": torch.float32, "F64": torch.float64, "I64": torch.int64, "I32": torch.int32}


def read_safetensors(path):
    with open(path, "rb") as f:
        data = f.read()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    base = 8 + n
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        start, end = info["data_offsets"]
        dtype = DTYPES[info["dtype"]]
        if end > start:
            t = torch.frombuffer(bytearray(data[base + start:base + end]), dtype=dtype)
        else:
            t = torch.empty(0, dtype=dtype)
        out[name] = t.reshape(info["shape"]).clone()
    return out


def write_safetensors(path, tensors):
    header, blobs, offset = {}, [], 0
    for name, t in tensors.items():
        t = t.detach().to(torch.float32).contiguous().cpu()
        vals = t.flatten().tolist()
        blob = struct.pack("<%df" % len(vals), *vals)
        header[name] = {"dtype": "F32", "shape": list(t.shape), "data_offsets": [offset, offset + len(blob)]}
        blobs.append(blob)
        offset += len(blob)
    head = json.dumps(header).encode()
    head += b" " * ((8 - len(head) % 8) % 8)
    with open(path, "wb") as f:
        f.write(len(head).to_bytes(8, "little"))
        f.write(head)
        for b in blobs:
            f.write(b)


# ----------------------------------------------------------------------------------------- main


def build(args):
    mults = tuple(int(m) for m in args.dim_mults.split(","))
    return TemporalUnet(args.transition_dim, dim=args.dim, dim_mults=mults,
                        returns_condition=not args.no_returns, kernel_size=args.kernel)


def train_bench(model, args):
    """Milliseconds per D3D train step on the same networks as `d3d bench d3d`: ε-MSE of the
    U-Net (returns-conditioned, condition dropout) + the inverse-dynamics MSE, Adam 2e-4."""
    import time
    obs, b, h = args.transition_dim, args.batch, args.horizon
    hid = args.inv_hidden
    inv = nn.Sequential(nn.Linear(2 * obs, hid), nn.ReLU(), nn.Linear(hid, hid), nn.ReLU(),
                        nn.Linear(hid, args.act_dim))
    opt = torch.optim.Adam(list(model.parameters()) + list(inv.parameters()), lr=2e-4)
    x = torch.randn(b, h, obs).clamp(-1, 1)
    r = torch.rand(b, 1)
    s, s2, a = torch.randn(b, obs), torch.randn(b, obs), torch.randn(b, args.act_dim)

    def step():
        t = torch.randint(0, 100, (b,))
        noise = torch.randn_like(x)
        eps = model(x + noise, None, t, r, use_dropout=True)
        loss = 0.5 * (F.mse_loss(eps, noise) + F.mse_loss(inv(torch.cat([s, s2], 1)), a))
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(2):
        step()
    t0 = time.perf_counter()
    for _ in range(args.iters):
        step()
    ms = (time.perf_counter() - t0) / args.iters * 1e3
    print(json.dumps({"torch": torch.__version__, "threads": args.threads, "horizon": h, "dim": args.dim,
                      "dim_mults": args.dim_mults, "batch": b, "train_step_ms": ms}))


def decision_bench(model, args):
    """Milliseconds per D3D decision on the same networks as `d3d bench d3d`: `--steps` U-Net
    calls (the sampler's denoising steps) on `--rows` rows (2 per episode: the CFG pair in one
    batch), each followed by the guided combination and a DDIM-style update, then the inverse
    dynamics on one pair per episode; no_grad, eval mode. The sampler arithmetic is the minimal
    one, so this is a lower bound for PyTorch."""
    import time
    obs, h, rows = args.transition_dim, args.horizon, args.rows
    hid = args.inv_hidden
    inv = nn.Sequential(nn.Linear(2 * obs, hid), nn.ReLU(), nn.Linear(hid, hid), nn.ReLU(),
                        nn.Linear(hid, args.act_dim))
    model.eval()
    n = rows // 2
    r = torch.rand(n, 1)
    s, s2 = torch.randn(n, obs), torch.randn(n, obs)

    @torch.no_grad()
    def decide():
        x = torch.randn(n, h, obs) * 0.5
        for k in reversed(range(args.steps)):
            t = torch.full((rows,), k * 100 // args.steps, dtype=torch.long)
            xx = torch.cat([x, x], 0)
            rr = torch.cat([r, r], 0)
            eps = model(xx, None, t, rr, use_dropout=False)
            e = eps[n:] + 1.2 * (eps[:n] - eps[n:])
            x0 = (x - 0.3 * e).clamp(-1, 1)
            x = x0 * 0.9 + e * 0.1
            x[:, 0] = 0.0
        return inv(torch.cat([s, s2], 1))

    for _ in range(3):
        decide()
    t0 = time.perf_counter()
    for _ in range(args.iters):
        decide()
    ms = (time.perf_counter() - t0) / args.iters * 1e3
    print(json.dumps({"torch": torch.__version__, "threads": args.threads, "horizon": h, "dim": args.dim,
                      "dim_mults": args.dim_mults, "rows": rows, "steps": args.steps, "decision_ms": ms}))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cmd", choices=["count", "forward", "train-bench", "decision-bench"])
    ap.add_argument("--transition-dim", type=int, default=11)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--dim-mults", default="1,4,8")
    ap.add_argument("--kernel", type=int, default=5)
    ap.add_argument("--no-returns", action="store_true")
    ap.add_argument("--weights")
    ap.add_argument("--inputs")
    ap.add_argument("--out")
    ap.add_argument("--horizon", type=int, default=100)
    ap.add_argument("--act-dim", type=int, default=3)
    ap.add_argument("--inv-hidden", type=int, default=1024)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--rows", type=int, default=2, help="decision-bench: U-Net rows (2 per episode)")
    ap.add_argument("--steps", type=int, default=5, help="decision-bench: denoising steps")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = build(args)
    if args.cmd == "count":
        print("params", sum(p.numel() for p in model.parameters()))
        return
    if args.cmd == "train-bench":
        train_bench(model, args)
        return
    if args.cmd == "decision-bench":
        decision_bench(model, args)
        return
    ours = read_safetensors(args.weights)
    mapped = {dd_name(k): v for k, v in ours.items()}
    want = model.state_dict()
    missing = sorted(set(want) - set(mapped))
    extra = sorted(set(mapped) - set(want))
    if missing or extra:
        raise SystemExit(f"weights do not match DD's modules: missing {missing}, unexpected {extra}")
    for k, v in mapped.items():
        if tuple(v.shape) != tuple(want[k].shape):
            raise SystemExit(f"{k}: shape {tuple(v.shape)}, DD has {tuple(want[k].shape)}")
    model.load_state_dict(mapped, strict=True)
    model.eval()
    inp = read_safetensors(args.inputs)
    x, t = inp["x"], inp["t"].to(torch.int64)
    r = inp.get("returns")
    with torch.no_grad():
        cond = model(x, None, t, r, use_dropout=False)
        uncond = model(x, None, t, r, use_dropout=False, force_dropout=True) if r is not None else cond
    write_safetensors(args.out, {"cond": cond, "uncond": uncond})
    print("ok", tuple(cond.shape))


if __name__ == "__main__":
    main()
