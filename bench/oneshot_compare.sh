#!/usr/bin/env bash
# The compare method's figures (issue 16), beside the paper's gated network, with the
# controls `needle eval` reports (needle shuffle, colour-histogram matcher, oracle
# candidates, same instance, Wilson intervals). Writes one JSON report per line of the
# table under $OUT and prints the headline figures (BENCHMARKS.md, "One-shot: compare").
#
#   bench/oneshot_compare.sh MODEL [PAPER_MODEL]
#
# MODEL: the compare model file; PAPER_MODEL: the paper's network to set beside it. The
# evaluation sets are rendered here, from seeds training never uses: unseen procedural
# kinds p03700-p03999 (the bundled model's --holdout-kinds) and RoboCup@Work scenes for
# the paper's hold-out pairs.
set -euo pipefail
MODEL=${1:?usage: bench/oneshot_compare.sh MODEL [PAPER_MODEL]}
PAPER=${2:-}
NEEDLE=${NEEDLE:-target/release/needle}
DATA=${DATA:-bench/results/oneshot-data}
OUT=${OUT:-bench/results/oneshot-$(date +%F)}
mkdir -p "$DATA" "$OUT"
[ -f "$DATA/unseen/dataset.json" ] || "$NEEDLE" synth --out "$DATA/unseen" --episodes 150 \
  --kinds procedural --only-kinds p03700-p03999 --width 256 --height 192 --no-depth --seed 101
[ -f "$DATA/robocup/dataset.json" ] || "$NEEDLE" synth --out "$DATA/robocup" --scenes 1000 \
  --width 256 --height 192 --no-depth --seed 1

run() { # name model data [flags...]
  local name=$1 model=$2 data=$3
  shift 3
  "$NEEDLE" --home "$OUT/home" eval --model "$model" --data "$data" --json "$@" > "$OUT/$name.json"
  python3 - "$OUT/$name.json" "$name" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
o = r["one_shot"]
ctl = ", ".join(f"{c['control']} {c['accuracy']:.3f}" for c in r.get("controls", []))
print(f"{sys.argv[2]}: {o['queries']} queries, accuracy {o['accuracy']:.3f} "
      f"[{o['accuracy_ci95'][0]:.3f}, {o['accuracy_ci95'][1]:.3f}], "
      f"baseline {o['baseline_accuracy']:.3f}, switch {r['switch'].get('share') or 0:.3f}, "
      f"pickup success {o['pickup_success']:.3f}; {ctl}")
PY
}

pairs="Distance_Tube,M20 Axis,Bearing_Box F20_20_G,R20"
run compare-unseen "$MODEL" "$DATA/unseen" --max-queries 400
for pair in $pairs; do
  run "compare-${pair/,/+}" "$MODEL" "$DATA/robocup" --holdout "$pair" --max-queries 150
done
if [ -n "$PAPER" ]; then
  run paper-unseen "$PAPER" "$DATA/unseen" --max-queries 400 --step0
  for pair in $pairs; do
    run "paper-${pair/,/+}" "$PAPER" "$DATA/robocup" --holdout "$pair" --max-queries 150
  done
fi
echo "reports in $OUT"
