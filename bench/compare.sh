#!/usr/bin/env bash
# Runs the benchmark stack side by side in one run: needle's kernels, candle's stock ops
# (unless STOCK=0) and PyTorch (bench/peer_pytorch.py), same net, sizes, batch and threads,
# then prints the ratios (needle / PyTorch; <= 1.0 means needle is at least as fast), against
# PyTorch in fp32 and under bf16 autocast (the peer runs with --precision both).
#
# Usage: bench/compare.sh [WIDTH [H W [BATCH [ITERS]]]]    (defaults 0.125 192 256 6 5)
# Env: THREADS (2), STOCK (1: also time candle's stock ops; slow), ROUNDS (1: alternate the
# implementations this many times, to see the noise of a shared machine), FP32 (1: on an AMX
# CPU also time needle with NEEDLE_AMX=0, all fp32, as "needle-kernels" beside "needle-amx").
set -euo pipefail
cd "$(dirname "$0")/.."
WIDTH=${1:-0.125}; H=${2:-192}; W=${3:-256}; BATCH=${4:-6}; ITERS=${5:-5}
THREADS=${THREADS:-2}; STOCK=${STOCK:-1}; ROUNDS=${ROUNDS:-1}; FP32=${FP32:-1}
export RAYON_NUM_THREADS=$THREADS OMP_NUM_THREADS=$THREADS
export NEEDLE_BENCH_WIDTH=$WIDTH NEEDLE_BENCH_H=$H NEEDLE_BENCH_W=$W
export NEEDLE_BENCH_BATCH=$BATCH NEEDLE_BENCH_ITERS=$ITERS
cargo test --release --lib --no-run -q 2>/dev/null
out=$(mktemp); trap 'rm -f "$out"' EXIT
echo "# $(date -u +%FT%TZ) $(uname -n), $(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "# width $WIDTH, ${W}x${H}, batch $BATCH, $ITERS iterations (median), $THREADS threads"
cargo test --release --lib kernels::bench::runs::ceiling -- --ignored --nocapture 2>/dev/null \
  | grep -o 'CEILING.*' | tee -a "$out"
for _ in $(seq "$ROUNDS"); do
  NEEDLE_BENCH_IMPL=fast cargo test --release --lib kernels::bench::runs::stack -- --ignored \
    --nocapture 2>/dev/null | grep -o 'BENCH.*' | tee -a "$out"
  if [ "$FP32" = 1 ]; then
    NEEDLE_AMX=0 NEEDLE_BENCH_IMPL=fast cargo test --release --lib kernels::bench::runs::stack \
      -- --ignored --nocapture 2>/dev/null | grep -o 'BENCH.*' | tee -a "$out"
  fi
  python3 bench/peer_pytorch.py --width "$WIDTH" --h "$H" --w "$W" --batch "$BATCH" \
    --iters "$ITERS" --threads "$THREADS" --precision both 2>/dev/null | grep '^PEER' | tee -a "$out"
  if [ "$STOCK" = 1 ]; then
    NEEDLE_BENCH_IMPL=stock NEEDLE_BENCH_ITERS=$(( ITERS < 3 ? ITERS : 3 )) cargo test --release \
      --lib kernels::bench::runs::stack -- --ignored --nocapture 2>/dev/null \
      | grep -o 'BENCH.*' | tee -a "$out"
  fi
done
python3 - "$out" <<'PY'
import json, statistics, sys
rows = {}
ceiling = None
for line in open(sys.argv[1]):
    tag, _, body = line.partition(" ")
    d = json.loads(body)
    if tag == "CEILING":
        ceiling = d["matmul_f32_gflops"]
        continue
    name = d["implementation"].split("+")[0]
    if d.get("precision", "fp32") != "fp32":
        name += "-" + d["precision"]
    rows.setdefault(name, []).append(d)
# Per implementation: the median over rounds of each run's median, and the minimum over
# rounds of each run's fastest iteration (the least disturbed by other load).
med = {k: dict(train=statistics.median(r["train_s"] for r in v),
               fwd=statistics.median(r["forward_s"] for r in v),
               train_min=min(r["train_min_s"] for r in v),
               fwd_min=min(r["forward_min_s"] for r in v),
               gf=statistics.median(r["train_gflops"] for r in v),
               flop=v[0]["forward_gflop"]) for k, v in rows.items()}
print(f"{'implementation':<22} {'train s':>8} {'(min)':>7} {'forward s':>10} {'(min)':>7}")
for k, m in med.items():
    print(f"{k:<22} {m['train']:>8.3f} {m['train_min']:>7.3f} {m['fwd']:>10.3f} {m['fwd_min']:>7.3f}")
peers = {"fp32": next((v for k, v in med.items() if k.startswith("pytorch") and not k.endswith("-bf16")), None),
         "bf16": next((v for k, v in med.items() if k.startswith("pytorch") and k.endswith("-bf16")), None)}
for name in ("needle-amx", "needle-kernels"):
    n = med.get(name)
    for prec, p in peers.items():
        if n and p:
            print(f"ratio {name}/pytorch-{prec} (<= 1.0: needle at least as fast): train {n['train'] / p['train']:.2f} "
                  f"(min {n['train_min'] / p['train_min']:.2f}), forward {n['fwd'] / p['fwd']:.2f} "
                  f"(min {n['fwd_min'] / p['fwd_min']:.2f})")
n = med.get("needle-amx") or med.get("needle-kernels")
s = med.get("candle-stock")
if n and s:
    print(f"speed-up over candle stock: train {s['train'] / n['train']:.1f}x, forward {s['fwd'] / n['fwd']:.1f}x")
if n and ceiling:
    best = 3 * n["flop"] / n["train_min"]
    print(f"needle train throughput {n['gf']:.1f} GFLOP/s median, {best:.1f} best "
          f"= {n['gf'] / ceiling:.2f} / {best / ceiling:.2f} of the matmul ceiling {ceiling:.1f}")
PY
