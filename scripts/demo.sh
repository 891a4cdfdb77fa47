#!/usr/bin/env bash
# The foundation's demo (until the D3D planner lands): Hopper-v4 rolled out under the RDMDP
# frame-drop protocol at the paper's five drop rates, i.i.d. and bursty drops, with a summary.
# Output: demo-out/eval_random_bernoulli.json, demo-out/eval_random_gilbert_elliott.json,
# demo-out/random_vs_drop_rate.{png,svg}.
set -euo pipefail
cd "$(dirname "$0")/.."
D3D=./target/release/d3d
mkdir -p demo-out
echo "== d3d envs"
$D3D envs
echo
echo "== Hopper-v4, random policy, i.i.d. drops (a random policy ignores what it observes, so its"
echo "   return does not move with the drop rate; the drop statistics do. The D3D demo replaces this.)"
$D3D eval --policy random --env Hopper-v4 --episodes 10 --seed 0 --drop-rates 0,0.2,0.4,0.6,0.8 \
    --json demo-out/eval_random_bernoulli.json
echo
echo "== the same under bursty Gilbert-Elliott drops (mean burst length 8)"
$D3D eval --policy random --env Hopper-v4 --episodes 10 --seed 0 --drop-rates 0,0.2,0.4,0.6,0.8 \
    --drop-model gilbert-elliott --burst-length 8 --json demo-out/eval_random_gilbert_elliott.json
echo
echo "== figure"
$D3D plot demo-out/eval_random_bernoulli.json --title "Hopper-v4, random policy (i.i.d. drops)" \
    --out demo-out/random_vs_drop_rate.png --out demo-out/random_vs_drop_rate.svg
echo
echo "== env speed"
$D3D bench env --steps 20000 --envs-per-thread 4
echo
echo "results in demo-out/"
