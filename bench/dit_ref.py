"""PyTorch twin of d3d's plan transformer (crates/d3d-nn/src/dit.rs), built with CleanDiffuser's
DiT1d module structure (cleandiffuser/nn_diffusion/dit.py: adaLN-Zero blocks over
nn.MultiheadAttention, FinalLayer1d) and its conditioning (an MLPCondition on the return, added
to the diffusion-step embedding before map_emb). d3d embeds the discrete step k with DD's
sinusoidal embedding; DiffuserLite, a continuous flow time.

  dit_ref.py count [net options]
  dit_ref.py forward --weights W.safetensors --inputs IN.safetensors --out OUT.safetensors [net options]

`forward` loads d3d's parameters by name (in_proj of d3d is nn.MultiheadAttention's
in_proj_weight/bias) and writes the conditional and unconditional outputs.
"""
import argparse
import math
import os
import sys

import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dd_unet_ref import read_safetensors, write_safetensors  # noqa: E402


def sinusoidal(x, dim):
    half = dim // 2
    f = torch.exp(torch.arange(half) * -(math.log(10000) / (half - 1)))
    e = x.float()[..., None] * f
    return torch.cat([e.sin(), e.cos()], -1)


def modulate(x, shift, scale):
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class DiTBlock(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(d, heads, 0.0, batch_first=True)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(approximate="tanh"), nn.Dropout(0.0),
                                 nn.Linear(4 * d, d))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))

    def forward(self, x, t):
        s1, c1, g1, s2, c2, g2 = self.adaLN_modulation(t).chunk(6, dim=1)
        x = modulate(self.norm1(x), s1, c1)
        x = x + g1.unsqueeze(1) * self.attn(x, x, x)[0]
        return x + g2.unsqueeze(1) * self.mlp(modulate(self.norm2(x), s2, c2))


class PlanTransformer(nn.Module):
    def __init__(self, obs, d, heads, depth, returns=True):
        super().__init__()
        self.d = d
        self.x_proj = nn.Linear(obs, d)
        self.returns_mlp = nn.Sequential(nn.Linear(1, d), nn.LeakyReLU(), nn.Linear(d, d)) if returns else None
        self.map_emb = nn.Sequential(nn.Linear(d, d), nn.Mish(), nn.Linear(d, d), nn.Mish())
        self.blocks = nn.ModuleList(DiTBlock(d, heads) for _ in range(depth))
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.final_out = nn.Linear(d, obs)

    def forward(self, x, t, returns=None, keep=None):
        x = self.x_proj(x) + sinusoidal(torch.arange(x.shape[1]), self.d)[None]
        e = sinusoidal(t, self.d)
        if self.returns_mlp is not None and returns is not None:
            e = e + self.returns_mlp(returns) * keep[:, None]
        e = self.map_emb(e)
        for b in self.blocks:
            x = b(x, e)
        shift, scale = self.final_ada(e).chunk(2, dim=1)
        return self.final_out(modulate(self.final_norm(x), shift, scale))


def torch_name(name):
    """d3d's parameter name -> this module's."""
    rules = [("final.ada", "final_ada.1"), ("final.out", "final_out"),
             ("returns_mlp.fc1", "returns_mlp.0"), ("returns_mlp.fc2", "returns_mlp.2"),
             ("map_emb.fc1", "map_emb.0"), ("map_emb.fc2", "map_emb.2"),
             ("attn.in_proj.weight", "attn.in_proj_weight"), ("attn.in_proj.bias", "attn.in_proj_bias"),
             ("mlp.fc1", "mlp.0"), ("mlp.fc2", "mlp.3"), (".ada.", ".adaLN_modulation.1.")]
    for a, b in rules:
        name = name.replace(a, b)
    return name


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cmd", choices=["count", "forward"])
    ap.add_argument("--obs", type=int, default=11)
    ap.add_argument("--d-model", type=int, default=64)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--no-returns", action="store_true")
    ap.add_argument("--weights")
    ap.add_argument("--inputs")
    ap.add_argument("--out")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = PlanTransformer(args.obs, args.d_model, args.heads, args.depth, not args.no_returns)
    if args.cmd == "count":
        print("params", sum(p.numel() for p in model.parameters()))
        return
    mapped = {torch_name(k): v for k, v in read_safetensors(args.weights).items()}
    want = model.state_dict()
    missing, extra = sorted(set(want) - set(mapped)), sorted(set(mapped) - set(want))
    if missing or extra:
        raise SystemExit(f"weights do not match: missing {missing}, unexpected {extra}")
    model.load_state_dict(mapped, strict=True)
    model.eval()
    inp = read_safetensors(args.inputs)
    x, t, r = inp["x"], inp["t"].to(torch.int64), inp.get("returns")
    b = x.shape[0]
    with torch.no_grad():
        cond = model(x, t, r, torch.ones(b))
        uncond = model(x, t, r, torch.zeros(b))
    write_safetensors(args.out, {"cond": cond, "uncond": uncond})
    print("ok", tuple(cond.shape))


if __name__ == "__main__":
    main()
