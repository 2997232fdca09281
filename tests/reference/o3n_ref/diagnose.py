"""`python -m o3n_ref diagnose`: where a checkpoint's object voxels go wrong (issue #18), on the
frames of an `o3n eval` folder (dataset.py's eval layout with frame.json, so each frame's scene
is rebuilt from its seed).

Everything is scored as `evaluate` scores (six QuadOcc names, unobserved voxels left out, TP,
FP, FN summed over frames), broken down by:

- distance: horizontal distance of the voxel centre from the camera (SPEC voxel frame, camera
  at the origin) in 0-4, 4-8, 8-12.8 m, and the grid's corners beyond 12.8 m;
- height: the 8 z-layers of the QuadOcc range (layer 0 = [-1.2, -0.8] m holds the ground);
- object size: per instance (a vehicle's wheels, body and cabin, a person's three parts are
  one), the pixels of the 384 x 96 band whose first hit is the instance, against the share of
  its observed voxels labelled its class (recall) and labelled occupied;

plus what the ground truth of each class is inside the grid (observed against 255, at the grid
border, surface shells, pixels whose surface lies inside the grid at all), where each class's
voxels go (the occupancy head's channel; for those it calls unknown, the novel branch's
choice, with cos + p and with the cosine alone), and two oracles:

- oracle occupancy: the ground truth's five occupancy labels (empty, person, vegetation,
  terrain, unknown) replace the head's argmax; the novel branch names the unknown voxels as
  the model would (cos + p, and the cosine alone). If the classes come out, the semantic branch
  has them and the occupancy head loses them;
- oracle naming: the head's argmax is kept, and every voxel it calls unknown takes its true
  novel class (vehicle, road, building) where it has one: the best the novel branch could do
  on this head.

The forward pass is model.forward in float32 with the training path's closed-form scan
(trainable.scan_patched; equal to the loop to rounding), as `evaluate` otherwise runs it.
"""
import json
import time
from pathlib import Path

import numpy as np
import torch

from . import dataset, evaluate, model, render, scenes, spec, tables, trainable, world
from .train import OCC_OF_EXT

NAMES = ("vehicle", "person", "road", "building", "vegetation", "terrain")
QID = {n: i for i, n in enumerate(spec.QUADOCC) if i > 0}
DIST_BINS = ((0.0, 4.0), (4.0, 8.0), (8.0, 12.8), (12.8, 99.0))
SIZE_BINS = (0, 100, 300, 1000, 3000, 10 ** 9)
OBJECTS = ("vehicle", "person", "building", "box")


def voxel_centres(z_min=spec.QUADOCC_Z[0], scale=1):
    xs, ys, zs = render.voxel_axes(z_min, scale)
    return np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1)


def horizontal_distance():
    c = voxel_centres()
    return np.hypot(c[..., 0], c[..., 1])


def instances(scene):
    """Object index -> instance index: parts of one class whose footprint centres lie within
    1 m are one instance (a vehicle's parts share its spot up to 0.74 m, a person's exactly;
    two vehicles stand at least 3.8 m apart)."""
    inst = np.full(len(scene.objects), -1, np.int64)
    centres, classes = [], []
    for i, ob in enumerate(scene.objects):
        c = np.asarray(ob.c[:2], float)
        for k, (cc, kc) in enumerate(zip(centres, classes)):
            if kc == ob.cls and np.hypot(*(c - cc)) < 1.0:
                inst[i] = k
                break
        else:
            inst[i] = len(centres)
            centres.append(c)
            classes.append(ob.cls)
    return inst, np.array(centres).reshape(-1, 2), np.array(classes, np.int64)


def merge(y, cost, p, novel, use_p=True):
    """SPEC section 7's merge on numpy arrays, the six-name vocabulary: y (64 x 64 x 8 channel
    argmax) -> QuadOcc ids. Base channels by name; unknown takes argmax over the novel entries
    of cos (+ p) at half resolution, upsampled by 2."""
    out = np.zeros(y.shape, np.int64)
    for k, n in ((1, "person"), (2, "vegetation"), (3, "terrain")):
        out[y == k] = QID[n]
    score = cost[novel] + (p[novel] if use_p else 0.0)
    best = np.array([QID[NAMES[i]] for i in novel])[score.argmax(0)]
    up = best.repeat(2, 0).repeat(2, 1).repeat(2, 2)
    out[y == 4] = up[y == 4]
    return out


