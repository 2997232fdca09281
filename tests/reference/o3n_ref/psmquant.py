"""`psmquant --checkpoint C --image I.png [--image ...] [--full]`: the int8 scheme of SPEC
section 10 simulated in float64 on the P-SMamba stack (blocks 5 and 6), independently of the
Rust core, with the 2D part and FLoSP exact and blocks 7-12 in float on the perturbed stack.

Per block 5-12 it prints the SQNR against the float run (signal and noise energy summed over
the images) for: weights only (int8 symmetric per output channel, max-abs), every P-SMamba
activation the core quantises rounded to int8 per tensor (this image's min / max widened to 0,
or the clipped range minimising that tensor's squared error), and white noise at 30 dB added to
the cylinder features (block 4) with no quantisation. `--full` adds: all but GATED, all but the
residual stream X1..X4, a function-preserving per-channel rescaling of the LayerNorm outputs
into their consumers (two rules), one tensor at a time, all but one tensor, and noise on the
cost volume (white, and smoothed by two 3x3x3 box filters) to show OCA's sensitivity to it.
The x_proj output, dt_proj, the fuse convs, silu(z) inside the gate and the biases stay float
(f32 islands or i32 in the core). docs/QUANTIZATION.md has the tables."""
import math
import sys
import time
from pathlib import Path

import torch

from . import (b00_input, b01_encoder, b02_decoder, b03_flosp_cube, b04_flosp_cylinder,
               b07_voxelise, b08_unet, b09_occ_head, b10_distiller, b11_cost, b12_oca,
               export, golden, spec, tables)
from .b05_psm import selective_scan
from .ops import conv1x1_2d, dw_polar, dw_polar_bn, gelu_tanh, silu, softplus
from .params import Params

BLOCK_T = ['DW1', 'X1', 'LN1', 'A', 'Z', 'CONV', 'U', 'GATED', 'OUT', 'X2', 'DW2', 'X3',
           'LN2', 'FC1', 'GELU', 'FC2', 'X4']
PDOWN_T = ['PW1', 'PDW', 'PW2']
ALL_T = set(BLOCK_T + PDOWN_T)
RESID = {'X1', 'X2', 'X3', 'X4'}


# ---------------------------------------------------------------- quantisers
def _q(y, lo, hi):
    s = (hi - lo) / 255 or 1.0
    z = min(max(round(-128 - lo / s), -128), 127)
    return ((torch.round(y / s) + z).clamp(-128, 127) - z) * s


def fq(y, mode):
    lo, hi = min(y.min().item(), 0.0), max(y.max().item(), 0.0)
    if mode == 'minmax':
        return _q(y, lo, hi)
    err = lambda l, h: (_q(y, l, h) - y).pow(2).sum().item()
    grid = [2 ** (-k / 8) for k in range(0, 41)]          # 1 .. 1/32
    a = min(grid, key=lambda a: err(lo * a, hi * a))
    b = min(grid, key=lambda b: err(lo * a * b, hi * a))   # refine lo, then hi
    c = min(grid + [1 / g for g in grid[1:9]], key=lambda c: err(lo * a * b, hi * a * c))
    return _q(y, lo * a * b, hi * a * c)


def fq_weight(w):
    m = w.abs().reshape(w.shape[0], -1).max(dim=1).values.clamp_min(1e-12)
    s = (m / 127).reshape([-1] + [1] * (w.dim() - 1))
    return torch.round(w / s).clamp(-127, 127) * s


QW_SUFFIX = ('.dw1.weight', '.dw2.weight', '.ssm.in_proj.weight', '.ssm.conv.weight',
             '.ssm.x_proj.weight', '.ssm.out_proj.weight', '.mlp.fc1.weight', '.mlp.fc2.weight')


