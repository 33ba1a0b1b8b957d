#!/usr/bin/env python3
"""needle's default network (the `compare` preset, src/model/compare.rs) and its training
step (src/train/compare.rs) in PyTorch, timed the way `needle bench --preset compare` times
them (src/bench.rs), so the two can be set side by side (bench/compare_net.sh).

The net: space to depth x2 (F.pixel_unshuffle, the same channel order as compare.rs's
reshape/permute), an encoder of 5 stages of 3x3 SAME convs + leaky ReLU 0.02 with a 2x2/2
max pool before every stage but the first ([16], [32, 32], [64, 64], [96, 96], [128, 128]);
a decoder to strides 8, 4 and 2 (x2 with space to depth): nearest upsampling to the skip's
size, concatenation with encoder stage 4, 3, 2, a 1x1 lateral conv + leaky ReLU, a 3x3 conv
+ leaky ReLU (96, 64, 32); a 1x1 head with 3 outputs (centre logit, tanh(.)/2 offsets);
embeddings: decoder levels 3, 2, 1 and encoder stage 5 each averaged over a disc (a dense
[N, B*h*w] coverage matrix times the level's [B*h*w, C] features, as compare.rs does),
concatenated (320), fc 128 + leaky ReLU, fc 64, L2 normalised; cosine to the needles'
embeddings, softmax over the candidates and "absent" (margin) at temperature
exp(clamp(log_tau, 0, ln 100)). 681,461 parameters with RGB, as the Rust table's count.

One training iteration (what needle's bench times between two iteration events: the
episodes are cut, both passes, the losses, backward and the Adam step), here on synthetic
inputs with fixed random targets: the haystack batch [B, 3, H, W] (B = --batch episodes)
and one needle window per needle (--needles per haystack, 2 as needle's sampler gives its
bench; window --needle px, cut from a needle image with the same jitter rule and zero
padding), forward of both; the centre focal loss and the masked offset L1 on the haystacks
(--parts parts each) and on the windows (one part each); the matching loss of every
needle's embedding (pooled at its part in its window) against every haystack part's
(pooled at the part's centre); total = match + focal(hay) + focal(needle) + offset(hay) +
offset(needle); backward; torch.optim.Adam (lr 1e-3, betas 0.9/0.999, eps 1e-8, no weight
decay: train/adam.rs); grads reset to None each iteration. Targets, disc weights and the
window positions are computed once, outside the timed region (needle computes them each
iteration on the CPU, with fresh jitter: a small cost it pays and this peer does not).

Forward: one haystack [1, 3, H, W] (the live size, needle's bench "one haystack frame"),
the network's pass under torch.no_grad() (and, with --candidates N, the embedding of N
candidates too; needle's frame also finds the centre map's peaks and paints the belief).

--precision bf16 runs forward + losses under torch.autocast("cpu", dtype=torch.bfloat16)
(backward and the Adam step outside it, weights and optimiser state fp32); fp32 runs without.
Median (and min) of --iters iterations / --frames frames after one warm-up each. Prints one
JSON line prefixed with "PEER " per precision.

Usage: python3 bench/peer_compare.py [--precision fp32|bf16|both] [--batch 8] [--h 192]
           [--w 256] [--iters 5] [--frames 20] [--threads 2]
"""
import argparse
import contextlib
import json
import math
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

# The `compare` preset (src/model/preset.rs, Preset::compare_cpu).
ENCODER = [[16], [32, 32], [64, 64], [96, 96], [128, 128]]
DECODER = [96, 64, 32]
EMBED_HIDDEN = 128
EMBED_DIM = 64
NEEDLE_SIZE = 128
SPACE_TO_DEPTH = 2
ALPHA = 0.02
LR = 1e-3
BATCH = 8
# src/model/compare.rs
HEAT_PRIOR = -2.19
TAU_INIT = 10.0
MARGIN_INIT = 0.5
LOG_TAU_MAX = 4.605_170_2
# src/train/compare.rs
NEEDLES_PER_HAYSTACK = 2
WINDOW_JITTER = 0.125
CANDIDATE_JITTER = 1.0
KINDS = 6  # needle's bench makes 6 kinds, 2 per haystack