def shell(mask):
    """Voxels of `mask` with a 6-neighbour outside it (inside the grid)."""
    s = np.zeros_like(mask)
    for ax in range(3):
        for d in (1, -1):
            nb = np.roll(mask, d, ax)
            edge = [slice(None)] * 3
            edge[ax] = 0 if d == 1 else -1
            nb[tuple(edge)] = True               # the grid's own faces do not make a shell
            s |= mask & ~nb
    return s


class Counter:
    def __init__(self):
        self.v = {}

    def add(self, key, n=1):
        self.v[key] = self.v.get(key, 0) + int(n)

    def __getitem__(self, key):
        return self.v.get(key, 0)


def run(P, frames, log=None):
    tabs = tables.all_tables(tables.Calibration())
    vocab = evaluate.vocabulary(P, list(NAMES))
    novel = vocab.novel_entries()
    dist = horizontal_distance()
    dbin = np.digitize(dist, [b[1] for b in DIST_BINS[:-1]])
    zlay = np.broadcast_to(np.arange(spec.NZ), dist.shape)
    border = np.zeros(dist.shape, bool)
    border[[0, -1], :, :] = True
    border[:, [0, -1], :] = True
    rays = scenes.rays().reshape(-1, 3)
    conf = {k: evaluate.Confusion(len(spec.QUADOCC)) for k in
            ["model", "model_cos", "oracle_occ", "oracle_occ_cos", "oracle_name"]
            + [f"d{i}" for i in range(len(DIST_BINS))] + [f"z{k}" for k in range(spec.NZ)]}
    n_ext = len(world.CLASSES)
    occ_to = np.zeros((n_ext, 5), np.int64)              # ext class -> head channel
    nov_to = np.zeros((n_ext, 2, 3), np.int64)           # ... called unknown -> novel name
    size_rows = []                                       # (cls, pixels, distance, voxels, right, occupied)
    gt = Counter()
    t0 = time.time()
    for fi, f in enumerate(frames):
        seed = int(f["meta"]["seed"])
        scene = world.random_scene(seed, dense=dataset.is_dense(seed))
        with torch.no_grad(), trainable.scan_patched():
            out, _ = model.forward(P, f["image"], tabs, vocab)
        y = out["09_occupancy_logits"].argmax(0).numpy()
        cost, p = out["11_cost"].numpy(), out["12_oca"].numpy()
        lab, ext = f["labels"], f["labels_ext"]
        pred = merge(y, cost, p, novel)
        pred_cos = merge(y, cost, p, novel, use_p=False)
        yo = np.where(ext == 255, 0, OCC_OF_EXT[ext])
        conf["model"].add(lab, pred)
        conf["model_cos"].add(lab, pred_cos)
        conf["oracle_occ"].add(lab, merge(yo, cost, p, novel))
        conf["oracle_occ_cos"].add(lab, merge(yo, cost, p, novel, use_p=False))
        named = np.where((y == 4) & np.isin(lab, [QID[n] for n in spec.NOVEL]), lab, pred)
        conf["oracle_name"].add(lab, named)
        for i in range(len(DIST_BINS)):
            conf[f"d{i}"].add(np.where(dbin == i, lab, 255), pred)
        for k in range(spec.NZ):
            conf[f"z{k}"].add(np.where(zlay == k, lab, 255), pred)
        m = ext != 255
        np.add.at(occ_to, (ext[m].astype(np.int64), y[m]), 1)
        u = m & (y == 4)
        for j, pr in enumerate((pred, pred_cos)):
            for c in range(1, n_ext):
                sel = u & (ext == c)
                for q, n in enumerate(spec.NOVEL):
                    nov_to[c, j, q] += int((sel & (pr == QID[n])).sum())
        # ground truth inside the grid: before observation, observed, border, shells
        wl = render.world_labels(scene)
        for c in range(1, n_ext):
            w = wl == c
            o = w & (ext == c)
            name = world.CLASSES[c]
            gt.add((name, "world"), w.sum())
            gt.add((name, "observed"), o.sum())
            gt.add((name, "observed_border"), (o & border).sum())
            gt.add((name, "observed_shell"), (o & shell(w)).sum())
            gt.add((name, "observed_ground_layer"), o[..., 0].sum())
            gt.add((name, "observed_beyond_8m"), (o & (dist >= 8.0)).sum())
        # pixels: which instance each pixel's first surface belongs to, and whether that
        # surface lies inside the grid
        t, who, _ = render.trace(scene, np.zeros(3), rays)
        hit = t[:, None] * rays
        in_grid = (np.isfinite(t) & (np.abs(hit[:, 0]) < spec.XY_MAX) & (np.abs(hit[:, 1]) < spec.XY_MAX)
                   & (hit[:, 2] >= spec.QUADOCC_Z[0]) & (hit[:, 2] < spec.QUADOCC_Z[1]))
        obj_cls = np.array([o.cls for o in scene.objects] + [0], np.int64)
        f_cls = np.where(who >= 0, obj_cls[np.maximum(who, -1)], 0)
        for name in OBJECTS:
            c = world.ID[name]
            gt.add((name, "pixels"), (f_cls == c).sum())
            gt.add((name, "pixels_in_grid"), ((f_cls == c) & in_grid).sum())
        inst, centres, icls = instances(scene)
        pix_inst = np.where(who >= 0, np.append(inst, -1)[who], -1)
        npix = np.bincount(pix_inst[pix_inst >= 0], minlength=len(centres))
        C = voxel_centres()
        for k in range(len(centres)):
            name = world.CLASSES[icls[k]]
            if name not in OBJECTS:
                continue
            parts = [scene.objects[i] for i in np.nonzero(inst == k)[0]]
            lo = np.min([ob.aabb()[0] for ob in parts], 0)
            hi = np.max([ob.aabb()[1] for ob in parts], 0)
            box = np.all((C >= lo - 0.2) & (C <= hi + 0.2), -1)
            vox = box & (ext == icls[k])
            nv = int(vox.sum())
            if nv == 0:                            # outside the grid, or all of it unobserved
                continue
            qid = QID.get(name)
            right = int((pred[vox] == qid).sum()) if qid else 0
            size_rows.append((name, int(npix[k]), float(np.hypot(*centres[k])), nv, right,
                              int((pred[vox] != 0).sum())))
        if log and (fi + 1) % 10 == 0:
            log(f"  {fi + 1} / {len(frames)} frames ({(time.time() - t0) / (fi + 1):.1f} s/frame)")
    return dict(conf=conf, occ_to=occ_to, nov_to=nov_to, sizes=size_rows, gt=gt, frames=len(frames))


