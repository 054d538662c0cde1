#!/usr/bin/env python3
"""PyTorch twin of decompdn's networks, for benchmarks only.

Same layers, shapes and widths as src/model (3-scale U-Net with 2x2 stride-2 down, nearest up,
concatenated skips; feature encoder; decomposition modules in a heap-ordered tree; shared KPAL
denoiser with softmax kernels at 3 scales, applied with edge-replicated shifts; alpha blending
coarse to fine). Written from decompdn's own description, not from any other codebase.

    python3 scripts/torch_twin.py CASE [--threads 2] [--channels-last] [--bf16]

--channels-last: the models and 4-D inputs in NHWC memory format (oneDNN's preferred layout).
--bf16: the forward passes under torch.autocast("cpu", dtype=torch.bfloat16) (losses in fp32);
on a CPU with AMX-BF16 oneDNN then runs the convolutions on the tile units, on one with
AVX512-BF16 alone (AMD Zen 4) on its VDPBF16PS kernels.

CASE: unet | conv-passes | kpal-c-cpu | ours-c2-cpu | ours-c4-cpu | sld-c4-cpu | kpal-c-paper | sld-c4-paper-b1 | ...
Prints one line: `CASE train_step_s infer_s_per_mp peak_rss_mib`.
"""
import argparse, contextlib, resource, sys, time
import torch
import torch.nn as nn
import torch.nn.functional as F


class DoubleConv(nn.Module):
    def __init__(s, cin, cout):
        super().__init__(); s.a = nn.Conv2d(cin, cout, 3, padding=1); s.b = nn.Conv2d(cout, cout, 3, padding=1)
    def forward(s, x):
        return F.relu(s.b(F.relu(s.a(x))))


class UNet(nn.Module):
    def __init__(s, cin, w):
        super().__init__()
        s.enc0 = DoubleConv(cin, w); s.down0 = nn.Conv2d(w, 2 * w, 2, stride=2); s.enc1 = DoubleConv(2 * w, 2 * w)
        s.down1 = nn.Conv2d(2 * w, 4 * w, 2, stride=2); s.bott = DoubleConv(4 * w, 4 * w)
        s.dec1 = DoubleConv(6 * w, 2 * w); s.dec0 = DoubleConv(3 * w, w)
    def forward(s, x):
        e0 = s.enc0(x); e1 = s.enc1(F.relu(s.down0(e0))); q = s.bott(F.relu(s.down1(e1)))
        h = s.dec1(torch.cat([F.interpolate(q, scale_factor=2, mode="nearest"), e1], 1))
        f = s.dec0(torch.cat([F.interpolate(h, scale_factor=2, mode="nearest"), e0], 1))
        return f, h, q


class Res(nn.Module):
    def __init__(s, c):
        super().__init__(); s.a = nn.Conv2d(c, c, 3, padding=1); s.b = nn.Conv2d(c, c, 3, padding=1)
    def forward(s, x):
        return F.relu(x + s.b(F.relu(s.a(x))))


class Encoder(nn.Module):
    def __init__(s, w):
        super().__init__(); s.lift = nn.Conv2d(10, w, 3, padding=1); s.res = nn.Sequential(Res(w), Res(w))
    def forward(s, x):
        return s.res(F.relu(s.lift(x)))


def apply_kernels(img, wts, k):
    r = k // 2; h, w = img.shape[-2:]
    p = F.pad(img, (r, r, r, r), mode="replicate")
    out = 0
    for dy in range(k):
        for dx in range(k):
            t = dy * k + dx
            out = out + p[:, :, dy:dy + h, dx:dx + w] * wts[:, t:t + 1]
    return out


