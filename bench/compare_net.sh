#!/usr/bin/env bash
# Times needle's default network (the `compare` preset) side by side with its PyTorch peer
# (bench/peer_compare.py): `needle bench --preset compare` (a training iteration through the
# real training loop, Adam step included, and one haystack frame with a cached prototype),
# then the peer at the sizes and batch needle's report gives, in fp32 and under bf16
# autocast, on the same number of threads. Prints a block to paste into BENCHMARKS.md:
# the date, the machine, the commands, both sides' times and the ratios needle/PyTorch-fp32
# and needle/PyTorch-bf16 (<= 1.0: needle at least as fast).
#
# Usage: bench/compare_net.sh [ITERS [FRAMES]]    (defaults 5 20)
# Env: THREADS (2), BUILD (1: cargo build --release --bin needle first; 0 uses the binary
# as it is), FP32 (1: on an AMX CPU, where needle's 3x3 convs run in bf16, also time needle
# with NEEDLE_AMX=0, all fp32).
set -euo pipefail
cd "$(dirname "$0")/.."
ITERS=${1:-5}; FRAMES=${2:-20}
THREADS=${THREADS:-2}; BUILD=${BUILD:-1}; FP32=${FP32:-1}
export RAYON_NUM_THREADS=$THREADS OMP_NUM_THREADS=$THREADS
if [ "$BUILD" = 1 ]; then
  cargo build --release -q --bin needle
fi
out=$(mktemp); err=$(mktemp); trap 'rm -f "$out" "$err"' EXIT

needle_cmd=(target/release/needle bench --preset compare --iterations "$ITERS" --frames "$FRAMES" --json)
run_needle() { # TAG [ENV=VALUE...]: one needle bench, its report tagged into $out
  local tag=$1; shift
  if ! env "$@" "${needle_cmd[@]}" 2>"$err" | grep '"train_iteration_s"' | sed "s/^/$tag /" >>"$out"; then
    cat "$err" >&2; echo "needle bench failed" >&2; exit 1
  fi
}
run_needle NEEDLE
if [ "$FP32" = 1 ] && grep -q '"kernels":"fast+amx"' "$out"; then
  run_needle NEEDLE_FP32 NEEDLE_AMX=0
fi

# The peer at needle's own input size and batch (needle bench has no flags for them).
size=$(python3 -c 'import json, sys
d = json.loads(open(sys.argv[1]).readline().split(" ", 1)[1])
print(d["input"][0], d["input"][1], d["batch"])' "$out")
read -r W H BATCH <<<"$size"
peer_cmd=(python3 bench/peer_compare.py --precision both --batch "$BATCH" --h "$H" --w "$W"
  --iters "$ITERS" --frames "$FRAMES" --threads "$THREADS")
if ! "${peer_cmd[@]}" 2>"$err" | grep '^PEER' >>"$out"; then
  cat "$err" >&2; echo "bench/peer_compare.py failed" >&2; exit 1
fi

WHEN="$(date -u +%FT%TZ)" HOST="$(uname -n)" CORES="$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)" \
CPU="$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" THREADS="$THREADS" \
NEEDLE_CMD="RAYON_NUM_THREADS=$THREADS ${needle_cmd[*]}" PEER_CMD="${peer_cmd[*]}" \
python3 - "$out" <<'PY'
import json, os, sys
needle, peer = {}, {}
for line in open(sys.argv[1]):
    tag, _, body = line.partition(" ")
    d = json.loads(body)
    if tag == "PEER":
        peer[d["precision"]] = d
    else:
        needle[tag] = d
e = os.environ
n = needle["NEEDLE"]
w, h = n["input"]
p0 = next(iter(peer.values()))
print(f"### The compare net beside PyTorch (`bench/compare_net.sh`), {e['WHEN']}")
print()
print(f"Machine: {e['HOST']}, {e['CORES']} cores, {e['CPU']}; {e['THREADS']} threads "
      f"(RAYON_NUM_THREADS, torch.set_num_threads). needle kernels: {n['kernels']}; "
      f"PyTorch {p0['torch']} (CPU bf16 hardware: {p0['cpu_bf16']}).")
print(f"`{n['preset']}` preset: {w}x{h}, {n['channels']}, batch {n['batch']} episodes, "
      f"{p0['needle_windows']} needle windows of {p0['needle']}x{p0['needle']}; "
      f"{n['parameters']:,} parameters in needle, {p0['params']:,} in the peer; "
      f"{p0['iters']} timed iterations and {p0['frames']} frames after one warm-up each (median).")
print(f"Commands: `{e['NEEDLE_CMD']}`" + (" (and again with NEEDLE_AMX=0)" if "NEEDLE_FP32" in needle else "")
      + f"; `{e['PEER_CMD']}`.")
print()
rows = [(f"needle ({n['kernels']})", n)]
if "NEEDLE_FP32" in needle:
    rows.append((f"needle (NEEDLE_AMX=0: {needle['NEEDLE_FP32']['kernels']}, fp32)", needle["NEEDLE_FP32"]))
print("| implementation | train s/iteration, median (min) | forward s, median (min) |")
print("|---|---|---|")
for name, r in rows:
    print(f"| {name} | {r['train_iteration_s']:.3f} | {r['inference_ms'] / 1e3:.4f} |")
label = {"fp32": "PyTorch fp32", "bf16": "PyTorch bf16 autocast"}
for prec, r in peer.items():
    print(f"| {label.get(prec, prec)} | {r['train_s_median']:.3f} ({r['train_s_min']:.3f}) | "
          f"{r['forward_s_median']:.4f} ({r['forward_s_min']:.4f}) |")
print()
print("| ratio (<= 1.0: needle at least as fast) | train | forward |")
print("|---|---|---|")
for name, r in rows:
    for prec, q in peer.items():
        print(f"| {name} / {label.get(prec, prec)} | {r['train_iteration_s'] / q['train_s_median']:.2f} | "
              f"{r['inference_ms'] / 1e3 / q['forward_s_median']:.2f} |")
print()
print("needle reports medians only. Its forward is one haystack frame with a cached prototype "
      "(the pass, the centre map's peaks, scoring their embeddings, the belief map); the peer's "
      "is the network's pass on one haystack under torch.no_grad(). "
      f"needle's 320x240 camera frame (resize, pass, instances): {n['frame_320x240_ms']:.2f} ms.")
PY