# ---------------------------------------------------------------- tables

def _f(x):
    return "-" if x is None else f"{x:.2f}"


def _pct(a, b):
    return "-" if not b else f"{100.0 * a / b:.1f}"


def class_table(rows):
    """rows: (label, Confusion) -> markdown with the six IoUs, mIoU, novel, geometry."""
    out = ["| | " + " | ".join(NAMES) + " | mIoU | novel | geometry |",
           "|---|" + "---:|" * (len(NAMES) + 3)]
    for label, c in rows:
        ious = [_f(c.iou(QID[n])) for n in NAMES]
        out.append(f"| {label} | " + " | ".join(ious) +
                   f" | {_f(c.mean(range(1, 7)))} | {_f(c.mean(evaluate.NOVEL_IDS))} | {_f(c.geo_iou())} |")
    return "\n".join(out)


def gt_counts(c):
    """Ground-truth voxels per class of a Confusion (TP + FN)."""
    return {n: int(c.tp[QID[n]] + c.fn[QID[n]]) for n in NAMES}


def report(res):
    conf = res["conf"]
    s = [f"{res['frames']} frames.\n"]
    s.append("### IoU by horizontal distance from the camera\n")
    rows = [(f"{a:g}-{b:g} m" if b < 99 else f"> {a:g} m (corners)", conf[f"d{i}"])
            for i, (a, b) in enumerate(DIST_BINS)]
    s.append(class_table(rows + [("all", conf["model"])]))
    s.append("\nGround-truth voxels per bin: " + "; ".join(
        f"{lab}: " + ", ".join(f"{n} {v:,}" for n, v in gt_counts(c).items() if n in ("vehicle", "person", "building"))
        for lab, c in rows) + ".\n")
    s.append("### IoU by height layer (layer 0 = [-1.2, -0.8] m, the ground)\n")
    rows = [(f"z{k} [{spec.QUADOCC_Z[0] + 0.4 * k:+.1f}, {spec.QUADOCC_Z[0] + 0.4 * (k + 1):+.1f}]", conf[f"z{k}"])
            for k in range(spec.NZ)]
    s.append(class_table(rows))
    s.append("\nGround-truth voxels per layer (vehicle / person / building): " + "; ".join(
        f"z{k} {g['vehicle']:,} / {g['person']:,} / {g['building']:,}"
        for k, g in enumerate(gt_counts(c) for _, c in rows)) + ".\n")
    s.append("### Object size: pixels an instance covers in the 384 x 96 band\n")
    s.append("| class | pixels | instances | mean distance (m) | observed voxels | labelled its class (%) | labelled occupied (%) |")
    s.append("|---|---|---:|---:|---:|---:|---:|")
    for name in OBJECTS:
        for a, b in zip(SIZE_BINS[:-1], SIZE_BINS[1:]):
            r = [x for x in res["sizes"] if x[0] == name and a <= x[1] < b]
            if not r:
                continue
            nv = sum(x[3] for x in r)
            lab = f"{a}-{b}" if b < 10 ** 9 else f">= {a}"
            s.append(f"| {name} | {lab} | {len(r)} | {np.mean([x[2] for x in r]):.1f} | {nv:,} | "
                     f"{_pct(sum(x[4] for x in r), nv) if name != 'box' else '-'} | {_pct(sum(x[5] for x in r), nv)} |")
    s.append("")
    s.append("### Ground truth inside the 25.6 m grid\n")
    s.append("| class | voxels in the world | observed (%) | observed at the grid border (%) | observed on a surface shell (%) | observed in the ground layer (%) | observed beyond 8 m (%) | pixels | pixels whose surface is in the grid (%) |")
    s.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    g = res["gt"]
    for name in world.CLASSES[1:]:
        o = g[(name, "observed")]
        s.append(f"| {name} | {g[(name, 'world')]:,} | {_pct(o, g[(name, 'world')])} | {_pct(g[(name, 'observed_border')], o)} | "
                 f"{_pct(g[(name, 'observed_shell')], o)} | {_pct(g[(name, 'observed_ground_layer')], o)} | "
                 f"{_pct(g[(name, 'observed_beyond_8m')], o)} | "
                 + (f"{g[(name, 'pixels')]:,} | {_pct(g[(name, 'pixels_in_grid')], g[(name, 'pixels')])} |"
                    if name in OBJECTS else "- | - |"))
    s.append("")
    s.append("### Where each class's voxels go\n")
    s.append("| ground truth | voxels | empty | person | vegetation | terrain | unknown | of unknown, cos + p: vehicle / road / building | cosine alone: vehicle / road / building |")
    s.append("|---|---:|---:|---:|---:|---:|---:|---|---|")
    for c in range(1, len(world.CLASSES)):
        row = res["occ_to"][c]
        t = int(row.sum())
        nu = int(row[4])
        nov = [" / ".join(_pct(v, nu) for v in res["nov_to"][c, j]) for j in (0, 1)]
        s.append(f"| {world.CLASSES[c]} | {t:,} | " + " | ".join(_pct(v, t) for v in row) + f" | {nov[0]} | {nov[1]} |")
    s.append("")
    s.append("### Oracles\n")
    s.append(class_table([("model (cos + p, as o3n)", conf["model"]), ("model, cosine alone", conf["model_cos"]),
                          ("oracle occupancy, cos + p", conf["oracle_occ"]),
                          ("oracle occupancy, cosine alone", conf["oracle_occ_cos"]),
                          ("oracle naming of the head's unknown", conf["oracle_name"])]))
    return "\n".join(s) + "\n"


