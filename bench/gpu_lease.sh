#!/usr/bin/env bash
# Issue 29: GPU results that survive short leases. Train on the lent machine call by call, bring every call's newest
# checkpoint back, evaluate here (docs/results.md, "GPU leases: ready commands"). The logic is bench/gpu_lease.py.
#
# Here, once:   bash bench/gpu_lease.sh stage configs/cpu_multi.yaml [key=value ...]
#               packs under .gpulease/ (git-ignored) the train split's demos, the text encoder's features of their
#               instructions and the run's config; makes the run directory here; prints the staged size and the call.
# Device call:  run(command="bash bench/gpu_lease.sh train 9", carry=[".gpulease"], timeout_s=600)
#               the same command for a fresh or a warm machine: it resumes from the newer of the checkpoint this machine
#               kept and the one carried back, trains until 9 minutes after the call began (less a margin), and leaves in
#               $OUT last.safetensors, best.safetensors, metrics.csv, summary.json and train.log (every periodic
#               checkpoint is copied there at once, so a call killed at its limit still returns one). Needs no warp-lang,
#               newton or text model: the kernels fall back to torch (MGWARP_KERNELS=auto; set torch to be sure).
# Here, after:  bash bench/gpu_lease.sh land FILES_AT      (the reply's files_at folder)
#               mg eval RUN                                 (deterministic, on this machine's Warp and Newton)
#               bash bench/gpu_lease.sh status              (steps done, leases so far, the next call)
# Environment (device): LEASE_HOME (~/lease), LEASE_DEVICE (auto), LEASE_OVERRIDES (e.g. "train.workers=4"), LEASE_STEPS
# (stop after N more steps; tests), LEASE_MARGIN_S (40), PYTHON (python). LEASE_STAGE (.gpulease) on both sides.
set -uo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(dirname "$here")
py=${PYTHON:-python}
cmd=${1:-}
case $cmd in
  stage|land|status) shift; exec "$py" "$here/gpu_lease.py" "$cmd" "$@" ;;
  train)
    export LEASE_T0=${LEASE_T0:-$(date +%s)}
    minutes=${2:?usage: bash bench/gpu_lease.sh train MINUTES}
    out=${OUT:-/tmp/lease-out}
    home=${LEASE_HOME:-$HOME/lease}
    mkdir -p "$out" "$home"
    export OUT=$out LEASE_HOME=$home
    cd "$repo"
    source bench/gpu_env.sh  # mgwarp's package layout under $HOME/pkg (no install on the device) + offline Hugging Face
    log=$home/train_$(date +%s).log
    # the trainer stops itself at the deadline (MINUTES after the call began less LEASE_MARGIN_S, gpu_lease.py); SIGINT
    # 10 s before MINUTES is the backstop (a checkpoint after the current step), SIGKILL 30 s later the last resort: with
    # `train 9` in a 600 s call everything has ended by 560 s
    limit=$(awk -v m="$minutes" 'BEGIN { x = int(m * 60 - 10); print (x < 5 ? 5 : x) }')
    timeout -s INT -k 30 "$limit" "$py" "$here/gpu_lease.py" train "$minutes" > "$log" 2>&1
    rc=$?
    tail -c 60000 "$log" | tr '\r' '\n' | grep -v '^\s*$' > "$out/train.log"
    echo "== train.log (its last 60 kB are in \$OUT/train.log)"
    grep -v '^lease summary' "$out/train.log" | tail -n 25
    nvidia-smi --query-gpu=name,memory.used,utilization.gpu --format=csv,noheader 2>/dev/null
    echo "rc=$rc; \$OUT: $(ls "$out" | tr '\n' ' ')"
    grep '^lease summary' "$out/train.log" | tail -n 1
    exit $rc ;;
  *) echo "usage: bash bench/gpu_lease.sh stage EXP [key=value ...] | train MINUTES | land DIR | status"; exit 2 ;;
esac