def rust_parameter_count(channels=3):
    """src/model/compare.rs parameter_count(), for the same table."""
    layer = lambda k, cin, cout: k * cin * cout + cout  # noqa: E731
    n, cin, outs = 0, channels * SPACE_TO_DEPTH ** 2, []
    for stage in ENCODER:
        for c in stage:
            n += layer(9, cin, c)
            cin = c
        outs.append(cin)
    d = cin
    for i, skip in enumerate([3, 2, 1]):
        n += layer(1, d + outs[skip], DECODER[i]) + layer(9, DECODER[i], DECODER[i])
        d = DECODER[i]
    n += layer(1, d, 3)
    pooled = DECODER[2] + DECODER[1] + DECODER[0] + ENCODER[4][-1]
    return n + layer(1, pooled, EMBED_HIDDEN) + layer(1, EMBED_HIDDEN, EMBED_DIM) + 2


def level_strides():
    return [s * SPACE_TO_DEPTH for s in (2, 4, 8, 16)]


def centre_stride():
    return 2 * SPACE_TO_DEPTH


class CompareNet(nn.Module):
    def __init__(self, channels=3):
        super().__init__()
        cin = channels * SPACE_TO_DEPTH ** 2
        self.enc = nn.ModuleList()
        outs = []
        for stage in ENCODER:
            convs = nn.ModuleList()
            for c in stage:
                convs.append(nn.Conv2d(cin, c, 3, padding=1))
                cin = c
            self.enc.append(convs)
            outs.append(cin)
        self.lateral, self.dec = nn.ModuleList(), nn.ModuleList()
        d = cin
        for i, skip in enumerate([3, 2, 1]):
            self.lateral.append(nn.Conv2d(d + outs[skip], DECODER[i], 1))
            self.dec.append(nn.Conv2d(DECODER[i], DECODER[i], 3, padding=1))
            d = DECODER[i]
        self.head = nn.Conv2d(d, 3, 1)
        pooled = DECODER[2] + DECODER[1] + DECODER[0] + ENCODER[4][-1]
        self.fc0 = nn.Linear(pooled, EMBED_HIDDEN)
        self.fc1 = nn.Linear(EMBED_HIDDEN, EMBED_DIM)
        self.log_tau = nn.Parameter(torch.full((1,), math.log(TAU_INIT)))
        self.margin = nn.Parameter(torch.full((1,), MARGIN_INIT))
        # init_weights: He-normal weights (fan-in), zero biases, the focal prior.
        with torch.no_grad():
            for m in self.modules():
                if isinstance(m, (nn.Conv2d, nn.Linear)):
                    fan_in = m.weight[0].numel()
                    m.weight.normal_(0.0, math.sqrt(2.0 / fan_in))
                    m.bias.zero_()
            self.head.bias[0] = HEAT_PRIOR

    def forward(self, x):
        h = F.pixel_unshuffle(x, SPACE_TO_DEPTH) if SPACE_TO_DEPTH > 1 else x
        outs = []
        for k, convs in enumerate(self.enc):
            if k > 0:
                h = F.max_pool2d(h, 2, 2)
            for cv in convs:
                h = F.leaky_relu(cv(h), ALPHA)
            outs.append(h)
        d, dec_outs = h, []
        for i, skip in enumerate([3, 2, 1]):
            s = outs[skip]
            up = F.interpolate(d, size=s.shape[-2:], mode="nearest")
            lat = F.leaky_relu(self.lateral[i](torch.cat([up, s], 1)), ALPHA)
            d = F.leaky_relu(self.dec[i](lat), ALPHA)
            dec_outs.append(d)
        head = self.head(d)
        centre = head[:, 0:1]
        offset = torch.tanh(head[:, 1:3]) * 0.5
        return centre, offset, [dec_outs[2], dec_outs[1], dec_outs[0], outs[4]]

    def embed(self, levels, weights):
        """weights: per level a dense [N, B*lh*lw] coverage matrix (disc_weights)."""
        pooled = []
        for lvl, wt in zip(levels, weights):
            b, c, lh, lw = lvl.shape
            flat = lvl.permute(0, 2, 3, 1).reshape(b * lh * lw, c)
            pooled.append(wt @ flat)
        p = torch.cat(pooled, 1)
        z = self.fc1(F.leaky_relu(self.fc0(p), ALPHA)).float()
        return z / (z.square().sum(1, keepdim=True) + 1e-12).sqrt()

    def tau(self):
        return self.log_tau.clamp(0.0, LOG_TAU_MAX).exp().reshape(())