def quant_weights(P):
    t = dict(P.t)
    for k, v in P.t.items():
        if (k.startswith(('psm1.', 'psm2.')) and k.endswith(QW_SUFFIX)) or \
           k in ('pdown.pw1.weight', 'pdown.dw.weight', 'pdown.pw2.weight'):
            t[k] = fq_weight(v)
    return Params(t, None, P.dtype)


# ---------------------------------------------------------------- hooked forward
class Cfg:
    quant = set()      # tensor kinds quantised
    mode = 'minmax'
    record = None      # dict name -> per-channel max |.| (float runs, for smoothing)
    noise_db = None
    cost_noise = None  # None, 'white' or 'smooth': noise at COST_NOISE_DB on the cost volume
    gen = None


COST_NOISE_DB = 42.7  # the cost's SQNR in the core's int8 pass on the trained model


C = Cfg()


def T(name, y, ch_axis=0):
    kind = name.rsplit('.', 1)[1]
    if C.record is not None:
        dims = [d for d in range(y.dim()) if d != ch_axis]
        C.record[name] = y.abs().amax(dim=dims)
    return fq(y, C.mode) if kind in C.quant else y


def ssm(P, name, x, bname):
    c, R, Pn = x.shape
    D, r, N, L = 2 * c, spec.dt_rank(c), 1, R * Pn
    xl = x.reshape(c, L).t()
    az = P.linear(f"{name}.in_proj", xl, c, 2 * D, bias=False)
    a = T(bname + '.A', az[:, :D], 1)
    z = T(bname + '.Z', az[:, D:], 1)
    a = a.t().reshape(D, R, Pn)
    u = T(bname + '.U', silu(T(bname + '.CONV', dw_polar(P, f"{name}.conv", a))))
    ul = u.reshape(D, L).t()
    # f32 island: x_proj accumulators, dt_proj, softplus, scan, fusion, y, out_norm, silu(z)
    xdbc = P.linear(f"{name}.x_proj", ul, D, r + 2 * N, bias=False)
    dr, B, Cc = xdbc[:, :r], xdbc[:, r:r + N], xdbc[:, r + N:]
    dt_w = P.get(f"{name}.dt_proj.weight", (D, r))
    dt_b = P.get(f"{name}.dt_proj.bias", (D,))
    A = -torch.exp(P.get(f"{name}.A_log", (D, N)))[:, 0]
    Dskip = P.get(f"{name}.D", (D,))
    delta = softplus(dr @ dt_w.t() + dt_b)
    h = selective_scan(ul.t(), delta.t(), A, B[:, 0]).reshape(D, R, Pn)
    hf = 0
    for k in (1, 3, 5):
        hf = hf + dw_polar(P, f"{name}.fuse{k}", h, dilation=k, bias=False)
    y = Cc[:, 0][None, :] * hf.reshape(D, L) + Dskip[:, None] * ul.t()
    y = T(bname + '.GATED', P.layer_norm(f"{name}.out_norm", y.t(), D) * silu(z), 1)
    out = T(bname + '.OUT', P.linear(f"{name}.out_proj", y, D, c, bias=False), 1)
    return out.t().reshape(c, R, Pn)


def block(P, n, x):
    c, R, Pn = x.shape
    x = T(n + '.X1', x + T(n + '.DW1', dw_polar(P, f"{n}.dw1", x)))
    xn = T(n + '.LN1', P.layer_norm(f"{n}.ln1", x.reshape(c, -1).t(), c), 1)
    x = T(n + '.X2', x + ssm(P, f"{n}.ssm", xn.t().reshape(c, R, Pn), n))
    x = T(n + '.X3', x + T(n + '.DW2', dw_polar(P, f"{n}.dw2", x)))
    xl = T(n + '.LN2', P.layer_norm(f"{n}.ln2", x.reshape(c, -1).t(), c), 1)
    m = T(n + '.GELU', gelu_tanh(T(n + '.FC1', P.linear(f"{n}.mlp.fc1", xl, c, 4 * c), 1)), 1)
    m = T(n + '.FC2', P.linear(f"{n}.mlp.fc2", m, 4 * c, c), 1)
    return T(n + '.X4', x + m.t().reshape(c, R, Pn))


