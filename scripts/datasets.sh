#!/usr/bin/env bash
# Makes d3d's own D4RL-layout datasets from the shipped policies and writes the table in
# docs/datasets.md from `d3d dataset info` (so the doc and the files agree by construction).
# Datasets go to data/ (ignored by git; regenerate with this script).
#
#   scripts/datasets.sh Hopper-v4 [AdroitHandDoor-v2 ...]
#   (default: every env with policies/ENV/, then the four AdroitHand*-v2)
#
# Locomotion levels, as D4RL's: expert (1M transitions of the TD3 expert policy), medium (1M of
# the medium checkpoint of the same run), medium-expert (the two concatenated, 2M).
# Adroit levels, D4RL's recipe with the DAPG experts (policies/adroit-dapg/): expert (5000
# episodes of the sampled DAPG action: 1M transitions, pen 500k); cloned (half the expert's
# size of rollouts of a BC policy trained on 25 demonstration episodes, then those episodes
# repeated for the other half; D4RL had 25 human demonstrations, we have none and use 25
# episodes of the DAPG policy, seed 1000). The demonstrations and the BC run are kept as
# data/<env>-demos.hdf5 and runs/bc-<env>-demos/.
# LEVELS="cloned" (or "expert medium", ...) makes only those levels of each env, so two levels
# of one task can be made side by side; a level the env does not have is an error.
# THREADS=1 passes `--threads 1` to collect (beside other busy jobs; the arrays are the same).
# NOISE=σ collects the locomotion levels with Gaussian action noise σ (a fraction of the action
# half-range, `d3d collect --noise`) as data/<env>-<level>-noise<σ>.hdf5, rows `<level>-noise<σ>`:
# D4RL's MuJoCo data sample their SAC policies' actions, where the plain levels act
# deterministically (docs/datasets.md, "Action noise"). Adroit levels ignore it.
set -euo pipefail
cd "$(dirname "$0")/.."
D3D=./target/release/d3d
N=${N:-1000000}
SEED=${SEED:-0}
# Adroit: expert episodes and demonstration episodes (D4RL: 5000 and 25); BC_STEPS overrides
# the BC run's steps (its `cpu` preset: 100k); small values make a smoke run
EPISODES=${EPISODES:-5000}
DEMOS=${DEMOS:-25}
NOISE=${NOISE:-}
bc_steps=()
if [ -n "${BC_STEPS:-}" ]; then bc_steps=(--steps "$BC_STEPS"); fi
mkdir -p data docs
envs=("$@")
if [ ${#envs[@]} -eq 0 ]; then
    for d in policies/*/; do [ -e "$d/expert.safetensors" ] && envs+=("$(basename "$d")"); done
    envs+=(AdroitHandDoor-v2 AdroitHandPen-v2 AdroitHandRelocate-v2 AdroitHandHammer-v2)
fi
# this run's rows (one file per run, so runs side by side keep their own)
rows=data/datasets_rows.$$.tsv
: > "$rows.new"
for env in "${envs[@]}"; do
    lower=$(echo "$env" | tr 'A-Z' 'a-z')
    extra=()
    if [ "${env%%-*}" = Ant ]; then extra=(--use-contact-forces true); fi
    threads=()
    if [ -n "${THREADS:-}" ]; then threads=(--threads "$THREADS"); fi
    levels=(expert medium medium-expert)
    case $env in AdroitHand*) levels=(expert cloned) ;; esac
    if [ -n "${LEVELS:-}" ]; then
        for want in $LEVELS; do
            case " ${levels[*]} " in
                *" $want "*) ;;
                *) echo "LEVELS: $env has no level \`$want\` (it has: ${levels[*]})" >&2; exit 2 ;;
            esac
        done
        read -r -a levels <<< "$LEVELS"
    fi
    # Adroit: 5000 episodes (200 steps, pen 100), and 25 of them as the demonstrations
    limit=200
    case $env in AdroitHandPen*) limit=100 ;; esac
    # locomotion under NOISE: its own files and rows
    suffix="" noise=""
    if [ -n "$NOISE" ] && [ "${env#AdroitHand}" = "$env" ]; then
        suffix=-noise$NOISE noise=" --noise $NOISE"
    fi
    for level in "${levels[@]}"; do
        out=data/$lower-$level$suffix.hdf5
        start=$(date +%s)
        if [ "${env#AdroitHand}" != "$env" ] && [ $level = expert ]; then
            cmd="d3d collect --env $env --policy dapg-sample --transitions $((EPISODES * limit)) --seed $SEED --out $out"
        elif [ $level = cloned ]; then
            demos=data/$lower-demos.hdf5
            bc=runs/bc-$lower-demos
            $D3D collect --env "$env" --policy dapg-sample --transitions $((DEMOS * limit)) --seed 1000 --out "$demos" "${threads[@]}"
            resume=()
            if [ -e "$bc/config.toml" ]; then resume=(--resume); fi
            $D3D train --algo bc --env "$env" --dataset "$demos" --preset cpu --seed 0 --out "$bc" "${resume[@]}" "${bc_steps[@]}" "${threads[@]}"
            cmd="d3d collect --env $env --mix $bc/policy.safetensors,dataset:$demos --transitions $((EPISODES * limit / 2)) --seed $SEED --out $out"
        elif [ $level = medium-expert ]; then
            cmd="d3d collect --env $env --mix medium,expert --transitions $N --seed $SEED${noise} ${extra[*]} --out $out"
        else
            cmd="d3d collect --env $env --policy $level --transitions $N --seed $SEED${noise} ${extra[*]} --out $out"
        fi
        $D3D ${cmd#d3d } "${threads[@]}"
        secs=$(( $(date +%s) - start ))
        info=$($D3D dataset info "$out" --env "$env" --json)
        printf '%s\t%s\t%s\t%s\t%s\n' "$env" "$level$suffix" "$info" "$cmd" "$secs" >> "$rows.new"
    done
done
mv "$rows.new" "$rows"
# the rows of these (env, level) pairs in the table between the markers of docs/datasets.md
# are replaced; other rows and the rest of the file are kept
# (under a lock: runs side by side update the table one at a time)
flock data/.datasets.lock python3 - "$rows" <<'PY'
import json, sys
rows = [l.rstrip("\n").split("\t") for l in open(sys.argv[1]) if l.strip()]
table = ["| env | level | transitions | episodes | return mean ± std | normalized | success | collect time | command |",
         "|---|---|---|---|---|---|---|---|---|"]
for env, level, info, cmd, secs in rows:
    d = json.loads(info)
    success = f"{100 * d['success_rate']:.1f}%" if d.get("success_rate") is not None else "–"
    table.append(f"| {env} | {level} | {d['transitions']:,} | {d['episodes']:,} | "
                 f"{d['return_mean']:.1f} ± {d['return_std']:.1f} | {d['normalized_score']:.1f} | "
                 f"{success} | {secs} s | `{cmd}` |")
begin, end = "<!-- datasets:begin (scripts/datasets.sh) -->", "<!-- datasets:end -->"
try:
    doc = open("docs/datasets.md").read()
except FileNotFoundError:
    doc = "# d3d's own datasets\n\n" + begin + "\n" + end + "\n"
if begin not in doc or end not in doc:
    sys.exit("docs/datasets.md: the table markers are missing; add\n" + begin + "\n" + end)
head, rest = doc.split(begin, 1)
old, tail = rest.split(end, 1)
# rows of (env, level) pairs this run did not make are kept
made = {(r[0], r[1]) for r in rows}
def key(line):
    cells = line.split("|")
    return (cells[1].strip(), cells[2].strip())
kept = [l for l in old.strip().splitlines()[2:] if key(l) not in made]
# rows written before the success column get one
def with_success(line):
    cells = [c.strip() for c in line.strip().strip("|").split("|")]
    if len(cells) == 8:
        cells.insert(6, "–")
    return "| " + " | ".join(cells) + " |"
kept = [with_success(l) for l in kept]
table = table[:2] + sorted(kept + table[2:], key=lambda l: key(l)[0])
open("docs/datasets.md", "w").write(head + begin + "\n" + "\n".join(table) + "\n" + end + tail)
print("\n".join(table))
PY
rm -f "$rows"