class Kpal(nn.Module):
    def __init__(s, feat, w, k=5, scales=3):
        super().__init__(); ch = [w, 2 * w, 4 * w]; s.k = k
        s.net = UNet(3 + feat, w)
        s.kh = nn.ModuleList([nn.Conv2d(ch[i], k * k, 1) for i in range(scales)])
        s.ah = nn.ModuleList([nn.Conv2d(ch[i], 1, 1) for i in range(scales - 1)])
    def forward(s, c, f):
        feats = s.net(torch.cat([torch.log1p(c), f], 1)); rad = c; filt = []
        for i, h in enumerate(s.kh):
            if i > 0: rad = F.avg_pool2d(rad, 2)
            filt.append(apply_kernels(rad, torch.softmax(h(feats[i]), 1), s.k))
        out = filt[-1]
        for i in range(len(filt) - 2, -1, -1):
            a = torch.sigmoid(s.ah[i](feats[i])); fine = filt[i]
            low = F.interpolate(F.avg_pool2d(fine, 2), scale_factor=2, mode="nearest")
            out = fine - a * low + a * F.interpolate(out, scale_factor=2, mode="nearest")
        return out


class Decomp(nn.Module):
    def __init__(s, w):
        super().__init__(); s.net = UNet(3 + w, w); s.m = nn.Conv2d(w, 3, 1); s.l = Res(w); s.r = Res(w)
    def forward(s, c, f):
        u = s.net(torch.cat([torch.log1p(c), f], 1))[0]; m = torch.sigmoid(s.m(u)); left = m * c
        return (left, s.l(u)), (c - left, s.r(u))


class Model(nn.Module):
    def __init__(s, k, w):
        super().__init__(); s.k = k; s.enc = Encoder(w); s.dec = nn.ModuleList([Decomp(w) for _ in range(k - 1)]); s.den = Kpal(w, w)
    def forward(s, color, aux):
        nodes = {1: (color, s.enc(torch.cat([torch.log1p(color), aux], 1)))}
        for i in range(1, s.k):
            c, f = nodes.pop(i); l, r = s.dec[i - 1](c, f); nodes[2 * i] = l; nodes[2 * i + 1] = r
        leaves = [nodes[i] for i in range(s.k, 2 * s.k)]
        out = s.den(torch.cat([c for c, _ in leaves]), torch.cat([f for _, f in leaves]))
        return sum(out.chunk(len(leaves)))