def head(P, img, tabs):
    x = b00_input.forward(img, P.dtype)
    dec = b02_decoder.forward(P, b01_encoder.forward(P, x))
    return b03_flosp_cube.forward(dec, tabs), b04_flosp_cylinder.forward(P, dec, tabs)


def tail(P, vc1, bp1, tabs, vocab):
    out = {}
    if C.noise_db is not None:
        std = bp1.pow(2).mean().sqrt() / 10 ** (C.noise_db / 20)
        bp1 = bp1 + std * torch.randn(bp1.shape, generator=C.gen, dtype=bp1.dtype)
    x = bp1
    for i in range(spec.DEPTHS[0]):
        x = block(P, f"psm1.{i}", x)
    out['05_psm_stage1'] = s1 = x
    c = x.shape[0]
    x = T('pdown.PW1', conv1x1_2d(P, "pdown.pw1", x, c, relu_out=True))
    x = T('pdown.PDW', dw_polar_bn(P, "pdown.dw", x, stride=2))
    x = T('pdown.PW2', conv1x1_2d(P, "pdown.pw2", x, 2 * c))
    for i in range(spec.DEPTHS[1]):
        x = block(P, f"psm2.{i}", x)
    out['06_psm_stage2'] = s2 = x
    out['07_voxelise_l2'] = phi2 = b07_voxelise.forward(
        P, "vox1", s1, 2 * spec.F3D, 2, tabs["p2c_l2_cell"], tabs["p2c_l2_slot"])
    out['07_voxelise_l3'] = phi3 = b07_voxelise.forward(
        P, "vox2", s2, 4 * spec.F3D, 1, tabs["p2c_l3_cell"], tabs["p2c_l3_slot"])
    out['08_unet'] = v3d = b08_unet.forward(P, vc1, phi2, phi3)
    out['09_occupancy_logits'] = b09_occ_head.forward(P, v3d)
    out['10_distiller_hidden'] = h = b10_distiller.hidden(P, v3d)
    V = b10_distiller.embed(P, h)
    Tm = vocab.aligned.to(P.dtype)
    out['11_cost'] = cost = b11_cost.forward(V, Tm)
    if C.cost_noise is not None:
        nz = torch.randn(cost.shape, generator=C.gen, dtype=cost.dtype)
        if C.cost_noise == 'smooth':
            for _ in range(2):
                nz = torch.nn.functional.avg_pool3d(nz[None], 3, 1, 1)[0]
        nz = nz / nz.pow(2).mean().sqrt()
        cost = cost + nz * cost.pow(2).mean().sqrt() / 10 ** (COST_NOISE_DB / 20)
    out['12_oca'] = b12_oca.forward(P, cost, v3d, Tm)
    return out


# ---------------------------------------------------------------- smoothing
SMOOTH_PAIRS = [  # (recorded kind, LayerNorm producing it, linear consuming it)
    ('GATED', 'ssm.out_norm', 'ssm.out_proj'),
    ('LN1', 'ln1', 'ssm.in_proj'),
    ('LN2', 'ln2', 'mlp.fc1'),
]


def smoothed(P, rec, alpha):
    """Function-preserving: LN gamma, beta / s_c; consumer weight column c * s_c.
    alpha None: s_c = sqrt(amax_c / mean amax); else SmoothQuant s_c = amax^a / wmax^(1-a)."""
    t = dict(P.t)
    blocks = sorted({k.rsplit('.', 1)[0] for k in rec if k.startswith('psm')})
    for b in blocks:
        for kind, ln, lin in SMOOTH_PAIRS:
            am = rec[f"{b}.{kind}"].clamp_min(1e-8)
            W = t[f"{b}.{lin}.weight"]
            if alpha is None:
                s = (am / am.mean()).sqrt()
            else:
                wm = W.abs().amax(dim=0).clamp_min(1e-8)
                s = am ** alpha / wm ** (1 - alpha)
                s = s / s.log().mean().exp()
            t[f"{b}.{ln}.weight"] = t[f"{b}.{ln}.weight"] / s
            t[f"{b}.{ln}.bias"] = t[f"{b}.{ln}.bias"] / s
            t[f"{b}.{lin}.weight"] = W * s[None, :]
    return Params(t, None, P.dtype)