def disc_weights(discs, radius, b, lh, lw, s):
    """compare.rs disc_weights: discs [(image, x, y)] -> [N, b*lh*lw] coverage, rows sum 1."""
    per = lh * lw
    out = torch.zeros(len(discs), b * per)
    k = min(max(s, 1), 4)
    r2 = max(radius, 0.5) ** 2
    for n, (img, dx, dy) in enumerate(discs):
        cells = out[n, img * per:(img + 1) * per]
        reach = radius / s + 1.0
        c0 = int(max(math.floor(dx / s - reach), 0.0))
        c1 = min(int(max(math.ceil(dx / s + reach), 0.0)), lw)
        r0 = int(max(math.floor(dy / s - reach), 0.0))
        r1 = min(int(max(math.ceil(dy / s + reach), 0.0)), lh)
        total = 0.0
        for r in range(r0, r1):
            for c in range(c0, c1):
                hit = 0
                for a in range(k):
                    for bb in range(k):
                        px = (c + (bb + 0.5) / k) * s
                        py = (r + (a + 0.5) / k) * s
                        hit += (px - dx) ** 2 + (py - dy) ** 2 <= r2
                v = hit / (k * k)
                cells[r * lw + c] = v
                total += v
        if total > 0.0:
            cells /= total
        else:
            c = min(int(max(math.floor(dx / s), 0.0)), lw - 1)
            r = min(int(max(math.floor(dy / s), 0.0)), lh - 1)
            cells[r * lw + c] = 1.0
    return out


def centre_targets(points, h, w, stride, sigma):
    """compare.rs centre_targets -> heat [n,1,h,w], offsets [n,2,h,w], mask [n,1,h,w]."""
    n = len(points)
    heat = torch.zeros(n, 1, h, w)
    off = torch.zeros(n, 2, h, w)
    mask = torch.zeros(n, 1, h, w)
    two_s2 = 2.0 * max(sigma, 0.1) ** 2
    reach = math.ceil(3.0 * sigma / stride) + 1
    for i, pts in enumerate(points):
        for x, y in pts:
            cx, cy = x / stride, y / stride
            col, row = math.floor(cx), math.floor(cy)
            if col < 0 or row < 0 or col >= w or row >= h:
                continue
            for r in range(max(row - reach, 0), min(row + reach + 1, h)):
                for c in range(max(col - reach, 0), min(col + reach + 1, w)):
                    dx, dy = (c + 0.5) * stride - x, (r + 0.5) * stride - y
                    v = 1.0 if (r, c) == (row, col) else min(math.exp(-(dx * dx + dy * dy) / two_s2), 0.99)
                    heat[i, 0, r, c] = max(float(heat[i, 0, r, c]), v)
            mask[i, 0, row, col] = 1.0
            off[i, 0, row, col] = cx - (col + 0.5)
            off[i, 1, row, col] = cy - (row + 0.5)
    return heat, off, mask


def rust_round(v):
    """f32::round: half away from zero."""
    return int(math.copysign(math.floor(abs(v) + 0.5), v))


def window(img, cx, cy, size):
    """compare.rs window: a size x size crop of img [1, C, H, W] centred on (cx, cy), zeros outside."""
    _, c, h, w = img.shape
    x0, y0 = rust_round(cx - size / 2.0), rust_round(cy - size / 2.0)
    ox0, ox1 = min(max(x0, 0), w), min(max(x0 + size, 0), w)
    oy0, oy1 = min(max(y0, 0), h), min(max(y0 + size, 0), h)
    if ox1 <= ox0 or oy1 <= oy0:
        return img.new_zeros(1, c, size, size)
    part = img[:, :, oy0:oy1, ox0:ox1]
    left, top = ox0 - x0, oy0 - y0
    right, bottom = size - left - (ox1 - ox0), size - top - (oy1 - oy0)
    if left or right or top or bottom:
        part = F.pad(part, (left, right, top, bottom))
    return part


def focal_loss(logits, target, n_pos):
    logits = logits.float()
    p = torch.sigmoid(logits)
    log_p = -F.softplus(-logits)
    log_1p = -F.softplus(logits)
    pos = (target >= 1.0).float()
    pos_term = (1.0 - p).square() * log_p * pos
    neg_term = p.square() * log_1p * (1.0 - target).square().square() * (1.0 - pos)
    return -(pos_term + neg_term).sum() / n_pos


def offset_loss(offset, target, mask, n_mask):
    return ((offset.float() - target).abs() * mask).sum() / n_mask


def match_loss(cos, bias_all, bias_good, tau, margin):
    b = cos.shape[0]
    z = torch.cat([cos.float(), margin.reshape(1, 1).expand(b, 1)], 1) * tau
    return (torch.logsumexp(z + bias_all, 1) - torch.logsumexp(z + bias_good, 1)).mean()


