#!/usr/bin/env bash
# One split of navagent-gpu on Slurm: a job array with one shard per task, then a merge job
# that starts once every task has succeeded (README, "Sweeps on a cluster").
#
# Submit from the repository (or any folder holding weights/) on the login node:
#   SHARDS=8 OUT_DIR=$SCRATCH/m2s-unseen-dev \
#   RUN_ARGS="--data-dir /data/datasets --dataset map2seq --scenario unseen --split dev" \
#       bash deploy/slurm/run_split.sbatch
# That submits this same script twice: `sbatch --array=0-7` (each task runs
# `run --shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT --resume`, so a requeued or
# preempted task keeps its finished episodes) and `sbatch --dependency=afterok:<array>` with
# MODE=merge (`merge` refuses missing or foreign shards, writes OUT_DIR/trajectories.jsonl and
# OUT_DIR/metrics.json and prints TC/SPD/KPA as `eval` does).
#
# Environment: SHARDS (submit only), OUT_DIR, RUN_ARGS (split on spaces; no quoting), NAVAGENT
# (the binary, default navagent-gpu on PATH or target/release/navagent-gpu), GPU_ARGS (sbatch
# flags of the array tasks, default --gres=gpu:1), MODE (shard|merge; set by the submit step).
#SBATCH --job-name=navagent-split
#SBATCH --cpus-per-task=4
#SBATCH --mem=16G
#SBATCH --time=08:00:00
#SBATCH --output=navagent-split-%A_%a.log
set -euo pipefail

# In a batch job the script runs from Slurm's spool folder: work from where it was submitted.
cd "${SLURM_SUBMIT_DIR:-$PWD}"

if [ -z "${NAVAGENT:-}" ]; then
    if command -v navagent-gpu >/dev/null 2>&1; then
        NAVAGENT=navagent-gpu
    else
        NAVAGENT=target/release/navagent-gpu
    fi
fi
: "${OUT_DIR:?set OUT_DIR to a folder every node can write (the shards and the merged file go there)}"
read -r -a run_args <<< "${RUN_ARGS:-}"

mode=${MODE:-}
if [ -z "$mode" ]; then
    if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then mode=shard; else mode=submit; fi
fi

case "$mode" in
submit)
    : "${SHARDS:?set SHARDS to the number of shards (array tasks)}"
    mkdir -p "$OUT_DIR"
    read -r -a gpu_args <<< "${GPU_ARGS:---gres=gpu:1}"
    array=$(sbatch --parsable --array="0-$((SHARDS - 1))" "${gpu_args[@]}" \
        --export=ALL,MODE=shard "$0")
    array=${array%%;*}
    merge=$(sbatch --parsable --dependency="afterok:$array" --job-name=navagent-merge \
        --export=ALL,MODE=merge,SHARDS="$SHARDS" "$0")
    echo "submitted shards as job array $array and the merge as job ${merge%%;*}"
    ;;
shard)
    : "${SLURM_ARRAY_TASK_ID:?shard mode runs inside a Slurm array task}"
    : "${SLURM_ARRAY_TASK_COUNT:?SLURM_ARRAY_TASK_COUNT is unset (Slurm sets it for arrays)}"
    k=$((SLURM_ARRAY_TASK_ID - ${SLURM_ARRAY_TASK_MIN:-0}))
    n=$SLURM_ARRAY_TASK_COUNT
    mkdir -p "$OUT_DIR"
    "$NAVAGENT" run "${run_args[@]}" --shard "$k/$n" --resume --quiet \
        --out "$OUT_DIR/shard-$k-of-$n.jsonl"
    ;;
merge)
    n=${SHARDS:-${SLURM_ARRAY_TASK_COUNT:-}}
    : "${n:?set SHARDS to the number of shards to merge}"
    parts=()
    for ((k = 0; k < n; k++)); do parts+=("$OUT_DIR/shard-$k-of-$n.jsonl"); done
    "$NAVAGENT" merge --out "$OUT_DIR/trajectories.jsonl" \
        --metrics-out "$OUT_DIR/metrics.json" "${parts[@]}"
    ;;
*)
    echo "run_split.sbatch: MODE=$mode is not submit, shard or merge" >&2
    exit 2
    ;;
esac
