#!/usr/bin/env bash
# Picks the shipped TD3 policies of a `d3d train-online td3` run and evaluates them:
#   expert = of the 5 checkpoints with the best return in the run's own evaluations (10
#            episodes, seeds 1,000,000+, during training) that have a medium partner, the one
#            with the best mean over 50 more episodes (seeds 100-149; a 10-episode evaluation
#            hides the rare falls of a Walker2d policy);
#   medium = an earlier checkpoint whose return under `d3d eval` (no drops, 10 episodes,
#            seed 0) is within 30-50% of the expert's, nearest 1/3 of it (D4RL's medium: a
#            policy stopped at about 1/3 of expert performance).
# Copies them to policies/ENV/{expert,medium}.{safetensors,json} and writes their `d3d eval`
# results to docs/policies/ENV-LEVEL.json (the numbers docs/datasets.md reports): the reported
# episodes (seeds 0-9) take no part in choosing the expert. Hopper-v4 and HalfCheetah-v4 were
# shipped before the 50-episode step (expert = best training-time return).
#
#   scripts/ship_policies.sh ENV RUN_DIR [MORE_RUN_DIRS...]
#
# More run folders are other sittings of the same run (same env, seed and hyper-parameters;
# TD3 on one libtorch thread is deterministic, so a rerun from scratch with a finer
# --checkpoint-interval regenerates the early checkpoints a long run did not keep). They are
# refused unless every step both folders evaluated has the same training-time return.
set -euo pipefail
cd "$(dirname "$0")/.."
env=$1
shift
D3D=./target/release/d3d
mkdir -p "policies/$env" docs/policies
python3 - "$env" "$D3D" "$@" <<'PY'
import json, os, shutil, subprocess, sys, tempfile, tomllib
env, d3d, *runs = sys.argv[1:]

def run_key(run):
    cfg = tomllib.load(open(f"{run}/config.toml", "rb"))
    cfg.pop("steps", None)
    cfg.pop("checkpoint_interval", None)
    return cfg

def evals(run):
    out = {}
    for l in open(f"{run}/metrics.jsonl"):
        r = json.loads(l)
        if r.get("eval/return_mean") is not None:
            out[r["step"]] = r["eval/return_mean"]
    return out

ck = {}
for run in runs:
    if run_key(run) != run_key(runs[0]):
        sys.exit(f"{run}: config.toml differs from {runs[0]} (env, seed or hyper-parameters)")
    if run != runs[0]:
        a, b = evals(runs[0]), evals(run)
        shared = sorted(set(a) & set(b))
        if not shared or any(a[s] != b[s] for s in shared):
            sys.exit(f"{run}: its evaluations do not match {runs[0]}'s at the steps both made: not the same run")
        print(f"{run}: same run as {runs[0]} ({len(shared)} shared evaluations identical)", file=sys.stderr)
    for l in open(f"{run}/checkpoints.jsonl"):
        if l.strip():
            c = json.loads(l)
            c["dir"] = run
            # a long run keeps only some of its policy files: take each from a sitting that has it
            if os.path.isfile(f"{run}/{c['file']}"):
                ck.setdefault(c["step"], c)
ck = sorted(ck.values(), key=lambda c: c["step"])

def evaluate(c, episodes=10, seed=0):
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        subprocess.run([d3d, "eval", "--env", env, "--policy", f"{c['dir']}/{c['file']}", "--drop-rates", "0",
                        "--episodes", str(episodes), "--seed", str(seed), "--json", f.name],
                       check=True, capture_output=True)
        return json.load(open(f.name))["results"][0]["return_mean"]

# `d3d eval` returns (seeds 0-9), cached; a medium partner of a checkpoint is an earlier one
# whose return is within 30-50% of the checkpoint's, nearest 1/3 of it
cache = {}
def ev(c):
    if c["step"] not in cache:
        cache[c["step"]] = evaluate(c)
    return cache[c["step"]]

def partner(best):
    expert_ret = ev(best)
    cands = []
    for c in ck:
        if c["step"] < best["step"] and 0.2 * expert_ret <= c["eval_return_mean"] <= 0.6 * expert_ret:
            r = ev(c)
            if 0.3 * expert_ret <= r <= 0.5 * expert_ret:
                cands.append((abs(r - expert_ret / 3), c, r))
    if not cands:
        print(f"step {best['step']} ({expert_ret:.0f}) has no checkpoint within 30-50% of it", file=sys.stderr)
        return None
    _, medium, medium_ret = min(cands, key=lambda x: x[0])
    return (best, expert_ret, medium, medium_ret)

# the 5 best by training-time evaluation that have a partner, then the best of them over the
# 50 selection episodes
pairs = []
for best in sorted(ck, key=lambda c: -c["eval_return_mean"]):
    pair = partner(best)
    if pair is None:
        continue
    best["selection_return"] = evaluate(best, episodes=50, seed=100)
    print(f"step {best['step']}: training eval {best['eval_return_mean']:.1f}, "
          f"50 selection episodes {best['selection_return']:.1f}", file=sys.stderr)
    pairs.append(pair)
    if len(pairs) == 5:
        break
if not pairs:
    sys.exit(f"no expert/medium pair in {' '.join(runs)}")
choice = max(pairs, key=lambda p: p[0]["selection_return"])
best, expert_ret, medium, medium_ret = choice
cmd = json.load(open(f"{best['dir']}/{best['file'].replace('.safetensors', '.json')}"))["command"]
for level, c, r in (("expert", best, expert_ret), ("medium", medium, medium_ret)):
    src = f"{c['dir']}/{c['file']}"
    shutil.copyfile(src, f"policies/{env}/{level}.safetensors")
    meta = json.load(open(src.replace(".safetensors", ".json")))
    meta["command"] = cmd
    sel = (f", {c['selection_return']:.1f} over the 50 selection episodes (`--seed 100`)"
           if "selection_return" in c else "")
    meta["selected"] = (f"{level}: the step-{c['step']} checkpoint of that run; return "
                        f"{c['eval_return_mean']:.1f} in training-time evaluation{sel}, {r:.1f} under "
                        f"`d3d eval --drop-rates 0 --episodes 10 --seed 0`")
    json.dump(meta, open(f"policies/{env}/{level}.json", "w"), indent=2)
    print(f"{env} {level}: step {c['step']}, training eval {c['eval_return_mean']:.1f}, d3d eval {r:.1f}")
PY
for level in expert medium; do
    $D3D eval --env "$env" --policy "$level" --drop-rates 0 --episodes 10 --seed 0 \
        --json "docs/policies/$env-$level.json"
done