def to_json(res):
    conf = {k: dict(tp=c.tp.tolist(), fp=c.fp.tolist(), fn=c.fn.tolist(), geo=c.geo.tolist())
            for k, c in res["conf"].items()}
    return dict(frames=res["frames"], conf=conf, occ_to=res["occ_to"].tolist(), nov_to=res["nov_to"].tolist(),
                sizes=res["sizes"], gt={"/".join(k): v for k, v in res["gt"].v.items()})


def from_json(path):
    """The result of `run` back from to_json's file (the tables again without a model)."""
    d = json.loads(Path(path).read_text())
    conf = {}
    for k, v in d["conf"].items():
        c = evaluate.Confusion(len(spec.QUADOCC))
        c.tp, c.fp, c.fn, c.geo = (np.array(v[x], np.int64) for x in ("tp", "fp", "fn", "geo"))
        conf[k] = c
    gt = Counter()
    for k, v in d["gt"].items():
        gt.add(tuple(k.split("/")), v)
    sizes = [tuple(x) for x in d["sizes"] if x[3] > 0]
    return dict(conf=conf, occ_to=np.array(d["occ_to"]), nov_to=np.array(d["nov_to"]), sizes=sizes,
                gt=gt, frames=d["frames"])


def main(checkpoint, data, frames, out_json=None, start=0):
    fr = evaluate.read_eval_dir(data, extended=True)[start:start + frames]
    P = evaluate.load_model(checkpoint)
    res = run(P, fr, log=lambda m: print(m, flush=True))
    text = report(res)
    print(text)
    if out_json:
        Path(out_json).write_text(json.dumps(to_json(res)) + "\n")
    return res


