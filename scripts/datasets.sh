#!/usr/bin/env bash
# Makes d3d's own D4RL-layout datasets from the shipped TD3 policies and writes the table in
# docs/datasets.md from `d3d dataset info` (so the doc and the files agree by construction).
# Datasets go to data/ (ignored by git; regenerate with this script).
#
#   scripts/datasets.sh Hopper-v4 [Walker2d-v4 ...]     (default: every env with policies/ENV/)
#
# Levels, as D4RL's: expert (1M transitions of the expert policy), medium (1M of the medium
# checkpoint of the same run), medium-expert (the two concatenated, 2M).
# THREADS=1 passes `--threads 1` to collect (beside other busy jobs; the arrays are the same).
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
    threads=()
    if [ -n "${THREADS:-}" ]; then threads=(--threads "$THREADS"); fi
    for level in expert medium medium-expert; do
        out=data/$lower-$level.hdf5
        if [ $level = medium-expert ]; then
            cmd="d3d collect --env $env --mix medium,expert --transitions $N --seed $SEED ${extra[*]} --out $out"
        else
            cmd="d3d collect --env $env --policy $level --transitions $N --seed $SEED ${extra[*]} --out $out"
        fi
        start=$(date +%s)
        $D3D ${cmd#d3d } "${threads[@]}"
        secs=$(( $(date +%s) - start ))
        info=$($D3D dataset info "$out" --env "$env" --json)
        printf '%s\t%s\t%s\t%s\t%s\n' "$env" "$level" "$info" "$cmd" "$secs" >> "$rows.new"
    done
done
mv "$rows.new" "$rows"
# the rows of these envs in the table between the markers of docs/datasets.md are replaced;
# other envs' rows and the rest of the file are kept
python3 - "$rows" <<'PY'
import json, sys
rows = [l.rstrip("\n").split("\t") for l in open(sys.argv[1]) if l.strip()]
table = ["| env | level | transitions | episodes | return mean ± std | normalized | collect time | command |",
         "|---|---|---|---|---|---|---|---|"]
for env, level, info, cmd, secs in rows:
    d = json.loads(info)
    table.append(f"| {env} | {level} | {d['transitions']:,} | {d['episodes']:,} | "
                 f"{d['return_mean']:.1f} ± {d['return_std']:.1f} | {d['normalized_score']:.1f} | {secs} s | `{cmd}` |")
begin, end = "<!-- datasets:begin (scripts/datasets.sh) -->", "<!-- datasets:end -->"
try:
    doc = open("docs/datasets.md").read()
except FileNotFoundError:
    doc = "# d3d's own datasets\n\n" + begin + "\n" + end + "\n"
if begin not in doc or end not in doc:
    sys.exit("docs/datasets.md: the table markers are missing; add\n" + begin + "\n" + end)
head, rest = doc.split(begin, 1)
old, tail = rest.split(end, 1)
# rows of envs this run did not make are kept
made = {r[0] for r in rows}
kept = [l for l in old.strip().splitlines()[2:] if l.split("|")[1].strip() not in made]
table = table[:2] + sorted(kept + table[2:], key=lambda l: l.split("|")[1].strip())
open("docs/datasets.md", "w").write(head + begin + "\n" + "\n".join(table) + "\n" + end + tail)
print("\n".join(table))
PY
