#!/usr/bin/env bash
# The reliability figures of RELIABILITY.md: builds needle in release, then runs every
# section of the harness at full size (bench/reliability/harness), niced, bounded by a
# timeout. Extra arguments go to the harness (--short, --scale F, --only kills,swaps,
# --seed N).
# All traffic stays on 127.0.0.1. Results: bench/reliability/results-<date>.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
cargo build --release --bin needle --example reliability
out="bench/reliability/results-$(date -u +%Y%m%dT%H%M%SZ).md"
{
  echo "command: bench/reliability/run.sh $*"
  echo "machine: $(nproc) cores, $(awk '/MemTotal/ {printf "%.0f GiB", $2/1048576}' /proc/meminfo), $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
  echo "date: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
  echo "commit: $(git rev-parse --short HEAD)"
  echo
} > "$out"
timeout "${RELIABILITY_TIMEOUT:-7200}" nice -n 10 target/release/examples/reliability --out "$out.tmp" "$@" || status=$?
cat "$out.tmp" >> "$out" && rm -f "$out.tmp"
echo "written: $out"
exit "${status:-0}"
