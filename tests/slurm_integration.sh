#!/usr/bin/env bash
# `benchmark.py run --launcher slurm` against live Slurm daemons: a one-node cluster on this
# machine (Debian's slurm-wlm and munge, installed if missing; run as root), a 4-run sweep with
# --wait, its four summaries, and a second call that finds them and submits nothing.
# The daemons run from a temporary folder (their own config, munge socket, ports, state) and
# are stopped on exit. Usage: tests/slurm_integration.sh   (PYTHON=... to pick the interpreter)
set -euo pipefail
cd "$(dirname "$0")/.."
python="${PYTHON:-python}"

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null; then
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurm-wlm munge
fi

work="$(mktemp -d)"
chmod 755 "$work"
pids=()
stop_daemons() {
    status=$?
    if [ "$status" -ne 0 ]; then
        for log in "$work"/slurmctld.log "$work"/slurmd.log "$work"/bench/sparse-cartpole/logs/*.log "$work"/bench/sparse-cartpole/slurm/submitit/*.err; do
            [ -f "$log" ] && { echo "=== $log"; tail -n 30 "$log"; }
        done
    fi
    scancel --me 2>/dev/null || true
    for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
    for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
    rm -rf "$work"
    exit "$status"
}
trap stop_daemons EXIT

# munge: a fresh key and a private socket, so that a munged already running is left alone
mkdir -m 700 "$work/munge"
dd if=/dev/urandom of="$work/munge/munge.key" bs=1024 count=1 status=none
chmod 400 "$work/munge/munge.key"
munged --foreground --force --key-file="$work/munge/munge.key" \
    --socket="$work/munge/munge.socket" --pid-file="$work/munge/munged.pid" \
    --log-file="$work/munge/munged.log" --seed-file="$work/munge/munged.seed" 2>/dev/null &
pids+=($!)

# this machine as the only node, by the name slurmd finds for it, reached over loopback
node_line="$(slurmd -C | head -n 1)"
node="${node_line#NodeName=}"
node="${node%% *}"
export SLURM_CONF="$work/slurm.conf"
cat >"$SLURM_CONF" <<EOF
ClusterName=deeps-test
SlurmctldHost=$node(127.0.0.1)
SlurmctldPort=16817
SlurmdPort=16818
SlurmUser=root
AuthType=auth/munge
AuthInfo=socket=$work/munge/munge.socket
CredType=cred/munge
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
SlurmctldLogFile=$work/slurmctld.log
SlurmdLogFile=$work/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
$node_line NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=debug Nodes=$node Default=YES MaxTime=INFINITE State=UP
EOF
mkdir -p "$work/state" "$work/spool"

for _ in $(seq 50); do [ -S "$work/munge/munge.socket" ] && break; sleep 0.2; done
slurmctld -D -i >"$work/slurmctld.out" 2>&1 &
pids+=($!)
slurmd -D -N "$node" >"$work/slurmd.out" 2>&1 &
pids+=($!)
for _ in $(seq 60); do
    state="$(sinfo --noheader --format=%T 2>/dev/null || true)"
    [ "$state" = idle ] && break
    sleep 1
done
[ "$state" = idle ] || { echo "the node did not come up: state '$state'"; exit 1; }

root="$work/bench"
sweep=(run --experiment sparse-cartpole --methods sac --noise-levels 0.0 1.0 --seeds 2
    --total-timesteps 300 --launcher slurm --slurm-time 10 --wait --root "$root")
start=$SECONDS
"$python" benchmark.py "${sweep[@]}"
echo "sweep: $((SECONDS - start)) s"

summaries=("$root"/sparse-cartpole/*/summary.json)
[ "${#summaries[@]}" -eq 4 ] || { echo "expected 4 summaries, found ${summaries[*]}"; exit 1; }
for summary in "${summaries[@]}"; do
    "$python" -c "import json, sys; assert json.load(open(sys.argv[1]))['args']['total_timesteps'] == 300" "$summary"
done
records=("$root"/sparse-cartpole/slurm/*.json)
[ "${#records[@]}" -eq 4 ] || { echo "expected 4 submission records, found ${records[*]}"; exit 1; }

again="$("$python" benchmark.py "${sweep[@]}")"
echo "$again"
grep -q "4 runs in the grid, 4 already finished, 0 queued or running, 0 to submit" <<<"$again"
grep -q "nothing to submit" <<<"$again"

# A run that Slurm requeues while it runs (as after a preemption) starts over in a clean folder.
name=sac__noise0.5__seed1__steps1200
long=(run --experiment sparse-cartpole --methods sac --noise-levels 0.5 --seeds 1
    --total-timesteps 1200 --launcher slurm --slurm-time 10 --root "$root")
"$python" benchmark.py "${long[@]}"
job_id="$("$python" -c "import json, sys; print(json.load(open(sys.argv[1]))['job_id'])" "$root/sparse-cartpole/slurm/$name.json")"
run_dir="$root/sparse-cartpole/$name"
for _ in $(seq 240); do compgen -G "$run_dir/events.out.tfevents.*" >/dev/null && break; sleep 0.5; done
touch "$run_dir/left-by-the-first-attempt"
scontrol requeue "$job_id"
# Slurm holds a requeued job back for a while; once it is pending again, let it start now
for _ in $(seq 60); do
    [ "$(squeue --noheader --array --jobs="$job_id" --format=%T)" = PENDING ] && break
    sleep 0.5
done
scontrol update JobId="$job_id" StartTime=now
start=$SECONDS
"$python" benchmark.py "${long[@]}" --wait
echo "requeued run: $((SECONDS - start)) s"
[ -f "$run_dir/summary.json" ] && [ ! -e "$run_dir/left-by-the-first-attempt" ]
events=("$run_dir"/events.out.tfevents.*)
[ "${#events[@]}" -eq 1 ] || { echo "expected one event file, found ${events[*]}"; exit 1; }
echo "slurm integration test passed"
