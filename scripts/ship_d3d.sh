#!/usr/bin/env bash
# Copies what evaluation needs from a D3D run folder (config.toml, model.json with the fitted
# normalizer, model.safetensors with the trained and EMA weights; not the optimizer state) to a
# shipped folder, e.g. policies/Hopper-v4/d3d-cpu, which `d3d eval --run DIR` takes as a run.
#
#   scripts/ship_d3d.sh RUN_DIR DEST_DIR
set -euo pipefail
cd "$(dirname "$0")/.."
run=$1
dest=$2
mkdir -p "$dest"
for f in config.toml model.json model.safetensors; do
    cp "$run/$f" "$dest/$f.tmp"
    mv "$dest/$f.tmp" "$dest/$f"
done
du -sh "$dest"