# ---------------------------------------------------------------- driver
KEYS = ['05_psm_stage1', '06_psm_stage2', '07_voxelise_l2', '07_voxelise_l3', '08_unet',
        '09_occupancy_logits', '10_distiller_hidden', '11_cost', '12_oca']


def db(s, n):
    return 10 * math.log10(s / max(n, 1e-300))


def report(ckpt, images, full):
    """Prints the table for checkpoint `ckpt` on the panoramas `images` (paths)."""
    imgs = list(images)
    P = export.load(ckpt)
    tabs = tables.all_tables(tables.Calibration())
    vocab = export.default_vocab(0)(P.get("nma.prototypes", (len(spec.QUADOCC) - 1, spec.EMB)))
    PW = quant_weights(P)
    # variant name -> (params builder(image stats), quantised kinds, clip modes)
    variants = [('W only', 'W', set(), ['minmax']),
                ('1 all', 'W', ALL_T, ['minmax', 'mse']),
                ('5 noise 30dB @04', 'F', set(), ['minmax'])]
    if full:
        variants[2:2] = [
            ('2 all but GATED', 'W', ALL_T - {'GATED'}, ['minmax', 'mse']),
            ('3 all but X1..X4', 'W', ALL_T - RESID, ['minmax', 'mse']),
            ('4a smooth sqrt(amax/mean)', 'S0', ALL_T, ['minmax', 'mse']),
            ('4b smooth SQ a=0.5', 'S5', ALL_T, ['minmax', 'mse']),
            ('4c smooth SQ a=0.5, all but X1..X4', 'S5', ALL_T - RESID, ['minmax', 'mse'])]
        variants += [('only X1..X4 (cf. bound.py)', 'F', RESID, ['minmax', 'mse'])]
        variants += [(f'only {k}', 'F', {k}, ['minmax']) for k in BLOCK_T + PDOWN_T]
        variants += [(f'all but {k}', 'W', ALL_T - {k}, ['minmax']) for k in
                     ['X1', 'LN1', 'U', 'GATED', 'X2', 'X3', 'LN2', 'X4', 'FC2', 'Z', 'A', 'OUT']]
        variants += [(f'6 cost noise {COST_NOISE_DB} dB {k}, no quantisation', 'F', set(),
                      ['minmax']) for k in ('white', 'smooth')]
    acc = {}
    checks = []
    for ip, path in enumerate(imgs):
        t0 = time.time()
        img = golden.read_image(path)
        vc1, bp1 = head(P, img, tabs)
        C.quant, C.noise_db, C.cost_noise, C.record = set(), None, None, {}
        ref = tail(P, vc1, bp1, tabs, vocab)
        rec, C.record = C.record, None
        Ps = {'F': P, 'W': PW}
        if full:
            for tag, alpha in (('S0', None), ('S5', 0.5)):
                Pf = smoothed(P, rec, alpha)
                o = tail(Pf, vc1, bp1, tabs, vocab)
                checks.append((tag, min(db(ref[k].pow(2).sum().item(),
                                           (ref[k] - o[k]).pow(2).sum().item()) for k in KEYS)))
                Ps[tag] = quant_weights(Pf)
        for name, ptag, quant, modes in variants:
            for mode in modes:
                C.quant, C.mode = quant, mode
                C.noise_db = 30.0 if name.startswith('5') else None
                C.cost_noise = ('smooth' if 'smooth' in name else 'white') if name.startswith('6') else None
                C.gen = torch.Generator().manual_seed(1000 + ip)
                o = tail(Ps[ptag], vc1, bp1, tabs, vocab)
                for k in KEYS:
                    s, n = acc.get((name, mode, k), (0.0, 0.0))
                    acc[(name, mode, k)] = (s + ref[k].pow(2).sum().item(),
                                            n + (ref[k] - o[k]).pow(2).sum().item())
        print(f'# image {Path(path).name} done in {time.time() - t0:.0f}s', file=sys.stderr, flush=True)
    C.noise_db, C.cost_noise = None, None
    print(f'\n## {Path(ckpt).name}, {len(imgs)} images\n')
    if checks:
        print('rescaled float vs float, min over blocks 05-12 and images: ' +
              ', '.join(f'{t} {min(v for tt, v in checks if tt == t):.1f} dB' for t in ('S0', 'S5')))
    short = ['05', '06', '07 l2', '07 l3', '08', '09', '10', '11', '12']
    print('\n| variant | clip | ' + ' | '.join(short) + ' |')
    print('|---|---|' + '---:|' * len(short))
    for name, _, _, modes in variants:
        for mode in modes:
            print(f'| {name} | {mode} | ' + ' | '.join(
                f'{db(*acc[(name, mode, k)]):.1f}' for k in KEYS) + ' |')



