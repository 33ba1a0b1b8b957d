#!/usr/bin/env python3
"""PyTorch's peer of `needle bench --backbone`: EfficientNet-Lite0 up to stage 6 (the stem
and blocks 0..15, as src/model/backbone/arch.rs), fp32, eval, no_grad, batch-norm folded
into each convolution (torch.nn.utils.fusion.fuse_conv_bn_eval), channels-last, on the same
crop batches, at the same thread count.

The network is a plain re-implementation with random weights (the speed does not depend on
the weights' values): TensorFlow "same" padding as the weights' own port does it, a
ZeroPad2d before each stride-2 convolution (0/1 for 3x3, 1/2 for 5x5 on even sizes) and
symmetric padding in the convolution otherwise; ReLU6; the residual add when the stride is
1 and the channels agree. Crops: uniform in [-1, 1].

    pip install torch          # for this script only, never for needle's tests or CI
    python3 bench/peer_backbone.py --threads 2 --runs 15 [--json]

Prints, per work (8x128², 1x128², 8x96²), ms per forward: median and min of --runs timed
runs after --warmup untimed ones, and GFLOP/s from the layers' multiply-accumulates.
"""
import argparse
import json
import math
import statistics
import time

import torch
import torch.nn as nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

# (repeats, kernel, stride, expansion, output channels): EfficientNet-B0's table.
STAGES = [(1, 3, 1, 1, 16), (2, 3, 2, 6, 24), (2, 5, 2, 6, 40), (3, 3, 2, 6, 80),
          (3, 5, 1, 6, 112), (4, 5, 2, 6, 192), (1, 3, 1, 6, 320)]
STAGE_OUTPUTS = (4, 10, 15)
WORKS = [(8, 128), (1, 128), (8, 96)]


def same_pad(n, k, s):
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return out, total // 2, total - total // 2


def conv_bn(cin, cout, k, s, groups, size, relu6):
    """A convolution with its batch-norm folded in (random statistics), TF-same padded."""
    layers = []
    if s == 1:
        conv = nn.Conv2d(cin, cout, k, s, padding=k // 2, groups=groups, bias=False)
    else:
        _, before, after = same_pad(size, k, s)
        layers.append(nn.ZeroPad2d((before, after, before, after)))
        conv = nn.Conv2d(cin, cout, k, s, padding=0, groups=groups, bias=False)
    bn = nn.BatchNorm2d(cout, eps=1e-3)
    with torch.no_grad():
        bn.running_mean.uniform_(-0.1, 0.1)
        bn.running_var.uniform_(0.5, 1.5)
        bn.weight.uniform_(0.5, 1.5)
        bn.bias.uniform_(-0.1, 0.1)
    conv.eval()
    bn.eval()
    layers.append(fuse_conv_bn_eval(conv, bn))
    if relu6:
        layers.append(nn.ReLU6(inplace=True))
    return nn.Sequential(*layers)


class Block(nn.Module):
    def __init__(self, cin, hidden, cout, k, s, size):
        super().__init__()
        self.expand = conv_bn(cin, hidden, 1, 1, 1, size, True) if hidden != cin else None
        self.dw = conv_bn(hidden, hidden, k, s, hidden, size, True)
        self.project = conv_bn(hidden, cout, 1, 1, 1, -(-size // s), False)
        self.residual = s == 1 and cin == cout

    def forward(self, x):
        h = self.expand(x) if self.expand is not None else x
        y = self.project(self.dw(h))
        return y + x if self.residual else y


class Backbone(nn.Module):
    """Built for one input size (the stride-2 layers' padding depends on it, as in the
    weights' port, whose padding is static per image size)."""

    def __init__(self, size):
        super().__init__()
        self.stem = conv_bn(3, 32, 3, 2, 1, size, True)
        size = -(-size // 2)
        blocks, cin = [], 32
        self.macs = size * size * 27 * 32
        for reps, k, s0, e, cout in STAGES:
            for r in range(reps):
                s = s0 if r == 0 else 1
                hid = cin * e
                out = -(-size // s)
                self.macs += (size * size * cin * hid if hid != cin else 0) \
                    + out * out * hid * k * k + out * out * hid * cout
                blocks.append(Block(cin, hid, cout, k, s, size))
                cin, size = cout, out
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x):
        x = self.stem(x)
        outs = []
        for i, b in enumerate(self.blocks):
            x = b(x)
            if i in STAGE_OUTPUTS:
                outs.append(x)
        return outs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    for batch, size in WORKS:
        net = Backbone(size).eval().to(memory_format=torch.channels_last)
        x = (torch.rand(batch, 3, size, size) * 2 - 1).contiguous(memory_format=torch.channels_last)
        times = []
        with torch.no_grad():
            for i in range(a.warmup + a.runs):
                t0 = time.perf_counter()
                net(x)
                dt = time.perf_counter() - t0
                if i >= a.warmup:
                    times.append(dt * 1e3)
        med, mn = statistics.median(times), min(times)
        gflops = 2 * net.macs * batch / (med * 1e-3) / 1e9
        r = {"path": "pytorch", "torch": torch.__version__, "threads": a.threads,
             "batch": batch, "size": size, "runs": a.runs, "median_ms": med, "min_ms": mn,
             "gflops": gflops, "gflop_per_forward": 2 * net.macs * batch / 1e9}
        if a.json:
            print(json.dumps(r))
        else:
            print(f"pytorch {torch.__version__} fp32 folded channels-last, {batch} x {size}x{size}: "
                  f"{med:.2f} ms median, {mn:.2f} min ({a.runs} runs, {gflops:.1f} GFLOP/s)")


if __name__ == "__main__":
    main()
