#!/usr/bin/env bash
# Makes d3d's own D4RL-layout datasets from the shipped TD3 policies and writes the table in
# docs/datasets.md from `d3d dataset info` (so the doc and the files agree by construction).
# Datasets go to data/ (ignored by git; regenerate with this script).
#
#   scripts/datasets.sh Hopper-v4 [Walker2d-v4 ...]     (default: every env with policies/ENV/)
#
# Levels, as D4RL's: expert (1M transitions of the expert policy), medium (1M of the medium
# checkpoint of the same run), medium-expert (the two concatenated, 2M).
set -euo pipefail
cd "$(dirname "$0")/.."
D3D=./target/release/d3d
N=${N:-1000000}
SEED=${SEED:-0}
mkdir -p data docs
envs=("$@")
if [ ${#envs[@]} -eq 0 ]; then
    for d in policies/*/; do [ -e "$d/expert.safetensors" ] && envs+=("$(basename "$d")"); done
fi
rows=data/datasets_rows.tsv
: > "$rows.new"
for env in "${envs[@]}"; do
    lower=$(echo "$env" | tr 'A-Z' 'a-z')
    extra=()
    if [ "${env%%-*}" = Ant ]; then extra=(--use-contact-forces true); fi
    for level in expert medium medium-expert; do
        out=data/$lower-$level.hdf5
        if [ $level = medium-expert ]; then
            cmd="d3d collect --env $env --mix medium,expert --transitions $N --seed $SEED ${extra[*]} --out $out"
        else
            cmd="d3d collect --env $env --policy $level --transitions $N --seed $SEED ${extra[*]} --out $out"
        fi
        start=$(date +%s)
        $D3D ${cmd#d3d }
        secs=$(( $(date +%s) - start ))
        info=$($D3D dataset info "$out" --env "$env" --json)
        printf '%s\t%s\t%s\t%s\t%s\n' "$env" "$level" "$info" "$cmd" "$secs" >> "$rows.new"
    done
done
mv "$rows.new" "$rows"
python3 - "$rows" <<'PY'
import json, sys
rows = [l.rstrip("\n").split("\t") for l in open(sys.argv[1]) if l.strip()]
out = ["# d3d's own datasets", "",
       "Made by `scripts/datasets.sh` from the shipped TD3 policies (`policies/ENV/`), D4RL layout",
       "(observations, actions, rewards, terminals, timeouts, next_observations, infos/qpos,",
       "infos/qvel, metadata). The numbers are `d3d dataset info FILE --env ENV --json`; the files",
       "are not committed (regenerate with the command; same seed, identical arrays).", "",
       "| env | level | transitions | episodes | return mean ± std | normalized | collect time | command |",
       "|---|---|---|---|---|---|---|---|"]
for env, level, info, cmd, secs in rows:
    d = json.loads(info)
    out.append(f"| {env} | {level} | {d['transitions']:,} | {d['episodes']:,} | "
               f"{d['return_mean']:.1f} ± {d['return_std']:.1f} | {d['normalized_score']:.1f} | {secs} s | `{cmd}` |")
open("docs/datasets.md", "w").write("\n".join(out) + "\n")
print("\n".join(out))
PY
