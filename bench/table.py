#!/usr/bin/env python3
"""One Markdown row per `needle eval --report` directory (metrics.json): the hold-out
figures the one-shot benchmarks compare.  bench/table.py NAME=DIR [NAME=DIR ...]"""
import json
import sys


def pct(x):
    return "–" if x is None else f"{100 * x:.1f} %"


def row(name, d):
    m = json.load(open(f"{d}/metrics.json"))
    o, k, s, r = m["one_shot"], m["known"], m["switch"], m["retrieval"]
    ret = r.get("held_out") or {}
    ret_s = "–" if not ret else f"{pct(ret.get('share'))} (chance {pct(ret.get('chance'))})"
    return (f"| {name} | {pct(o.get('accuracy'))} | {pct(o.get('baseline_accuracy'))} | "
            f"{pct(k.get('accuracy'))} | {pct(k.get('baseline_accuracy'))} | "
            f"{pct(s.get('share'))} ({pct(s.get('baseline_share'))}) | "
            f"{o.get('soft_iou', 0):.3f} | {pct(o.get('pickup_success'))} | {ret_s} | "
            f"{m['counts']['queries']} |")


print("| run | held-out accuracy | its baseline | known accuracy | its baseline | switch test (baseline) | held-out soft IoU | held-out pickup success | held-out retrieval | queries |")
print("|---|---|---|---|---|---|---|---|---|---|")
for arg in sys.argv[1:]:
    name, d = arg.split("=", 1)
    print(row(name, d))
