#!/usr/bin/env python3
"""Iterations to converge from `needle train --json` logs: the first iteration at which the
100-iteration moving average of Task 1's loss comes within TOL (0.01) of its mean over the
run's last 200 iterations.  bench/converge.py LOG.jsonl [...]"""
import json
import sys

TOL = 0.01
for path in sys.argv[1:]:
    t1 = []
    for line in open(path):
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if e.get("event") == "iteration" and e["losses"][0] is not None:
            t1.append((e["iteration"], e["losses"][0]))
    if len(t1) < 300:
        print(f"{path}: too short")
        continue
    final = sum(v for _, v in t1[-200:]) / 200
    hit = None
    for i in range(100, len(t1) + 1):
        avg = sum(v for _, v in t1[i - 100:i]) / 100
        if avg <= final + TOL:
            hit = t1[i - 1][0]
            break
    print(f"{path}: T1 first 100 {sum(v for _, v in t1[:100]) / 100:.3f}, final {final:.3f}, "
          f"within {TOL} of final at iteration {hit} of {t1[-1][0]}")
