#!/usr/bin/env bash
# A trained D3D run under i.i.d. frame drops: Algorithm 1 with iterative, direct and hold
# estimation at drop rates 0-0.8, 10 episodes per setting (batched), seed 0; figure beside the
# frozen TD3 expert of the same env (docs/results/td3-ENV-drops.json, scripts/td3_drops.sh).
# Writes docs/results/d3d-ENV-DATASET.{json,png,svg}.
#
#   scripts/d3d_drops.sh RUN_DIR DATASET_NAME [extra d3d eval flags]
set -euo pipefail
cd "$(dirname "$0")/.."
D3D=./target/release/d3d
run=$1
dataset=$2
shift 2
env=$(sed -n 's/^env = "\(.*\)"$/\1/p' "$run/config.toml")
lower=$(echo "$env" | tr 'A-Z' 'a-z')
out=docs/results/d3d-$lower-$dataset
mkdir -p docs/results
$D3D eval --run "$run" --drop-rates 0,0.2,0.4,0.6,0.8 --estimation iterative,direct,hold \
    --episodes 10 --seed 0 --label D3D --dataset "$dataset" --json "$out.json" "$@"
others=()
[ -f "docs/results/td3-$lower-drops.json" ] && others+=("docs/results/td3-$lower-drops.json")
$D3D plot "$out.json" "${others[@]}" --title "$env, $dataset: D3D vs frozen TD3 under frame drops" \
    --out "$out.png" --out "$out.svg"
