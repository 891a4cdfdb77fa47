#!/usr/bin/env bash
# `make test-slurm`: d3d's Slurm runner against a real Slurm. Installs Debian's slurm-wlm and
# munge where they are missing (root; Debian's package registry), starts munged, slurmctld and
# slurmd as a one-node cluster on this host (a generated slurm.conf: no cgroups, no
# accounting), then:
#   1. runs sweeps/smoke.toml with the local runner and through `--runner slurm` (one array
#      task per cell), and checks that the two tables are the same;
#   2. submits a longer training cell, cancels its array task (`scancel`) after its first
#      checkpoint (its SIGTERM stops the trainer at a checkpoint of that step: a `stopped`
#      event), resubmits, and checks that the cell resumed from that checkpoint (its
#      training's start event in sweep.jsonl) and ends with results;
#   3. bad input: --runner slurm with no sbatch on PATH, a partition Slurm rejects, a --cell
#      not in the sweep: one line, exit 2, nothing submitted.
# Stops the daemons it started and removes its folder. Needs target/release/d3d (make build).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
D3D=$ROOT/target/release/d3d
[ -x "$D3D" ] || { echo "slurm_test: $D3D missing (make build)" >&2; exit 1; }

if ! command -v sbatch > /dev/null || ! command -v slurmctld > /dev/null || ! command -v munged > /dev/null; then
    [ "$(id -u)" = 0 ] || { echo "slurm_test: slurm-wlm and munge are not installed and this is not root" >&2; exit 1; }
    echo "slurm_test: installing slurm-wlm and munge (Debian)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurm-wlm munge > /dev/null
fi

T=$(mktemp -d /tmp/d3d-slurm.XXXXXX)
STARTED=()
cleanup() {
    for pidfile in "${STARTED[@]}"; do
        [ -f "$pidfile" ] && kill "$(cat "$pidfile")" 2> /dev/null || true
    done
    sleep 1
    rm -rf "$T"
}
trap cleanup EXIT

# munge: this test's own daemon, key and socket
mkdir -p "$T/munge"
dd if=/dev/urandom of="$T/munge/key" bs=1 count=1024 status=none
chmod 600 "$T/munge/key"
munged --force --key-file="$T/munge/key" --socket="$T/munge/socket" \
    --pid-file="$T/munge/pid" --log-file="$T/munge/log" --seed-file="$T/munge/seed"
STARTED+=("$T/munge/pid")

HOST=$(hostname -s)
CPUS=$(nproc)
MEM=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))
mkdir -p "$T/state" "$T/spool"
export SLURM_CONF=$T/slurm.conf
cat > "$SLURM_CONF" <<EOF
ClusterName=d3dtest
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$T/munge/socket
StateSaveLocation=$T/state
SlurmdSpoolDir=$T/spool
SlurmctldPidFile=$T/slurmctld.pid
SlurmdPidFile=$T/slurmd.pid
SlurmctldLogFile=$T/slurmctld.log
SlurmdLogFile=$T/slurmd.log
SlurmctldPort=16817
SlurmdPort=16818
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
MinJobAge=3600
NodeName=$HOST CPUs=$CPUS RealMemory=$MEM State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
slurmctld -c
STARTED+=("$T/slurmctld.pid")
slurmd
STARTED+=("$T/slurmd.pid")
for _ in $(seq 60); do
    grep -qE '^(idle|mixed|allocated)' <<< "$(sinfo -h -o '%T' 2> /dev/null)" && break
    sleep 1
done
grep -qE '^(idle|mixed|allocated)' <<< "$(sinfo -h -o '%T')" || {
    echo "slurm_test: the node did not come up" >&2
    tail -5 "$T/slurmctld.log" "$T/slurmd.log" >&2
    exit 1
}
echo "slurm_test: one-node cluster up ($HOST, $CPUS CPUs)"

fail() { echo "slurm_test: FAILED: $*" >&2; exit 1; }

# waits until none of our jobs is in the queue
wait_queue() {
    for _ in $(seq "${1:-600}"); do
        [ -z "$(squeue -h -o %i)" ] && return 0
        sleep 1
    done
    fail "jobs still queued: $(squeue -h)"
}

