"""`python -m o3n_ref evaluate`: the reference model in float32 scored as `o3n eval` scores the
Rust core (docs/CLI.md, host/src/cmd/eval.rs): predictions become QuadOcc ids by the
vocabulary entry's name, 255 (empty) is 0, 254 and other names are occupied but no class;
voxels whose ground truth is 255 are not scored; TP, FP, FN per class summed over frames;
IoU = TP / (TP + FP + FN); mIoU over the six classes, novel over vehicle, road, building,
base over person, vegetation, terrain; geometry IoU occupied vs empty.

With `--extended`, the same over the extended ground truth (`labels_ext.npy`, world.CLASSES
ids), so open-vocabulary entries such as `box` are scored against their own voxels.
"""
import json
from pathlib import Path

import numpy as np
import torch

from . import b00_input, export, model, spec, tables, teacher, world
from .fixtures import load_png
from .vocab import Vocab

OTHER = 254
NOVEL_IDS = (1, 3, 4)
BASE_IDS = (2, 5, 6)


def prediction_ids(labels, names, id_of):
    """Vocabulary labels (64 x 64 x 8 u8) -> class ids by entry name; 0 empty, OTHER else."""
    lut = np.full(256, OTHER, np.int64)
    lut[spec.LABEL_EMPTY] = 0
    for i, n in enumerate(names):
        lut[i] = id_of.get(n, OTHER)
    return lut[labels]


class Confusion:
    def __init__(self, n_ids):
        self.n = n_ids
        self.tp = np.zeros(n_ids, np.int64)
        self.fp = np.zeros(n_ids, np.int64)
        self.fn = np.zeros(n_ids, np.int64)
        self.geo = np.zeros(3, np.int64)
        self.scored = 0

    def add(self, gt, pred):
        m = gt != 255
        g, p = gt[m].astype(np.int64), pred[m]
        self.scored += int(m.sum())
        same = g == p
        cls_g = (g >= 1) & (g < self.n)
        cls_p = (p >= 1) & (p < self.n)
        self.tp += np.bincount(g[same & cls_g], minlength=self.n)[:self.n]
        self.fn += np.bincount(g[~same & cls_g], minlength=self.n)[:self.n]
        self.fp += np.bincount(p[~same & cls_p], minlength=self.n)[:self.n]
        occ_g, occ_p = g != 0, p != 0
        self.geo += [int((occ_g & occ_p).sum()), int((~occ_g & occ_p).sum()), int((occ_g & ~occ_p).sum())]

    def iou(self, c):
        d = self.tp[c] + self.fp[c] + self.fn[c]
        return None if d == 0 else 100.0 * self.tp[c] / d

    def mean(self, ids):
        v = [self.iou(c) for c in ids if self.iou(c) is not None]
        return None if not v else float(np.mean(v))

    def geo_iou(self):
        d = self.geo.sum()
        return None if d == 0 else 100.0 * self.geo[0] / d


def load_model(path, dtype=torch.float32):
    return export.load(path, dtype)


def vocabulary(P, names):
    text = torch.as_tensor(teacher.text(names)).double()
    protos = P.get(model.PROTOTYPES, (len(spec.QUADOCC) - 1, spec.EMB))
    return Vocab.compile(list(names), text, protos)


def predict(P, image, vocab, tabs):
    with torch.no_grad():
        out, _ = model.forward(P, image, tabs, vocab)
    return out["13_labels"].numpy()


def evaluate_frames(P, frames, names, extended=False, tabs=None):
    """Frames: dicts with image, labels (and labels_ext). Returns per-class IoU and means."""
    tabs = tabs or tables.all_tables(tables.Calibration())
    vocab = vocabulary(P, names)
    if extended:
        id_of = {n: i for i, n in enumerate(world.CLASSES) if i > 0}
        conf = Confusion(len(world.CLASSES))
    else:
        id_of = {n: i for i, n in enumerate(spec.QUADOCC) if i > 0}
        conf = Confusion(len(spec.QUADOCC))
    for f in frames:
        labels = predict(P, f["image"], vocab, tabs)
        gt = f["labels_ext"] if extended else f["labels"]
        conf.add(gt, prediction_ids(labels, names, id_of))
    return report(conf, extended)


def occupancy_confusion(P, frames, names, tabs=None):
    """Where each ground-truth class goes, on the scored voxels of frames with labels_ext:
    (occ, lab, heads) with occ[c, y] counting voxels of extended class c (world.CLASSES) whose
    occupancy argmax is channel y (0 empty, 1 person, 2 vegetation, 3 terrain, 4 unknown) and
    lab[c, k] those labelled vocabulary entry k (k = len(names): empty, k + 1: anything else)."""
    tabs = tabs or tables.all_tables(tables.Calibration())
    vocab = vocabulary(P, names)
    n = len(world.CLASSES)
    occ = np.zeros((n, 5), np.int64)
    lab = np.zeros((n, len(names) + 2), np.int64)
    for f in frames:
        with torch.no_grad():
            out, _ = model.forward(P, f["image"], tabs, vocab)
        y = out["09_occupancy_logits"].reshape(5, -1).argmax(0).numpy()
        k = out["13_labels"].numpy().reshape(-1).astype(np.int64)
        k = np.where(k == spec.LABEL_EMPTY, len(names), np.minimum(k, len(names) + 1))
        g = f["labels_ext"].reshape(-1).astype(np.int64)
        m = g != 255
        np.add.at(occ, (g[m], y[m]), 1)
        np.add.at(lab, (g[m], k[m]), 1)
    return occ, lab, ["empty", "person", "vegetation", "terrain", "unknown"]


