#!/usr/bin/env python3
"""The benchmark stack of src/model/kernels/bench.rs in PyTorch, timed the same way.

Same layers and sizes: six VGG-like stacks of 3x3 SAME convs + leaky ReLU 0.02 (the code's
widths x m), the gate x * g[:, :, None, None] after each stack, 2x2/2 max pool (ceil mode ==
TF SAME for these even sizes) after stacks 1-5; head = pool6, a VALID conv over pool6's whole
extent and four 1x1 convs (leaky ReLU between); decoder = ConvTranspose 4x4/2 p1 (+pool4),
4x4/2 p1 (+pool3), 16x16/8 p4 to 2 channels. RGB input, no dropout. Loss = sum(out*R) +
sum(head*R'). A train iteration = forward + backward (grads of all weights, biases, gates; no
optimiser step; grads reset to None between iterations). Forward = torch.no_grad().
--precision bf16 runs the forward pass and the loss under torch.autocast("cpu",
dtype=torch.bfloat16) (backward outside it; weights, gates and grads fp32; the gates are cast
to the activations' dtype before the multiply); fp32 (the default) runs without; both runs
fp32 then bf16, each from the same seed. Median (and min) of --iters runs after one warm-up.
Prints one JSON line prefixed with "PEER " per precision, with a "precision" field.

Usage: python3 bench/peer_pytorch.py [--width 0.125] [--h 192] [--w 256] [--batch 6]
                                      [--iters 5] [--threads 2] [--precision fp32|bf16|both]
"""
import argparse
import contextlib
import json
import statistics
import time

import torch
import torch.nn.functional as F

STACKS = [[64, 64], [128, 128], [256] * 4, [512, 512, 512, 1024], [1024] * 4, [2048, 2048]]
HEAD = [4096, 4096, 4544, 4544, 4544]
ALPHA = 0.02


def scaled(c, m):
    return max(1, int(round(c * m)))


def layer(shape, fan_in, cout):
    std = (2.0 / max(1, fan_in)) ** 0.5
    w = (torch.randn(*shape) * std).requires_grad_()
    b = torch.zeros(cout).requires_grad_()
    return w, b


def build(m, h, w, batch):
    hh, ww, cin = h, w, 3
    convs, gates, widths, macs = [], [], [], 0
    for s, st in enumerate(STACKS):
        layers = []
        for c in st:
            co = scaled(c, m)
            layers.append(layer((co, cin, 3, 3), 9 * cin, co))
            macs += hh * ww * 9 * cin * co
            cin = co
        convs.append(layers)
        gates.append((1.0 + 0.1 * torch.randn(batch, cin)).requires_grad_())
        widths.append(cin)
        if s < 5:
            hh, ww = (hh + 1) // 2, (ww + 1) // 2
    ph, pw = (hh + 1) // 2, (ww + 1) // 2
    head, c = [], cin
    for i, hw in enumerate(HEAD):
        co = scaled(hw, m)
        kh, kw = (ph, pw) if i == 0 else (1, 1)
        head.append(layer((co, c, kh, kw), kh * kw * c, co))
        c = co
    c6, c4, c3 = widths[5], widths[3], widths[2]
    dec = [layer((c6, c4, 4, 4), 16 * c6, c4), layer((c4, c3, 4, 4), 16 * c4, c3),
           layer((c3, 2, 16, 16), 256 * c3, 2)]
    return convs, gates, head, dec, macs


def forward(net, x):
    convs, gates, head, dec, _ = net
    h = x
    pools = []
    for s, layers in enumerate(convs):
        for w, b in layers:
            h = F.leaky_relu(F.conv2d(h, w, b, padding=1), ALPHA)
        h = h * gates[s].to(h.dtype)[:, :, None, None]
        if s < 5:
            h = F.max_pool2d(h, 2, 2, ceil_mode=True)
            pools.append(h)
    s6 = h
    v = F.max_pool2d(s6, 2, 2, ceil_mode=True)
    for i, (w, b) in enumerate(head):
        v = F.conv2d(v, w, b)
        if i + 1 < len(head):
            v = F.leaky_relu(v, ALPHA)
    d2 = F.conv_transpose2d(s6, dec[0][0], dec[0][1], stride=2, padding=1) + pools[3]
    d3 = F.conv_transpose2d(d2, dec[1][0], dec[1][1], stride=2, padding=1) + pools[2]
    out = F.conv_transpose2d(d3, dec[2][0], dec[2][1], stride=8, padding=4)
    return out, v


def params_of(net):
    convs, _, head, dec, _ = net
    ps = [t for l in convs for wb in l for t in wb] + [t for wb in head + dec for t in wb]
    return ps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=float, default=0.125)
    ap.add_argument("--h", type=int, default=192)
    ap.add_argument("--w", type=int, default=256)
    ap.add_argument("--batch", type=int, default=6)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", choices=["fp32", "bf16", "both"], default="fp32")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    for precision in (["fp32", "bf16"] if a.precision == "both" else [a.precision]):
        rep = run(a, precision)
        print("PEER " + json.dumps(rep), flush=True)


def run(a, precision):
    def ctx():
        if precision == "bf16":
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    torch.manual_seed(0)
    net = build(a.width, a.h, a.w, a.batch)
    x = torch.randn(a.batch, 3, a.h, a.w)
    with torch.no_grad():
        out, v = forward(net, x)
    r_out, r_head = torch.randn_like(out), torch.randn_like(v)
    everything = params_of(net) + net[1]

    def fwd():
        t0 = time.perf_counter()
        with torch.no_grad(), ctx():
            o, hv = forward(net, x)
            float(o.sum()) + float(hv.sum())
        return time.perf_counter() - t0

    def train():
        for t in everything:
            t.grad = None
        t0 = time.perf_counter()
        with ctx():
            o, hv = forward(net, x)
            loss = (o.float() * r_out).sum() + (hv.float() * r_head).sum()
        loss.backward()
        assert all(t.grad is not None for t in everything)
        return time.perf_counter() - t0

    fwd()
    fws = [fwd() for _ in range(a.iters)]
    train()
    trs = [train() for _ in range(a.iters)]
    fw, tr = statistics.median(fws), statistics.median(trs)
    # FLOPs counted as in bench.rs: 2 x MACs of convs, head and transposed convs.
    convs, gates, head, dec, mac3 = net
    mac = mac3
    for w, _ in head:
        mac += w.numel()
    mac += (a.h // 32) * (a.w // 32) * dec[0][0].numel()
    mac += (a.h // 16) * (a.w // 16) * dec[1][0].numel()
    mac += (a.h // 8) * (a.w // 8) * dec[2][0].numel()
    gf = 2.0 * mac * a.batch / 1e9
    rep = {
        "implementation": "pytorch-" + torch.__version__,
        "precision": precision,
        "width_mult": a.width, "h": a.h, "w": a.w, "batch": a.batch, "iters": a.iters,
        "threads": torch.get_num_threads(),
        "params": sum(t.numel() for t in params_of(net)),
        "forward_s": fw, "train_s": tr, "forward_min_s": min(fws), "train_min_s": min(trs),
        "forward_gflop": gf,
        "conv3x3_gflop": 2.0 * mac3 * a.batch / 1e9,
        "train_gflops": 3 * gf / tr, "forward_gflops": gf / fw,
    }
    return rep


if __name__ == "__main__":
    main()
