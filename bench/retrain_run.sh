#!/usr/bin/env bash
# One re-training experiment: train the `cpu` preset on all classes (the fixed-seed 4:1
# split keeps 1/5 of the images back), with learning curves every 500 iterations, then
# evaluate on that fifth.
#   bench/retrain_run.sh OUT ITERATIONS [needle train options...]
set -euo pipefail
out=$1 iters=$2
shift 2
data=${DATA:-datasets/generated/synth-s1}
bin=${NEEDLE:-target/release/needle}
mkdir -p "$out"
start=$(date +%s)
"$bin" --home "$out/home" train --preset cpu --iterations "$iters" --data "$data" \
    --eval-every 500 --json "$@" >"$out/train.jsonl" 2>"$out/train.err"
trained=$(date +%s)
model=$(ls -t "$out"/home/models/*.safetensors | head -1)
"$bin" --home "$out/home" eval --model "$model" --data "$data" --report "$out/report" \
    --max-queries 200 --json >"$out/eval.json" 2>"$out/eval.err"
{
    echo "options: $* ; all classes ; $iters iterations"
    echo "train $((trained - start)) s, eval $(($(date +%s) - trained)) s, $(date -u +%FT%TZ)"
    grep -E "accuracy|baseline|switch|retrieval|IoU|pickup" "$out/report/report.md" | head -40
} >"$out/summary.txt"