def confusion_tables(occ, lab, heads, names):
    """The two tables of occupancy_confusion as markdown, each row in % of the class's voxels."""
    out = []
    for title, m, cols in (("occupancy head", occ, heads),
                           ("label", lab, list(names) + ["empty", "other"])):
        out.append(f"| ground truth ({title}) | voxels | " + " | ".join(cols) + " |")
        out.append("|---|---:|" + "---:|" * len(cols))
        for c in range(1, len(world.CLASSES)):
            t = int(m[c].sum())
            cells = " | ".join(f"{100 * v / t:.1f}" if t else "-" for v in m[c])
            out.append(f"| {world.CLASSES[c]} | {t:,} | {cells} |")
        out.append("")
    return "\n".join(out)


def report(conf, extended=False):
    cls_names = world.CLASSES if extended else spec.QUADOCC
    per = {cls_names[c]: conf.iou(c) for c in range(1, conf.n)}
    summary = dict(miou=conf.mean(range(1, 7)), novel=conf.mean(NOVEL_IDS), base=conf.mean(BASE_IDS),
                   geo_iou=conf.geo_iou(), scored=conf.scored)
    counts = {cls_names[c]: dict(tp=int(conf.tp[c]), fp=int(conf.fp[c]), fn=int(conf.fn[c]))
              for c in range(1, conf.n)}
    return dict(per_class=per, summary=summary, counts=counts,
                geometry=dict(tp=int(conf.geo[0]), fp=int(conf.geo[1]), fn=int(conf.geo[2])))


def read_eval_dir(data, extended=False):
    """Frames of an `o3n eval` data folder (docs/CLI.md), in name order."""
    out = []
    for d in sorted(p for p in Path(data).iterdir() if p.is_dir() and not p.name.startswith(".")):
        f = dict(name=d.name, image=load_png(d / "image.png"), labels=np.load(d / "labels.npy"))
        if extended:
            f["labels_ext"] = np.load(d / "labels_ext.npy")
        meta = d / "frame.json"
        if meta.exists():
            f["meta"] = json.loads(meta.read_text())
        out.append(f)
    return out


def with_class(frames, name):
    """The frames whose extended ground truth holds observed voxels of class `name`."""
    if not name:
        return frames
    c = world.CLASSES.index(name)
    return [f for f in frames if (f["labels_ext"] == c).any()]


def fmt(x):
    return "-" if x is None else f"{x:.2f}"


def table(res, method):
    p, s = res["per_class"], res["summary"]
    head = "| method | input | mIoU | vehicle | road | building | novel mIoU | person | vegetation | terrain | base mIoU |\n"
    head += "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    row = (f"| {method} | C | {fmt(s['miou'])} | {fmt(p['vehicle'])} | {fmt(p['road'])} | "
           f"{fmt(p['building'])} | {fmt(s['novel'])} | {fmt(p['person'])} | {fmt(p['vegetation'])} | "
           f"{fmt(p['terrain'])} | {fmt(s['base'])} |\n")
    body = "\n| class | IoU | TP | FP | FN |\n|---|---:|---:|---:|---:|\n"
    for n, c in res["counts"].items():
        body += f"| {n} | {fmt(p[n])} | {c['tp']:,} | {c['fp']:,} | {c['fn']:,} |\n"
    g = res["geometry"]
    body += f"| geometry (occupied) | {fmt(s['geo_iou'])} | {g['tp']:,} | {g['fp']:,} | {g['fn']:,} |\n"
    return head + row + body


def score_predictions(pred_dir, data, names, extended=False, only_with=None):
    """Score label files another runner wrote (`o3n run --image DIR --out PRED`, one
    `PRED/<frame>/labels.npy` of vocabulary ids per frame) against an eval folder's ground
    truth, with the same definitions as above."""
    frames = with_class(read_eval_dir(data, extended=True), only_with)
    if extended:
        id_of = {n: i for i, n in enumerate(world.CLASSES) if i > 0}
        conf = Confusion(len(world.CLASSES))
    else:
        id_of = {n: i for i, n in enumerate(spec.QUADOCC) if i > 0}
        conf = Confusion(len(spec.QUADOCC))
    for f in frames:
        labels = np.load(Path(pred_dir) / f["name"] / "labels.npy")
        gt = f["labels_ext"] if extended else f["labels"]
        conf.add(gt, prediction_ids(labels, names, id_of))
    res = report(conf, extended)
    res["frames"] = len(frames)
    return res
