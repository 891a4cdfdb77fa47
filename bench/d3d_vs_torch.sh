#!/usr/bin/env bash
# `d3d bench d3d` beside PyTorch on the same networks (bench/dd_unet_ref.py: train step of the
# paper and cpu presets at batch 32; one cpu-preset decision, 5 U-Net calls on the CFG pair;
# 10 episodes in one batch), at 1 and 2 threads, Hopper dims. Needs `make test-deps` (the
# full torch in .deps/pyref). Prints JSON lines.
#
#   bench/d3d_vs_torch.sh [ITERS]
set -euo pipefail
cd "$(dirname "$0")/.."
iters=${1:-10}
PY=.deps/pyref/bin/python
D3D=./target/release/d3d
cpu_net=(--dim 32 --dim-mults 1,2 --horizon 32 --inv-hidden 256)
for t in 1 2; do
    $D3D bench d3d --threads $t --iters "$iters" --json
    $PY bench/dd_unet_ref.py train-bench --threads $t --iters 3
    $PY bench/dd_unet_ref.py train-bench "${cpu_net[@]}" --threads $t --iters "$iters"
    $PY bench/dd_unet_ref.py decision-bench "${cpu_net[@]}" --threads $t --iters "$iters" --rows 2
    $PY bench/dd_unet_ref.py decision-bench "${cpu_net[@]}" --threads $t --iters "$iters" --rows 20
done