# ---------------------------------------------------------------- batch norm: trained vs exported

HEADS = ("empty", "person", "vegetation", "terrain", "unknown")


def _head_confusion(tr, frames):
    """ext class x head channel counts of a Trainer's model on cached frames, as it is set."""
    from .train import BASE
    from .vocab import Vocab
    occ = np.zeros((len(world.CLASSES), 5), np.int64)
    for fr in frames:
        with torch.no_grad(), trainable.scan_patched():
            tr.P.t[model.PROTOTYPES] = tr.prototypes()
            out, _ = model.forward(tr.P, fr["image"], tr.tabs,
                                   lambda p: Vocab.compile(list(BASE), tr.text_base, p))
        y = out["09_occupancy_logits"].argmax(0).numpy()
        ext = fr["labels_ext"]
        m = ext != 255
        np.add.at(occ, (ext[m].astype(np.int64), y[m]), 1)
    return occ


def batch_norm_check(run, cache, n_frames):
    """The occupancy head of a run's saved state (train.py's state.pt) on the first n frames of
    its cache, three ways: batch norms with the frame's own statistics (as training runs
    them, unless --frozen-bn), with the stored running statistics (what the exported,
    BN-folded checkpoint computes), and with statistics re-estimated over the frames' 8
    augmentations (precise BN)."""
    from . import train
    tr = train.Trainer(cache, run, steps=1, frames=n_frames)
    tr.load()
    frames = [dataset.load(f) for f in tr.files[:n_frames]]
    stored = tr.P.bn_state()
    rows = []
    tr.P.training = True
    rows.append(("frame statistics (training)", _head_confusion(tr, frames)))
    tr.P.load_bn_state(stored)                   # the pass above moved the running statistics
    tr.P.training = False
    rows.append(("stored statistics (the exported checkpoint)", _head_confusion(tr, frames)))
    tr.P.training = True
    got = {}
    for fr0 in frames:
        for k in range(4):
            for flip in (False, True):
                for st in tr.P.bn.values():
                    st["seen"] = False               # the next update overwrites: this frame's
                _head_confusion(tr, [train.augment(fr0, k, flip)])
                for name, st in tr.P.bn.items():
                    got.setdefault(name, []).append((st["mean"].clone(), st["var"].clone()))
    for name, st in tr.P.bn.items():
        m = torch.stack([x[0] for x in got[name]])
        v = torch.stack([x[1] for x in got[name]])
        st["mean"] = m.mean(0)
        st["var"] = (v + m * m).mean(0) - st["mean"] ** 2
    tr.P.training = False
    rows.append(("statistics re-estimated (precise BN)", _head_confusion(tr, frames)))
    out = [f"{n_frames} frames of {Path(cache).name} (the run's first), step {tr.step}; "
           "% of each class's scored voxels per occupancy channel\n"]
    for title, occ in rows:
        out.append(f"| {title} | voxels | " + " | ".join(HEADS) + " |")
        out.append("|---|---:|" + "---:|" * 5)
        for c in range(1, len(world.CLASSES)):
            t = int(occ[c].sum())
            out.append(f"| {world.CLASSES[c]} | {t:,} | " + " | ".join(_pct(v, t) for v in occ[c]) + " |")
        out.append("")
    text = "\n".join(out)
    print(text)
    return rows