class Episodes:
    """Fixed synthetic episodes at needle's bench's counts, with every target precomputed."""

    def __init__(self, a, gen):
        b, h, w, size = a.batch, a.h, a.w, a.needle
        radius = 15.0 * w / 256.0  # Preset::circle_radius
        sigma = radius / 4.0  # centre_sigma
        self.hays = [torch.randn(1, 3, h, w, generator=gen) for _ in range(b)]
        needle_imgs = [torch.randn(1, 3, h, w, generator=gen) for _ in range(KINDS)]
        u = lambda lo, hi: lo + (hi - lo) * float(torch.rand((), generator=gen))  # noqa: E731
        nrm = lambda: float(torch.randn((), generator=gen))  # noqa: E731
        hay_parts, kinds = [], []
        for i in range(b):
            k = int(torch.randint(KINDS, (), generator=gen))
            pts = [(u(0.1, 0.9) * w, u(0.1, 0.9) * h) for _ in range(a.parts)]
            hay_parts.append(pts)
            kinds.append([(k + j) % KINDS for j in range(a.parts)])
        # Needle rows: per haystack the kinds of its first --needles parts (needle's
        # sampler: the wanted kind, then other kinds the haystack holds); each needle image
        # shows its one part at the image's centre, and the window is cut around it with
        # the training jitter.
        self.crops, needle_at, needle_pts, row_hay, row_kind = [], [], [], [], []
        j = WINDOW_JITTER * size
        for i in range(b):
            for r in range(min(a.needles, a.parts)):
                kind = kinds[i][r]
                at = (w / 2.0, h / 2.0)
                cx, cy = at[0] + u(-j, j), at[1] + u(-j, j)
                self.crops.append((needle_imgs[kind], cx, cy))
                ox, oy = rust_round(cx - size / 2.0), rust_round(cy - size / 2.0)
                needle_at.append((at[0] - ox, at[1] - oy))
                needle_pts.append([(at[0] - ox, at[1] - oy)])
                row_hay.append(i)
                row_kind.append(kind)
        self.size = size
        cs = centre_stride()
        self.hay_t = centre_targets(hay_parts, h // cs, w // cs, cs, sigma)
        self.ndl_t = centre_targets(needle_pts, size // cs, size // cs, cs, sigma)
        count = lambda m: max(float(m.sum()), 1.0)  # noqa: E731
        self.hay_n = (count(self.hay_t[2]), count(self.hay_t[2]))
        self.ndl_n = (count(self.ndl_t[2]), count(self.ndl_t[2]))
        # Candidates: every haystack part, jittered once; queries: each needle's part.
        discs, owner, kind = [], [], []
        for i in range(b):
            for p, k in zip(hay_parts[i], kinds[i]):
                discs.append((i, p[0] + CANDIDATE_JITTER * nrm(), p[1] + CANDIDATE_JITTER * nrm()))
                owner.append(i)
                kind.append(k)
        queries = [(r, x, y) for r, (x, y) in enumerate(needle_at)]
        rows = len(queries)
        self.hay_w = [disc_weights(discs, radius, b, h // s, w // s, s) for s in level_strides()]
        self.ndl_w = [disc_weights(queries, radius, rows, size // s, size // s, s)
                      for s in level_strides()]
        n = len(discs)
        inc = torch.zeros(rows, n + 1)
        pos = torch.zeros(rows, n + 1)
        for r in range(rows):
            for k in range(n):
                own, same = owner[k] == row_hay[r], kind[k] == row_kind[r]
                inc[r, k] = float(own or not same)
                pos[r, k] = float(own and same) * inc[r, k]
            inc[r, n] = 1.0
            pos[r, n] = 0.0 if pos[r, :n].sum() > 0 else 1.0
        self.bias_all = inc * 1e4 - 1e4
        self.bias_good = pos * 1e4 - 1e4
        self.rows, self.candidates = rows, n


def run(a, precision):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    net = CompareNet()
    params = sum(p.numel() for p in net.parameters())
    opt = torch.optim.Adam(net.parameters(), lr=LR, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)
    ep = Episodes(a, gen)
    frame = torch.randn(1, 3, a.h, a.w, generator=gen)
    bf16 = precision == "bf16"

    def ctx():
        if bf16:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def train():
        opt.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        hay = torch.cat(ep.hays, 0)
        wins = torch.cat([window(img, cx, cy, ep.size) for img, cx, cy in ep.crops], 0)
        with ctx():
            ch, oh, lh = net(hay)
            cn, on, ln = net(wins)
            focal_h = focal_loss(ch, ep.hay_t[0], ep.hay_n[0])
            off_h = offset_loss(oh, ep.hay_t[1], ep.hay_t[2], ep.hay_n[1])
            focal_n = focal_loss(cn, ep.ndl_t[0], ep.ndl_n[0])
            off_n = offset_loss(on, ep.ndl_t[1], ep.ndl_t[2], ep.ndl_n[1])
            q = net.embed(ln, ep.ndl_w)
            c = net.embed(lh, ep.hay_w)
            cos = q @ c.t()
            matching = match_loss(cos, ep.bias_all, ep.bias_good, net.tau(), net.margin)
            total = matching + focal_h + focal_n + (off_h + off_n)
        value = float(total.detach())
        if not math.isfinite(value):
            raise SystemExit(f"loss not finite: {value}")
        total.backward()
        opt.step()
        return time.perf_counter() - t0

    def fwd():
        t0 = time.perf_counter()
        with torch.no_grad(), ctx():
            centre, offset, levels = net(frame)
            if a.candidates:
                e = net.embed(levels, frame_w)
                float(e.sum())
            float(centre.sum()) + float(offset.sum())
        return time.perf_counter() - t0

    frame_w = None
    if a.candidates:
        g = torch.Generator().manual_seed(1)
        cands = [(0, float(torch.rand((), generator=g)) * a.w, float(torch.rand((), generator=g)) * a.h)
                 for _ in range(a.candidates)]
        frame_w = [disc_weights(cands, 15.0 * a.w / 256.0, 1, a.h // s, a.w // s, s)
                   for s in level_strides()]

    train()
    trs = [train() for _ in range(a.iters)]
    fwd()
    fws = [fwd() for _ in range(a.frames)]
    grads = sum(p.grad is not None for p in net.parameters())
    assert grads == len(list(net.parameters())), f"{grads} parameters got a gradient"
    return {
        "net": "compare",
        "implementation": "pytorch-" + torch.__version__,
        "precision": precision,
        "train_s_median": statistics.median(trs),
        "train_s_min": min(trs),
        "forward_s_median": statistics.median(fws),
        "forward_s_min": min(fws),
        "params": params,
        "params_rust": rust_parameter_count(),
        "threads": torch.get_num_threads(),
        "batch": a.batch,
        "h": a.h,
        "w": a.w,
        "needle": a.needle,
        "needle_windows": ep.rows,
        "candidates_train": ep.candidates,
        "candidates_forward": a.candidates,
        "iters": a.iters,
        "frames": a.frames,
        "cpu_bf16": cpu_bf16(),
        "torch": torch.__version__,
    }


def cpu_bf16():
    """Which bf16 hardware the CPU reports (what autocast's bf16 kernels can use)."""
    try:
        flags = next((l for l in open("/proc/cpuinfo") if l.startswith("flags")), "").split()
    except OSError:
        return "unknown"
    have = [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
    return "+".join(have) if have else "none"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--precision", choices=["fp32", "bf16", "both"], default="fp32")
    ap.add_argument("--batch", type=int, default=BATCH, help="episodes per iteration (8)")
    ap.add_argument("--h", type=int, default=192)
    ap.add_argument("--w", type=int, default=256)
    ap.add_argument("--needle", type=int, default=NEEDLE_SIZE, help="needle window side (128)")
    ap.add_argument("--needles", type=int, default=NEEDLES_PER_HAYSTACK,
                    help="needles per haystack (2)")
    ap.add_argument("--parts", type=int, default=2, help="parts per haystack (2)")
    ap.add_argument("--candidates", type=int, default=0,
                    help="candidates embedded in the timed forward pass (0: the net's pass only)")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    stride = 16 * SPACE_TO_DEPTH
    for name, v in (("--h", a.h), ("--w", a.w), ("--needle", a.needle)):
        if v < stride or v % stride:
            ap.error(f"{name} {v}: must be a positive multiple of {stride}")
    if a.batch < 1 or a.parts < 1 or a.needles < 1 or a.iters < 1 or a.frames < 1:
        ap.error("--batch, --parts, --needles, --iters and --frames must be at least 1")
    torch.set_num_threads(a.threads)
    precisions = ["fp32", "bf16"] if a.precision == "both" else [a.precision]
    for p in precisions:
        rep = run(a, p)
        if rep["params"] != rep["params_rust"]:
            print(f"warning: {rep['params']} parameters here, {rep['params_rust']} in the Rust "
                  "table", file=sys.stderr)
        print("PEER " + json.dumps(rep), flush=True)


if __name__ == "__main__":
    main()