# ---------------------------------------------------------------- OCA (`--oca`)
# OCA's int8 tensors as the core quantises them (o3n_core::qtensor::oca), in forward order.
OCA_T = ['GS', 'EMBED', 'FUSE'] + [f'ASPP{d}_{k}' for d in (1, 2, 3)
                                    for k in ('dw1', 'pw1', 'dw2', 'pw2')] + \
        ['ASPP_SUM', 'LN1', 'X1', 'LN2', 'FC1', 'FC2', 'X2', 'HEAD']


def _oca_aspp(P, name, x, t):
    y = 0
    for d in (1, 2, 3):
        dd, c = (d, d, d), x.shape[0]
        a = t(f'ASPP{d}_dw1', b12_oca.conv3d(P, f"{name}.{d}.dw1", x, c, dilation=dd, groups=c,
                                             bn=False))
        a = t(f'ASPP{d}_pw1', b12_oca.conv1x1_3d(P, f"{name}.{d}.pw1", a, c, relu_out=True))
        a = t(f'ASPP{d}_dw2', b12_oca.conv3d(P, f"{name}.{d}.dw2", a, c, dilation=dd, groups=c,
                                             bn=False))
        y = y + t(f'ASPP{d}_pw2', b12_oca.conv1x1_3d(P, f"{name}.{d}.pw2", a, c))
    return t('ASPP_SUM', b12_oca.relu(x + y))


