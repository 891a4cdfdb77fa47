#!/usr/bin/env bash
# `make demo`: D3D under random frame drops on Hopper-v4, end to end, in a few minutes on a
# laptop CPU (2.3 min with 5 episodes on a busy 2-core VM). Steps:
#   1. a small medium-expert dataset made with the shipped TD3 policies (d3d collect --mix);
#   2. the shipped pretrained `cpu`-preset D3D (policies/Hopper-v4/d3d-cpu, trained on our 2M
#      medium-expert dataset; docs/d3d.md has the command) evaluated at drop rates
#      0, 0.2, 0.4, 0.6, 0.8 with iterative, direct and hold estimation, and the frozen TD3
#      expert beside it (it sees the last received observation);
#   3. a tiny D3D trained for a few hundred steps on the small dataset and evaluated once, to
#      show that training works;
#   4. the table (printed, and demo-out/*.json) and the figure demo-out/d3d_vs_drop_rate.{png,svg}.
# Episodes per setting: $DEMO_EPISODES (default 10, as the committed results in docs/d3d.md).
set -euo pipefail
cd "$(dirname "$0")/.."
D3D=./target/release/d3d
OUT=demo-out
EPISODES=${DEMO_EPISODES:-10}
RATES=0,0.2,0.4,0.6,0.8
mkdir -p "$OUT"
SECONDS=0

echo "== 1. a small Hopper-v4 medium-expert dataset from the shipped TD3 policies"
$D3D collect --env Hopper-v4 --mix medium,expert --transitions 20000 --seed 0 \
    --out "$OUT/hopper-v4-medium-expert-40k.hdf5"
$D3D dataset info "$OUT/hopper-v4-medium-expert-40k.hdf5" --env Hopper-v4
echo

echo "== 2. the shipped D3D (cpu preset) under i.i.d. frame drops, $EPISODES episodes per setting"
$D3D eval --run policies/Hopper-v4/d3d-cpu --drop-rates $RATES \
    --estimation iterative,direct,hold --episodes "$EPISODES" --seed 0 \
    --label D3D --dataset medium-expert --json "$OUT/eval_d3d.json"
echo
echo "   the frozen TD3 expert under the same drops (sees the last received observation)"
$D3D eval --policy expert --env Hopper-v4 --drop-rates $RATES --episodes "$EPISODES" --seed 0 \
    --label TD3 --json "$OUT/eval_td3.json"
echo

echo "== 3. training works: a tiny D3D, 300 steps on the small dataset, then one evaluation"
rm -rf "$OUT/tiny-run"
$D3D train --algo d3d --env Hopper-v4 --dataset "$OUT/hopper-v4-medium-expert-40k.hdf5" \
    --preset tiny --steps 300 --seed 0 --out "$OUT/tiny-run"
tail -n 1 "$OUT/tiny-run/metrics.jsonl"
$D3D eval --run "$OUT/tiny-run" --drop-rates 0,0.4 --estimation iterative --episodes 2 --seed 0
echo

echo "== 4. figure"
$D3D plot "$OUT/eval_d3d.json" "$OUT/eval_td3.json" \
    --title "Hopper-v4, medium-expert: D3D (cpu preset) vs frozen TD3 under i.i.d. drops" \
    --out "$OUT/d3d_vs_drop_rate.png" --out "$OUT/d3d_vs_drop_rate.svg"
echo
echo "results in $OUT/ (eval_d3d.json, eval_td3.json, d3d_vs_drop_rate.png/.svg) after ${SECONDS}s"