# --- 1. the same grid, local and Slurm -----------------------------------------------------
cd "$T"
"$D3D" collect --env Hopper-v4 --policy random --transitions 2000 --seed 0 --out data.hdf5 > /dev/null
# sweeps/smoke.toml with its `out` and dataset replaced
grid() {
    sed -e "s|^out = .*|out = \"$1\"|" -e 's|data/smoke-hopper-random.hdf5|data.hdf5|' \
        "$ROOT/sweeps/smoke.toml"
}
grid local > local.toml
grid slurm > slurm.toml
"$D3D" sweep --config local.toml > local.out
"$D3D" sweep --config slurm.toml --runner slurm --dry-run > script.txt
grep -q '^#SBATCH --array=0-6$' script.txt || fail "the dry run's script: $(cat script.txt)"
[ ! -e slurm/sweep.jsonl ] || fail "--dry-run submitted"
"$D3D" sweep --config slurm.toml --runner slurm --time 00:20:00 | tee submit.out
grep -q '^submitted job [0-9]*: 7 array tasks' submit.out || fail "submit: $(cat submit.out)"
# a second submit while the array is queued or running submits nothing again
"$D3D" sweep --config slurm.toml --runner slurm > again.out
grep -q 'nothing to submit\|^submitted' again.out || fail "resubmit: $(cat again.out)"
if grep -q '^submitted' again.out; then fail "a queued cell was submitted twice: $(cat again.out)"; fi
"$D3D" sweep --config slurm.toml --status > status-running.out
grep -qE '^(pending|running) ' status-running.out || fail "status while queued: $(cat status-running.out)"
wait_queue 900
"$D3D" sweep --config slurm.toml --status | tee status.out
grep -q '^7 cells: 7 done$' status.out || fail "status after the array: $(cat status.out)"
"$D3D" sweep --config slurm.toml --report > /dev/null
# the tables, without the header lines that name the sweep file
tables() { grep '^|' "$1/results.md"; }
diff <(tables local) <(tables slurm) || fail "the Slurm runner's table differs from the local one"
ls slurm/slurm/*_0.out > /dev/null || fail "no per-task Slurm output in slurm/slurm/"
echo "slurm_test: 1. local and Slurm tables agree ($(tables slurm | wc -l) lines)"

# --- 2. a cancelled array task resumes from its checkpoint ---------------------------------
cat > long.toml <<EOF
out = "long"
drop_rates = [0.0]
seeds = [0]
episodes = 1
[[tasks]]
env = "Hopper-v4"
datasets = { random = "data.hdf5" }
[[algos]]
label = "D3D"
algo = "d3d"
preset = "tiny"
steps = 4000
estimation = ["iterative"]
EOF
CELL=Hopper-v4/random/D3D/seed0
"$D3D" sweep --config long.toml --runner slurm > /dev/null
state=long/$CELL/run/state.json
for _ in $(seq 300); do [ -f "$state" ] && break; sleep 1; done
[ -f "$state" ] || fail "no checkpoint within 5 min"
scancel "$(squeue -h -o %i | head -1 | cut -d_ -f1)"
wait_queue 60
[ ! -f "long/$CELL/results.json" ] || fail "the cancelled cell finished before it was cancelled"
step=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["step"])' "$state")
# partial, or failed where the sweep process saw its trainer killed before it was killed itself;
# sacct can report the cancelled task as running for a moment after squeue has let it go. The
# table is read whole before grep: `grep -q` stops at its match, and under pipefail the status
# command's SIGPIPE on its next line would fail the check.
cell_status() { "$D3D" sweep --config long.toml --status; }
for _ in $(seq 30); do
    grep -qE "^(partial|failed) " <<< "$(cell_status)" && break
    sleep 1
done
status=$(cell_status)
grep -qE "^(partial|failed) " <<< "$status" || fail "cancelled cell: $status"
"$D3D" sweep --config long.toml --runner slurm > /dev/null
wait_queue 900
[ -f "long/$CELL/results.json" ] || fail "the resubmitted cell has no results: $(tail -3 long/$CELL/train.log)"
python3 - "$step" long/sweep.jsonl <<'PY' || fail "the resubmitted cell did not resume"
import json, sys
saved = int(sys.argv[1])
events = list(map(json.loads, open(sys.argv[2])))
starts = [e for e in events if e.get("event") == "start" and e.get("phase") == "train"]
last = starts[-1]
assert last["resume"] and last.get("from_step", 0) >= saved > 0, (saved, last)
# scancel's SIGTERM stops the trainer at a checkpoint of its own step: logged as stopped
stopped = [e for e in events if e.get("event") == "stopped"]
assert stopped and stopped[0]["phase"] == "train", stopped
print(f"slurm_test: 2. stopped by scancel at step {saved}, resumed from step {last['from_step']}")
PY

# --- 3. bad input ----------------------------------------------------------------------------
one_line() {  # what, expected text: the command exits 2 with one stderr line holding it
    local err rc=0
    err=$("${@:3}" 2>&1 > /dev/null) || rc=$?
    [ "$rc" = 2 ] || fail "$1: exit $rc, not 2: $err"
    [ "$(printf '%s\n' "$err" | wc -l)" = 1 ] || fail "$1: not one line: $err"
    printf '%s' "$err" | grep -q -- "$2" || fail "$1: \`$2\` not in: $err"
}
n_submits() { cat "$1/sweep.jsonl" 2> /dev/null | grep -c '"event":"submit"' || true; }
before=$(n_submits long)
grid bad > bad.toml
one_line "no sbatch" "sbatch\` is not on PATH" env PATH=/nonexistent "$D3D" sweep --config bad.toml --runner slurm
one_line "bad partition" "sbatch refused" "$D3D" sweep --config bad.toml --runner slurm --partition nosuchpart
one_line "bad cell" "--cell nope: not a cell of sweep file" "$D3D" sweep --config long.toml --cell nope
[ "$(n_submits bad)" = 0 ] || fail "a refused submission was recorded"
[ "$(n_submits long)" = "$before" ] || fail "a bad --cell submitted"
echo "slurm_test: 3. bad input: one line, exit 2, nothing submitted"
echo "slurm_test: passed"