def oca_forward(P, cost, v3d, T, t):
    """b12_oca.forward with `t(kind, y)` applied to every tensor the core stores as int8."""
    nc, spatial, d = cost.shape[0], cost.shape[1:], spec.D_O
    gs = t('GS', b12_oca.conv1x1_3d(P, "oca.gs", v3d, b12_oca.GUIDE, relu_out=True))
    xs = []
    for l in range(nc):
        x = t('EMBED', b12_oca.conv3d(P, "oca.embed", cost[l:l + 1], d, relu_out=True))
        x = t('FUSE', b12_oca.conv1x1_3d(P, "oca.fuse", torch.cat([x, gs]), d, relu_out=True))
        xs.append(_oca_aspp(P, "oca.aspp", x, t))
    x = torch.stack(xs).reshape(nc, d, -1).permute(2, 0, 1)
    gt = b12_oca.guidance(P, T)[None].expand(x.shape[0], nc, b12_oca.GUIDE)
    xn = t('LN1', P.layer_norm("oca.ln1", x, d))
    qk_in = torch.cat([xn, gt], dim=-1)
    q = b12_oca.elu1(P.linear("oca.q", qk_in, d + b12_oca.GUIDE, d))
    k = b12_oca.elu1(P.linear("oca.k", qk_in, d + b12_oca.GUIDE, d))
    v = P.linear("oca.v", xn, d, d)
    S = torch.einsum("sma,smb->sab", k, v)
    z = k.sum(dim=1)
    o = torch.einsum("sla,sab->slb", q, S) / (torch.einsum("sla,sa->sl", q, z)[..., None] + 1e-6)
    x = t('X1', x + o)
    m = t('FC1', b12_oca.relu(P.linear("oca.mlp.fc1", t('LN2', P.layer_norm("oca.ln2", x, d)),
                                       d, 2 * d, relu_after=True)))
    x = t('X2', x + t('FC2', P.linear("oca.mlp.fc2", m, 2 * d, d)))
    x = x.permute(1, 2, 0).reshape((nc, d) + tuple(spatial))
    logits = t('HEAD', torch.stack([b12_oca.conv3d(P, "oca.head", x[l], 1, bn=False)[0]
                                    for l in range(nc)]))
    return torch.softmax(logits + cost, dim=0)


def oca_report(ckpt, images, texts, rows=None):
    """`psmquant --oca`: SQNR of OCA's p against float, everything before OCA exact, with OCA's
    int8 tensors rounded at each image's own min / max (all, one at a time, all but one), and
    with white noise on the cost volume at its SQNR in the core's int8 pass instead (no
    rounding). `texts`: the
    vocabulary's text embeddings (.npy, names.txt beside it); `rows`: only the first so many."""
    import numpy as np
    from .vocab import Vocab
    P = export.load(ckpt)
    tabs = tables.all_tables(tables.Calibration())
    protos = P.get("nma.prototypes", (len(spec.QUADOCC) - 1, spec.EMB))
    names = [n.strip() for n in open(Path(texts).with_name('names.txt')) if n.strip()][:rows]
    text = torch.as_tensor(np.load(texts)).double()[:len(names)]
    T = Vocab.compile(names, text, protos).aligned.to(P.dtype)
    variants = [('all', set(OCA_T))] + [(f'only {k}', {k}) for k in OCA_T] + \
        [(f'all but {k}', set(OCA_T) - {k}) for k in OCA_T] + [(f'none; white noise at {COST_NOISE_DB} dB on the cost volume', set())]
    acc = {}
    for ip, path in enumerate(images):
        img = golden.read_image(path)
        vc1, bp1 = head(P, img, tabs)
        C.quant, C.noise_db, C.cost_noise, C.record = set(), None, None, None
        out = tail(P, vc1, bp1, tabs, Vocab.compile(names, text, protos))
        cost, v3d = out['11_cost'], out['08_unet']
        ref = oca_forward(P, cost, v3d, T, lambda k, y: y)
        for name, on in variants:
            c = cost
            if name.startswith('none; white noise'):
                g = torch.Generator().manual_seed(2000 + ip)
                c = cost + torch.randn(cost.shape, generator=g, dtype=cost.dtype) * \
                    cost.pow(2).mean().sqrt() / 10 ** (COST_NOISE_DB / 20)
            p = oca_forward(P, c, v3d, T, lambda k, y: fq(y, 'minmax') if k in on else y)
            s, n = acc.get(name, (0.0, 0.0))
            acc[name] = (s + ref.pow(2).sum().item(), n + (ref - p).pow(2).sum().item())
        print(f'# image {Path(path).name} done', file=sys.stderr, flush=True)
    print(f'\n## {Path(ckpt).name}, OCA, {len(images)} images\n')
    print('| OCA tensors rounded (per-image min / max) | 12_oca SQNR (dB) |\n|---|---:|')
    for name, _ in variants:
        print(f'| {name} | {db(*acc[name]):.1f} |')
