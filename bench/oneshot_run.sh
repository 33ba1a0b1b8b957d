#!/usr/bin/env bash
# One one-shot experiment: train the `cpu` preset with the given options, then run the
# paper's hold-out evaluation (accuracy, needle-agnostic baseline, switch test, retrieval).
#   bench/oneshot_run.sh OUT HOLDOUT ITERATIONS [needle train options...]
# e.g. bench/oneshot_run.sh bench/out/sim64 Distance_Tube,M20 2000 --needle-crop 6.4 --switch-pairs --similarity-gate
# Writes OUT/train.jsonl, OUT/report/ (report.md, metrics.json, pictures) and OUT/summary.txt.
set -euo pipefail
out=$1 holdout=$2 iters=$3
shift 3
data=${DATA:-datasets/generated/synth-s1}
bin=${NEEDLE:-target/release/needle}
mkdir -p "$out"
start=$(date +%s)
"$bin" --home "$out/home" train --preset cpu --iterations "$iters" --holdout "$holdout" \
    --data "$data" --json "$@" >"$out/train.jsonl" 2>"$out/train.err"
trained=$(date +%s)
model=$(ls -t "$out"/home/models/*.safetensors | head -1)
"$bin" --home "$out/home" eval --model "$model" --holdout "$holdout" --data "$data" \
    --report "$out/report" --max-queries 200 --json >"$out/eval.json" 2>"$out/eval.err"
{
    echo "options: $* ; holdout $holdout ; $iters iterations"
    echo "train $((trained - start)) s, eval $(($(date +%s) - trained)) s, $(date -u +%FT%TZ)"
    grep -E "accuracy|baseline|switch|retrieval|IoU|pickup" "$out/report/report.md" | head -40
} >"$out/summary.txt"