class Sld(nn.Module):
    """S-LD, improved variant (src/model/sld.rs): per-sample 1x1 encoder (10 -> 32, leaky ReLU),
    context U-Net (half width) on the mean embedding, 1x1 partitioner -> softmax over L layers / S,
    per-layer sums of radiance and embeddings, layer features relu(1x1 (E_j, context) -> w), the
    shared KPAL denoiser on every layer's radiance, layers summed."""
    def __init__(s, layers, w):
        super().__init__(); ctx = max(w // 2, 1); s.L = layers
        s.enc = nn.Conv2d(10, 32, 1); s.ctx = UNet(32, ctx); s.part = nn.Conv2d(32 + ctx, layers, 1)
        s.feat = nn.Conv2d(32 + ctx, w, 1); s.den = Kpal(w, w)
    def forward(s, rad, aux):  # rad [B, S, 3, H, W], aux [B, S, 7, H, W]
        b, n, _, h, w = rad.shape
        x = torch.cat([torch.log1p(rad), aux], 2).reshape(b * n, 10, h, w)
        emb = F.leaky_relu(s.enc(x), 0.01).reshape(b, n, 32, h, w)
        context = s.ctx(emb.mean(1))[0]; c = context.shape[1]
        p = s.part(torch.cat([emb, context.unsqueeze(1).expand(b, n, c, h, w)], 2).reshape(b * n, 32 + c, h, w))
        wts = torch.softmax(p.reshape(b, n, s.L, h, w), 2) / n
        radiance = [(wts[:, :, j:j + 1] * rad).sum(1) for j in range(s.L)]
        feats = [F.relu(s.feat(torch.cat([(wts[:, :, j:j + 1] * emb).sum(1), context], 1))) for j in range(s.L)]
        out = s.den(torch.cat(radiance), torch.cat(feats))
        return sum(out.chunk(s.L))


# S-LD cases: (layers, width, batch, patch, samples per pixel).
SLD_CASES = {"sld-c4-cpu": (4, 8, 4, 32, 8), "sld-c4-paper-b1": (4, 64, 1, 128, 8)}

# (K, width, batch, patch) as in configs/cpu and configs/paper.
CASES = {
    "kpal-c-cpu": (1, 12, 8, 32), "ours-c2-cpu": (2, 12, 4, 32), "ours-c4-cpu": (4, 12, 2, 32),
    "kpal-c-paper": (1, 64, 12, 128), "ours-c2-paper": (2, 64, 6, 128), "ours-c4-paper": (4, 64, 3, 128),
    "kpal-c-paper-b1": (1, 64, 1, 128), "ours-c4-paper-b1": (4, 64, 1, 128),
}


def median(v):
    v = sorted(v); return v[len(v) // 2]


def timed(f, warm, least, cap):
    """Median time of f(): `warm` untimed runs, then at least `least` timed ones and more until
    3 s are timed or there are `cap` (the same rule as examples/bench.rs)."""
    for _ in range(warm):
        f()
    t = []
    while len(t) < least or (len(t) < cap and sum(t) < 3.0):
        s = time.perf_counter(); f(); t.append(time.perf_counter() - s)
    return median(t)


# (batch, cin, cout, px, kernel, stride) of every convolution kind in a paper-width KPAL-C
# training step: the same list as SHAPES in examples/conv_passes.rs.
CONV_PASS_SHAPES = [(1, 10, 64, 128, 3, 1), (1, 64, 64, 128, 3, 1), (1, 67, 64, 128, 3, 1), (1, 64, 128, 128, 2, 2),
                    (1, 128, 128, 64, 3, 1), (1, 128, 256, 64, 2, 2), (1, 256, 256, 32, 3, 1), (1, 384, 128, 64, 3, 1),
                    (1, 192, 64, 128, 3, 1), (1, 64, 25, 128, 1, 1)]


def conv_passes():
    """PyTorch's three passes of each convolution, one by one, as examples/conv_passes.rs: the
    forward with its ReLU, the input gradient, the weight (and bias) gradient, each through
    aten's convolution_backward with one output requested."""
    def tm(f):  # the same rule as conv_passes.rs: 1 warm-up, >= 5 runs, until 1 s is timed
        f(); t = []
        while len(t) < 5 or (len(t) < 200 and sum(t) < 1.0):
            s = time.perf_counter(); f(); t.append(time.perf_counter() - s)
        return median(t)
    print(f"{'B x Cin -> Cout x px, k/s':<28} {'forward':>9} {'d input':>9} {'d weight':>9}")
    tot = [0.0, 0.0, 0.0]; cb = torch.ops.aten.convolution_backward
    for b, ci, co, px, k, st in CONV_PASS_SHAPES:
        pad = k // 2 if st == 1 else 0
        x = torch.rand(b, ci, px, px) - 0.5; w = torch.rand(co, ci, k, k) - 0.5; bias = torch.rand(co)
        dy = torch.rand_like(torch.conv2d(x, w, bias, st, pad))
        args = (dy, x, w, [co], [st, st], [pad, pad], [1, 1], False, [0, 0], 1)
        with torch.no_grad():
            r = [tm(lambda: torch.relu(torch.conv2d(x, w, bias, st, pad))),
                 tm(lambda: cb(*args, [True, False, False])), tm(lambda: cb(*args, [False, True, True]))]
        tot = [a + v for a, v in zip(tot, r)]
        print(f"{f'{b} x {ci} -> {co} x {px}, {k}/{st}':<28}", *[f"{v * 1e3:>7.2f}ms" for v in r])
    print(f"{'sum':<28}", *[f"{v * 1e3:>7.2f}ms" for v in tot])


def main():
    ap = argparse.ArgumentParser(); ap.add_argument("case"); ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--infer-size", type=int, default=256); ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--channels-last", action="store_true"); ap.add_argument("--bf16", action="store_true")
    a = ap.parse_args(); torch.set_num_threads(a.threads); torch.manual_seed(0)
    amp = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if a.bf16 else contextlib.nullcontext
    fmt = (lambda t: t.contiguous(memory_format=torch.channels_last) if t.dim() == 4 else t) if a.channels_last else (lambda t: t)
    fmt_model = (lambda m: m.to(memory_format=torch.channels_last)) if a.channels_last else (lambda m: m)
    if a.case == "conv-passes":
        conv_passes()
        return
    if a.case == "unet":
        net = fmt_model(UNet(64, 64)); x = fmt(torch.ones(4, 64, 128, 128))
        with torch.no_grad(), amp():
            fwd = timed(lambda: net(x)[0].float().sum().item(), 2, a.iters, 40)

        def fwd_bwd():
            with amp():
                y = net(x)[0]
            y.float().sum().backward()
        fb = timed(fwd_bwd, 2, a.iters, 40)
        print(f"unet {fwd:.4f} {fb:.4f} {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")
        return
    if a.case in SLD_CASES:
        layers, w, b, p, spp = SLD_CASES[a.case]; model = fmt_model(Sld(layers, w))
        opt = torch.optim.Adam(model.parameters(), lr=1e-4, eps=1e-5)
        rad = torch.rand(b, spp, 3, p, p); aux = torch.rand(b, spp, 7, p, p); target = torch.ones(b, 3, p, p)

        def sld_step():
            with amp():
                d = model(rad, aux).float()
            loss = ((d - target).abs() / (d.abs() + target.abs() + 0.01)).mean()
            opt.zero_grad(); loss.backward(); opt.step()
        step = timed(sld_step, 2, a.iters, 40)
        n = a.infer_size; ri = torch.rand(1, spp, 3, n, n); ai = torch.rand(1, spp, 7, n, n)
        with torch.no_grad(), amp():
            inf = timed(lambda: model(ri, ai).float().sum().item(), 1, 3, 20) / (n * n / 1e6)
        print(f"{a.case} {step:.4f} {inf:.4f} {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")
        return
    k, w, b, p = CASES[a.case]
    model = fmt_model(Model(k, w)) if k > 1 else None
    if k == 1:
        enc, den = fmt_model(Encoder(w)), fmt_model(Kpal(w, w))
        fwd = lambda c, x: den(c, enc(torch.cat([torch.log1p(c), x], 1)))
        params = list(enc.parameters()) + list(den.parameters())
    else:
        fwd = model; params = list(model.parameters())
    opt = torch.optim.Adam(params, lr=1e-4, eps=1e-5)
    c = fmt(torch.rand(b, 3, p, p)); aux = fmt(torch.rand(b, 7, p, p)); target = torch.ones(b, 3, p, p)

    phases = [[], [], []]

    def step_once():
        t0 = time.perf_counter()
        with amp():
            d = fwd(c, aux).float()
        loss = ((d - target).abs() / (d.abs() + target.abs() + 0.01)).mean()
        t1 = time.perf_counter(); opt.zero_grad(); loss.backward()
        t2 = time.perf_counter(); opt.step()
        for v, x in zip(phases, [t1 - t0, t2 - t1, time.perf_counter() - t2]): v.append(x)
    step = timed(step_once, 2, a.iters, 40)
    print("train step phases (medians): forward+loss %.4f s, backward %.4f s, Adam %.4f s"
          % tuple(median(v[2:]) for v in phases), file=sys.stderr)
    n = a.infer_size; ci = fmt(torch.rand(1, 3, n, n)); ai = fmt(torch.rand(1, 7, n, n))
    with torch.no_grad(), amp():
        inf = timed(lambda: fwd(ci, ai).float().sum().item(), 1, 3, 20) / (n * n / 1e6)
    print(f"{a.case} {step:.4f} {inf:.4f} {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")


if __name__ == "__main__":
    main()
