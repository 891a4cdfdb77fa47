#!/usr/bin/env bash
# Picks the shipped TD3 policies of a finished `d3d train-online td3` run and evaluates them:
#   expert = the checkpoint with the best evaluated return;
#   medium = the checkpoint whose evaluated return is nearest 1/3 of the expert's within
#            30-50% of it (D4RL's medium: a policy stopped at about 1/3 of expert performance).
# Then copies them to policies/ENV/{expert,medium}.{safetensors,json} and re-evaluates each with
# `d3d eval` (no drops, 10 episodes, seed 0) into docs/policies/ENV-LEVEL.json.
#
#   scripts/ship_policies.sh ENV RUN_DIR
set -euo pipefail
cd "$(dirname "$0")/.."
env=$1
run=$2
D3D=./target/release/d3d
mkdir -p "policies/$env" docs/policies
python3 - "$run" "$env" <<'PY'
import json, shutil, sys
run, env = sys.argv[1], sys.argv[2]
ck = [json.loads(l) for l in open(f"{run}/checkpoints.jsonl") if l.strip()]
best = max(ck, key=lambda c: c["eval_return_mean"])
target = best["eval_return_mean"] / 3
band = [c for c in ck if 0.3 * best["eval_return_mean"] <= c["eval_return_mean"] <= 0.5 * best["eval_return_mean"]]
if not band:
    sys.exit(f"no checkpoint of {run} lies within 30-50% of the expert's {best['eval_return_mean']:.0f}")
medium = min(band, key=lambda c: abs(c["eval_return_mean"] - target))
cmd = json.load(open(f"{run}/{best['file'].replace('.safetensors', '.json')}"))["command"]
for level, c in (("expert", best), ("medium", medium)):
    src = f"{run}/{c['file']}"
    shutil.copyfile(src, f"policies/{env}/{level}.safetensors")
    meta = json.load(open(src.replace(".safetensors", ".json")))
    meta["command"] = cmd
    meta["selected"] = (f"{level}: checkpoint at step {c['step']} of the run, evaluated return "
                        f"{c['eval_return_mean']:.1f} (10 episodes during training)")
    json.dump(meta, open(f"policies/{env}/{level}.json", "w"), indent=2)
    print(f"{env} {level}: step {c['step']}, training-time eval {c['eval_return_mean']:.1f}")
PY
for level in expert medium; do
    $D3D eval --env "$env" --policy "$level" --drop-rates 0 --episodes 10 --seed 0 \
        --json "docs/policies/$env-$level.json"
done
