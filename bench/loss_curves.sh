#!/usr/bin/env bash
# Trains the paper's ablation (--tasks 1, 1-3, 1-4) on a synthetic dataset and keeps each
# run's event log, for the loss-curve plot (needle plot-losses). Usage:
#   bench/loss_curves.sh PRESET ITERATIONS DATA_DIR OUT_DIR [NEEDLE_BIN]
set -euo pipefail
preset=${1:-tiny}; iters=${2:-1500}; data=${3:-datasets/generated/synth-s1}; out=${4:-bench/out/curves-$preset}
bin=${5:-target/release/needle}
mkdir -p "$out"
for tasks in 1 1-3 1-4; do
  home="$out/home-$tasks"
  rm -rf "$home"
  start=$(date +%s)
  "$bin" --home "$home" train --preset "$preset" --iterations "$iters" --tasks "$tasks" \
      --data "$data" --checkpoint-every "$iters" --json > "$out/tasks-$tasks.jsonl"
  echo "tasks $tasks: $(( $(date +%s) - start )) s"
done
