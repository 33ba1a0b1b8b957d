#!/usr/bin/env bash
# The frozen backbone's forward side by side with PyTorch in one run: needle (its fast
# kernels, and candle's pass unless CANDLE=0) then bench/peer_backbone.py (fp32, batch-norm
# folded, channels-last), on 8 x 128², 1 x 128² and 8 x 96² crops, the same thread count;
# prints each needle / PyTorch ratio (target <= 0.7) and the CPU's flags.
#
# Usage: bench/backbone.sh        Env: THREADS (2), RUNS (15), CANDLE (1), PYTHON (python3)
# (`needle bench --backbone --peer PYTHON` does the same from the binary.)
set -euo pipefail
cd "$(dirname "$0")/.."
THREADS=${THREADS:-2}; RUNS=${RUNS:-15}; CANDLE=${CANDLE:-1}; PYTHON=${PYTHON:-python3}
export RAYON_NUM_THREADS=$THREADS OMP_NUM_THREADS=$THREADS
cargo test --release --lib --no-run -q 2>/dev/null
out=$(mktemp); trap 'rm -f "$out"' EXIT
echo "# $(date -u +%FT%TZ) $(uname -n), $(env -u OMP_NUM_THREADS nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "# CPU flags: $(grep -o 'avx2\|fma\|avx512f\|amx_tile' /proc/cpuinfo | sort -u | xargs), $THREADS threads, $RUNS runs (median, min)"
NEEDLE_BENCH_RUNS=$RUNS NEEDLE_BENCH_CANDLE=$CANDLE cargo test --release --lib \
  model::backbone::tests::bench_backbone -- --ignored --nocapture 2>/dev/null \
  | grep -o 'BACKBONE.*' | cut -d' ' -f2- | tee -a "$out"
"$PYTHON" bench/peer_backbone.py --json --threads "$THREADS" --runs "$RUNS" | tee -a "$out"
python3 - "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
peer = {(r["batch"], r["size"]): r for r in rows if r["path"] == "pytorch"}
print(f"{'path':<12} {'work':<12} {'median ms':>10} {'min ms':>8} {'GFLOP/s':>8} {'/ pytorch':>10}")
for r in rows:
    p = peer.get((r["batch"], r["size"]))
    ratio = f"{r['median_ms'] / p['median_ms']:.2f}" if p and r["path"] != "pytorch" else ""
    work = f"{r['batch']} x {r['size']}²"
    print(f"{r['path']:<12} {work:<12} {r['median_ms']:>10.2f} {r['min_ms']:>8.2f} {r['gflops']:>8.1f} {ratio:>10}")
PY
