#!/usr/bin/env bash
# The frozen TD3 baseline under frame drops (the paper's protocol: trained without drops, then
# evaluated at drop rates 0-0.8, seeing the last received observation when a frame is dropped),
# 10 episodes per rate, seed 0. Writes docs/results/td3-ENV-drops.{json,png,svg}.
#
#   scripts/td3_drops.sh [ENV ...]     (default: Hopper-v4)
set -euo pipefail
cd "$(dirname "$0")/.."
D3D=./target/release/d3d
mkdir -p docs/results
envs=("$@")
[ ${#envs[@]} -gt 0 ] || envs=(Hopper-v4)
for env in "${envs[@]}"; do
    lower=$(echo "$env" | tr 'A-Z' 'a-z')
    out=docs/results/td3-$lower-drops
    $D3D eval --env "$env" --policy expert --drop-rates 0,0.2,0.4,0.6,0.8 --episodes 10 --seed 0 \
        --label "TD3 (frozen, hold)" --dataset "expert policy" --json "$out.json"
    $D3D plot "$out.json" --title "$env: frozen TD3 expert under frame drops" \
        --out "$out.png" --out "$out.svg"
done
