"""`python -m o3n_ref selfcheck`: the properties the synthetic world and the training path
promise, checked (exits non-zero on the first failure):

1. a frame is a pure function of its seed (two generations are byte-identical);
2. ground truth and image agree: most observed occupied voxel centres project (SPEC section 2)
   onto a pixel of their own class;
3. the 8 augmentations keep image and ground truth consistent (within the one-pixel shift the
   mirror gives voxel centres on pixel borders);
4. trainable.chunked_scan equals the reference's step-by-step selective scan (float64);
5. TrainParams folds its batch norms exactly: its eval-mode forward equals the reference's
   forward on the exported checkpoint;
6. the committed text embeddings are unit rows, one per teacher class;
and prints the time a frame takes to generate.
"""
import time

import numpy as np
import torch

from . import b05_psm, dataset, model, render, spec, tables, teacher, train, trainable
from .params import Params


def _check(ok, what):
    print(("ok   " if ok else "FAIL ") + what, flush=True)
    if not ok:
        raise SystemExit(f"selfcheck failed: {what}")


def projection_agreement(frame):
    cal = tables.Calibration()
    R = cal.rotation()
    L = frame["labels_ext"]
    hits, n = 0, 0
    for ix, iy, iz in zip(*np.nonzero((L != 0) & (L != 255))):
        u, v, ok = tables.project(cal, R, tables.cube_centre(cal, ix, iy, iz, 1))
        if ok:
            n += 1
            hits += frame["cls"][v, u] == L[ix, iy, iz]
    return hits / max(n, 1)


def main():
    t0 = time.perf_counter()
    a = dataset.make_frame(123)
    dt = time.perf_counter() - t0
    b = dataset.make_frame(123)
    _check(all(np.array_equal(a[k], b[k]) for k in a), "frames are deterministic by seed")
    print(f"     one frame (render + ground truth + pairs): {dt:.2f} s")
    agree = projection_agreement(a)
    _check(agree > 0.7, f"voxel centres project onto their own class ({agree:.1%})")
    base = projection_agreement(a)
    worst = 1.0
    for k in range(4):
        for flip in (False, True):
            worst = min(worst, projection_agreement(train.augment(a, k, flip)) / base)
    # Yaw by 96 columns is exact; the mirror moves voxel centres that sit exactly on a pixel
    # border (SPEC's floor(... + eps) tie rule is not mirror-symmetric) by one pixel.
    _check(worst > 0.95, f"augmentations keep image and labels aligned (worst ratio {worst:.3f})")

    g = torch.Generator().manual_seed(0)
    u = torch.randn(32, 2880, generator=g, dtype=torch.float64)
    dl = torch.rand(32, 2880, generator=g, dtype=torch.float64) * 2
    A = -torch.rand(32, generator=g, dtype=torch.float64) * 4
    B = torch.randn(2880, generator=g, dtype=torch.float64)
    ref = b05_psm.selective_scan(u, dl, A, B)
    d = float((trainable.chunked_scan(u, dl, A, B) - ref).abs().max() / ref.abs().max())
    _check(d < 1e-12, f"chunked scan equals the step-by-step scan (rel. {d:.1e})")

    P = trainable.TrainParams(trainable.initial_state(5))
    tabs = tables.all_tables(tables.Calibration())
    names = list(spec.QUADOCC[1:])
    text = torch.as_tensor(teacher.text(names)).double()
    from .vocab import Vocab
    with trainable.scan_patched():
        for _ in range(3):      # some batch-norm statistics
            P.t[model.PROTOTYPES] = P.t[model.PROTOTYPES].detach()
            model.forward(P, a["image"], tabs, lambda p: Vocab.compile(names, text, p))
        P.training = False
        with torch.no_grad():
            o1, _ = model.forward(P, a["image"], tabs, lambda p: Vocab.compile(names, text, p))
    Q = Params.load(P.export_state(), torch.float32)
    with torch.no_grad():
        o2, _ = model.forward(Q, a["image"], tabs, lambda p: Vocab.compile(names, text, p))
    worst = max(float((o1[k].double() - o2[k].double()).abs().max() / o2[k].double().abs().max().clamp_min(1e-12))
                for k in o2 if k != "13_labels")
    # float32 both ways, the fold reorders products: differences of a few 1e-5 per block add up.
    _check(worst < 1e-3, f"folded checkpoint reproduces the training model (rel. {worst:.1e})")

    t = teacher.text(teacher.NAMES)
    _check(t.shape == (len(teacher.NAMES), spec.EMB) and np.allclose(np.linalg.norm(t, axis=1), 1, atol=1e-5),
           f"text embeddings: {t.shape[0]} unit rows of {t.shape[1]}")
    print("all checks passed")
