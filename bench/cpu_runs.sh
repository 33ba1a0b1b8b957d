#!/usr/bin/env bash
# The cpu preset's measured training runs: 4000 iterations of tasks 1-4 (time, peak memory,
# learning curves every 500 iterations), then the ablation's other two configurations.
#   bench/cpu_runs.sh DATA_DIR OUT_DIR [NEEDLE_BIN] [ABLATION_ITERATIONS]
set -euo pipefail
data=${1:-datasets/generated/synth-s1}; out=${2:-bench/out/cpu}; bin=${3:-target/release/needle}
abl=${4:-2000}
mkdir -p "$out"
run() { # name iterations tasks [extra...]
  local name=$1 iters=$2 tasks=$3; shift 3
  rm -rf "$out/home-$name"
  /usr/bin/time -v -o "$out/$name.time" "$bin" --home "$out/home-$name" train --preset cpu \
    --iterations "$iters" --tasks "$tasks" --data "$data" --json "$@" > "$out/$name.jsonl"
  grep -E "Elapsed|Maximum resident" "$out/$name.time"
}
run tasks-1-4 4000 1-4 --eval-every 500
run tasks-1 "$abl" 1
run tasks-1-3 "$abl" 1-3
