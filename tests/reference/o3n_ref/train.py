"""Training O3N-tiny on the synthetic frames with the paper's recipe (its sections 3.4-3.5,
OVO's distillation, MonoScene's losses):

- labels: base classes only. The occupancy head learns 5 labels: empty, person, vegetation,
  terrain, and unknown = every other occupied voxel (vehicle, road, building, and the classes
  outside QuadOcc's six, whose names no loss ever sees). Unobserved voxels (255) are ignored.
- L_occ = L_ce (class-weighted cross-entropy; weights count^-1/2, normalised and clipped to
  [0.2, 5], stronger than MonoScene's 1 / log(count), which is nearly flat here)
  + L_sem_scal + L_geo_scal + L_fp (frustum proportion: KL from each of 4 x 16 image
  frustums' ground-truth label distribution to its predicted one), on the 64 x 64 x 8 logits.
- L_vox-pix (OVO): 1 - cos between the distiller's V (512 x 32 x 32 x 4) and the teacher's
  pixel features paired with it (dataset.py's un-occluded pairs), averaged per voxel, then per
  ground-truth class and over the classes (class-balanced), kept
  only where the teacher's own label agrees with the voxel's ground truth or both are non-base
  (OVO's pixel-voxel filter). Novel classes learn here, from the teacher alone.
- L_oca: MonoScene's scene-class affinity (sem_scal) form on OCA's p over the base classes'
  text embeddings, on voxels whose (half-resolution) ground truth is a base class.
- prototypes: the base rows are EMA (alpha 0.9) of the teacher's mean feature over the
  frame's pixels of that class; the novel rows are learnable (initialised at the mean teacher
  feature of non-base pixels of the first frame, plus a seeded perturbation) and learn through
  NMA, which runs every step in closed form (vocab.Vocab.compile) on the base texts.

Augmentation: the 8 exact symmetries of the panorama and the grid (yaw by multiples of 90
degrees: roll the image by 96 columns, rotate the grid; mirror y: flip both).

Everything resumes: `runs/<name>/state.pt` holds parameters, batch-norm statistics,
optimiser, prototypes and step; `curves.csv` the learning curves.
"""
import csv
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import b10_distiller, dataset, export, model, render, spec, tables, teacher, trainable
from .vocab import Vocab
from .world import CLASSES, ID

BASE = ("person", "vegetation", "terrain")           # vocabulary order of the training vocab
OCC_OF_EXT = np.array([0, 4, 1, 4, 4, 2, 3, 4, 4, 4] + [255] * 246, np.int64)   # ext id -> occ label
OCC_OF_EXT[255] = 255
BASE_OF_EXT = np.full(256, 255, np.int64)             # ext id -> index in BASE, 255 otherwise
for i, n in enumerate(BASE):
    BASE_OF_EXT[ID[n]] = i
TEACHER_BASE = [teacher.NAMES.index(n) for n in BASE]
FRUSTUM_ROWS, FRUSTUM_COLS = 4, 16
EMA_ALPHA = 0.9


# ---------------------------------------------------------------- data

def augment(frame, k, flip):
    """Yaw by k * 90 degrees and (first) mirror y, exactly, on every array of a frame."""
    img, cls = frame["image"], frame["cls"]
    ext = frame["labels_ext"]
    hx, hy, hz = spec.NX // 2, spec.NY // 2, spec.NZ // 2
    vi, vj, vk = np.unravel_index(frame["pair_vox"], (hx, hy, hz))
    pv, pu = np.divmod(frame["pair_pix"], spec.W // 2)
    if flip:
        img, cls, ext = img[:, ::-1], cls[:, ::-1], ext[:, ::-1]
        vj = hy - 1 - vj
        pu = spec.W // 2 - 1 - pu
    for _ in range(k):
        img, cls = np.roll(img, -spec.W // 4, 1), np.roll(cls, -spec.W // 4, 1)
        ext = np.rot90(ext, 1, axes=(0, 1))
        vi, vj = hy - 1 - vj, vi
        pu = (pu - spec.W // 8) % (spec.W // 2)
    out = dict(frame)
    out.update(image=np.ascontiguousarray(img), cls=np.ascontiguousarray(cls),
               labels_ext=np.ascontiguousarray(ext),
               pair_vox=np.ravel_multi_index((vi, vj, vk), (hx, hy, hz)).astype(np.int64),
               pair_pix=(pv * (spec.W // 2) + pu).astype(np.int64))
    return out


_FRUSTUM = {}


def frustum_ids(z_min=spec.QUADOCC_Z[0]):
    """Image frustum (row-major over 4 x 16 tiles of the panorama) of every output voxel
    centre under the default calibration (SPEC section 2's projection), -1 out of view."""
    if z_min not in _FRUSTUM:
        cal = tables.Calibration(z_min=z_min)
        R = cal.rotation()
        ids = np.full(spec.NX * spec.NY * spec.NZ, -1, np.int64)
        n = 0
        for ix in range(spec.NX):
            for iy in range(spec.NY):
                for iz in range(spec.NZ):
                    u, v, ok = tables.project(cal, R, tables.cube_centre(cal, ix, iy, iz, 1))
                    if ok:
                        ids[n] = (v * FRUSTUM_ROWS // spec.H) * FRUSTUM_COLS + u * FRUSTUM_COLS // spec.W
                    n += 1
        _FRUSTUM[z_min] = torch.as_tensor(ids)
    return _FRUSTUM[z_min]


# ---------------------------------------------------------------- losses (MonoScene's forms)

def _bce1(x):
    """BCE against a target of 1: -log x, clamped."""
    return -torch.log(x.clamp(1e-6, 1.0))


def sem_scal(prob, target):
    """prob: C x N, target: N (255 ignored)."""
    m = target != 255
    prob, target = prob[:, m], target[m]
    loss, count = prob.new_zeros(()), 0
    for c in range(prob.shape[0]):
        t = (target == c).to(prob.dtype)
        if t.sum() == 0:
            continue
        p = prob[c]
        nom = (p * t).sum()
        lc = _bce1(nom / p.sum().clamp_min(1e-6)) + _bce1(nom / t.sum())
        if (1 - t).sum() > 0:
            lc = lc + _bce1(((1 - p) * (1 - t)).sum() / (1 - t).sum())
        loss, count = loss + lc, count + 1
    return loss / max(count, 1)


def geo_scal(prob, target):
    m = target != 255
    nonempty = 1 - prob[0, m]
    t = (target[m] != 0).to(prob.dtype)
    inter = (nonempty * t).sum()
    return (_bce1(inter / nonempty.sum().clamp_min(1e-6)) + _bce1(inter / t.sum().clamp_min(1e-6))
            + _bce1(((1 - nonempty) * (1 - t)).sum() / (1 - t).sum().clamp_min(1e-6)))


def frustum_proportion(prob, target, fid):
    """Sum over frustums of KL(gt distribution || predicted distribution), over frustums
    holding scored voxels, divided by their number (MonoScene's KL_sep)."""
    m = (target != 255) & (fid >= 0)
    f, t, p = fid[m], target[m], prob[:, m].t()                # N, N, N x C
    nf = FRUSTUM_ROWS * FRUSTUM_COLS
    C = prob.shape[0]
    gt = torch.zeros(nf, C, dtype=prob.dtype).index_put_((f, t), torch.ones_like(f, dtype=prob.dtype),
                                                          accumulate=True)
    pred = torch.zeros(nf, C, dtype=prob.dtype).index_add(0, f, p)
    n = gt.sum(1, keepdim=True)
    ok = n[:, 0] > 0
    gt, pred = gt[ok] / n[ok], pred[ok] / n[ok]
    kl = torch.where(gt > 0, gt * (torch.log(gt.clamp_min(1e-12)) - torch.log(pred.clamp_min(1e-8))),
                     torch.zeros_like(gt))
    return kl.sum() / max(int(ok.sum()), 1)


# ---------------------------------------------------------------- the trainer

class Trainer:
    def __init__(self, cache, run, steps, lr=2e-3, wd=1e-3, seed=11, frames=None, log_every=25,
                 val_every=500, val_frames=16, save_every=250, w_vp=1.0, above_ground_weight=1.0,
                 above_ground_from=0, frozen_bn=False, above_scal=False):
        self.cache, self.run, self.steps = Path(cache), Path(run), steps
        self.run.mkdir(parents=True, exist_ok=True)
        self.files = sorted(self.cache.glob("*.npz"))
        self.fixed_files = bool(frames)
        if frames:
            self.files = self.files[:frames]
        assert self.files, f"no frames in {self.cache}"
        self.lr, self.wd, self.seed = lr, wd, seed
        self.log_every, self.val_every, self.val_frames, self.save_every = log_every, val_every, val_frames, save_every
        self.w_vp = w_vp
        self.above_ground_weight, self.above_ground_from = above_ground_weight, above_ground_from
        self.teacher = teacher.Teacher()
        self.text_base = torch.as_tensor(teacher.text(BASE)).double()
        self.tabs = tables.all_tables(tables.Calibration())
        self.fid = frustum_ids()
        self.P = trainable.TrainParams(trainable.initial_state(seed))
        self.P.frozen_bn = frozen_bn
        self.above_scal = above_scal
        g = np.random.default_rng(seed)
        self.order_rng = g
        self.step = 0
        self.protos_base = None                                # 3 x 512 EMA (rows of BASE)
        self.protos_novel = None                               # 3 x 512 learnable
        self.class_weights = self._class_weights()
        self.opt = None
        self.time_budget = self.wall_budget = None
        self.elapsed_before = self.cpu_before = 0.0
        self.t_start = time.time()
        self.cpu_start = time.process_time()

    # -- setup
    def _class_weights(self):
        counts = np.zeros(5)
        for f in self.files[:200]:
            ext = dataset.load(f)["labels_ext"]
            occ = OCC_OF_EXT[ext]
            counts += np.bincount(occ[occ != 255].reshape(-1), minlength=5)[:5]
        # Inverse square root of the frequency, normalised to mean 1 and clipped to [0.2, 5]:
        # MonoScene's 1 / log(count) is nearly flat at this grid size (0.76 for empty, 0.89 for
        # unknown), and the head then learns the ground layer only.
        w = (counts / counts.sum() + 1e-6) ** -0.5
        w = np.clip(w / w.mean(), 0.2, 5.0)
        return torch.as_tensor(w / w.mean(), dtype=torch.float32)

    def _init_prototypes(self, frame):
        feats, lab = self._pixel_features(frame, 2048)
        base = []
        for c in TEACHER_BASE:
            sel = feats[lab == c]
            base.append(sel.mean(0) if len(sel) else self.teacher.centres[c])
        self.protos_base = torch.as_tensor(np.stack(base), dtype=torch.float32)
        other = feats[~np.isin(lab, TEACHER_BASE)].mean(0)
        g = np.random.default_rng(self.seed + 1)
        rows = other[None] + 0.3 * g.standard_normal((3, spec.EMB)) / math.sqrt(spec.EMB)
        self.protos_novel = torch.tensor(rows / np.linalg.norm(rows, axis=1, keepdims=True),
                                         dtype=torch.float32, requires_grad=True)

    def _pixel_features(self, frame, n, rng=None):
        """Teacher features of up to n random half-resolution pixels that see a surface, and
        the class (index into teacher.NAMES) of the pixel's majority."""
        cls = frame["cls"]
        if "mix" not in frame:
            frame["mix"] = self.teacher.mixture(cls)
        mix = frame["mix"].reshape(-1, len(teacher.NAMES))
        lab = mix.argmax(1)
        cand = np.nonzero(lab != len(teacher.NAMES) - 1)[0]   # not sky
        rng = rng or np.random.default_rng(int(frame["seed"]))
        pix = rng.choice(cand, size=min(n, len(cand)), replace=False)
        f = self.teacher.features(cls, pix, int(frame["seed"]), _light(frame), frame["mix"])
        return f, lab[pix]

    def prototypes(self):
        """The 6 x 512 prototypes in checkpoint row order (spec.QUADOCC[1:])."""
        rows = {n: self.protos_base[i] for i, n in enumerate(BASE)}
        rows.update({n: self.protos_novel[i] for i, n in enumerate(spec.NOVEL)})
        return torch.stack([rows[n] for n in spec.QUADOCC[1:]])

    def build_optimizer(self):
        params = self.P.parameters(exclude={model.PROTOTYPES}) + [self.protos_novel]
        self.opt = torch.optim.AdamW(params, lr=self.lr, weight_decay=self.wd)

    def lr_at(self, step):
        """Linear warm-up over 100 steps, then a cosine to 2 % of the peak over the run: over
        the steps, or with a time budget over the elapsed fraction of it (the schedule then
        ends when the budget does, whatever the machine's speed)."""
        warm = min(100, self.steps // 10)
        if step < warm:
            return self.lr * (step + 1) / warm
        if self.time_budget or self.wall_budget:
            q = min(1.0, self.progress())
        else:
            q = (step - warm) / max(1, self.steps - warm)
        return self.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * q)))

    def elapsed(self):
        """Wall seconds of training so far (over resumes)."""
        return self.elapsed_before + time.time() - self.t_start

    def cpu(self):
        """CPU seconds of the training process so far, all threads (over resumes)."""
        return self.cpu_before + time.process_time() - self.cpu_start

    def progress(self):
        """Fraction of the budget used: the larger of CPU time / time_budget and wall time /
        wall_budget (a shared machine stretches wall time; the CPU budget is what an idle
        machine would spend)."""
        q = 0.0
        if self.time_budget:
            q = max(q, self.cpu() / self.time_budget)
        if self.wall_budget:
            q = max(q, self.elapsed() / self.wall_budget)
        return q

    # -- one step
    def losses(self, frame):
        P = self.P
        P.t[model.PROTOTYPES] = self.prototypes()
        text = self.text_base

        def vocab(protos):
            return Vocab.compile(list(BASE), text, protos)

        out, voc = model.forward(P, frame["image"], self.tabs, vocab)
        logits = out["09_occupancy_logits"].reshape(5, -1)
        occ = torch.as_tensor(OCC_OF_EXT[frame["labels_ext"].reshape(-1)])
        prob = torch.softmax(logits, 0)
        L = {}
        if self.above_ground_weight != 1.0 and self.step >= self.above_ground_from:
            # Occupied voxels above the ground layer weigh more: "unknown" is mostly road, so its
            # class weight is low, and objects (vehicles, buildings) were learnt as empty.
            ce = F.cross_entropy(logits.t(), occ, ignore_index=255, reduction="none")
            valid = occ != 255
            w = self.class_weights[occ.clamp(max=4)] * valid
            above = (occ != 0) & valid & (torch.arange(occ.numel()) % spec.NZ >= 1)
            w = w * torch.where(above, self.above_ground_weight, 1.0)
            L["ce"] = (w * ce).sum() / w.sum()
        else:
            L["ce"] = F.cross_entropy(logits.t(), occ, weight=self.class_weights, ignore_index=255)
        L["sem_scal"] = sem_scal(prob, occ)
        L["geo_scal"] = geo_scal(prob, occ)
        if self.above_scal:
            # The scene-class affinity terms once more on the layers above the ground alone:
            # there "unknown" is the objects (vehicles, buildings, boxes), not the road, and
            # their precision and recall are not drowned by the ground layer's.
            up = torch.arange(occ.numel()) % spec.NZ >= 1
            L["sem_scal"] = L["sem_scal"] + sem_scal(prob[:, up], occ[up])
            L["geo_scal"] = L["geo_scal"] + geo_scal(prob[:, up], occ[up])
        L["fp"] = frustum_proportion(prob, occ, self.fid)
        # L_vox-pix on the distiller's 512-d V
        half = render.downsample(frame["labels_ext"])
        hflat = half.reshape(-1)
        pv, pp = frame["pair_vox"], frame["pair_pix"]
        gt = hflat[pv]
        keep = (gt != 0) & (gt != 255)
        pv, pp, gt = pv[keep], pp[keep], gt[keep]
        upix, inv = np.unique(pp, return_inverse=True)
        frame["mix"] = self.teacher.mixture(frame["cls"])
        f = self.teacher.features(frame["cls"], upix, int(frame["seed"]), _light(frame), frame["mix"])
        tl = self.teacher.label(f)[inv]                       # teacher class per pair
        gt_t = gt.astype(np.int64) - 1                        # ext id -> teacher index
        base_t = np.isin(tl, TEACHER_BASE)
        base_g = np.isin(gt_t, TEACHER_BASE)
        ok = (tl == gt_t) | (~base_t & ~base_g)
        V = b10_distiller.embed(P, out["10_distiller_hidden"]).reshape(spec.EMB, -1)
        if ok.any():
            uv, vinv = np.unique(pv[ok], return_inverse=True)
            tf = torch.zeros(len(uv), spec.EMB).index_add_(0, torch.as_tensor(vinv),
                                                           torch.as_tensor(f[inv[ok]]))
            v = V[:, torch.as_tensor(uv)].t()
            per = 1 - F.cosine_similarity(v, tf, dim=1)
            # Class-balanced: the mean over the voxels of each ground-truth class, then over the
            # classes present (road and terrain hold most pairs and would drown the objects).
            cv = torch.as_tensor(hflat[uv].astype(np.int64))
            means = [per[cv == c].mean() for c in torch.unique(cv)]
            L["vox_pix"] = self.w_vp * torch.stack(means).mean()
            self.stats = dict(pairs=int(ok.sum()), voxels=len(uv))
        else:
            L["vox_pix"] = V.new_zeros(())
        # L_oca on base voxels
        p = out["12_oca"].reshape(len(BASE), -1)
        tb = torch.as_tensor(BASE_OF_EXT[hflat])
        L["oca"] = sem_scal(p, tb) if (tb != 255).any() else p.new_zeros(())
        return L

    def update_ema(self, frame):
        feats, lab = self._pixel_features(frame, 1024, np.random.default_rng([int(frame["seed"]), self.step]))
        with torch.no_grad():
            for i, c in enumerate(TEACHER_BASE):
                sel = feats[lab == c]
                if len(sel) >= 8:
                    m = torch.as_tensor(sel.mean(0))
                    self.protos_base[i] = EMA_ALPHA * self.protos_base[i] + (1 - EMA_ALPHA) * m

    def next_frame(self):
        if self.step % 200 == 0 and not self.fixed_files:       # the cache may still be filling
            self.files = sorted(self.cache.glob("*.npz"))
        i = int(self.order_rng.integers(len(self.files)))
        fr = dataset.load(self.files[i])
        return augment(fr, int(self.order_rng.integers(4)), bool(self.order_rng.integers(2)))

    # -- persistence
    def save(self):
        st = dict(step=self.step, params={k: v.detach() for k, v in self.P.t.items() if k != model.PROTOTYPES},
                  bn=self.P.bn_state(), opt=self.opt.state_dict(), protos_base=self.protos_base,
                  protos_novel=self.protos_novel.detach(), rng=self.order_rng.bit_generator.state,
                  steps=self.steps, lr=self.lr, elapsed=self.elapsed(), cpu=self.cpu(),
                  class_weights=self.class_weights, recipe=self.recipe())
        tmp = self.run / "state.pt.tmp"
        torch.save(st, tmp)
        os.replace(tmp, self.run / "state.pt")

    def recipe(self):
        return dict(frozen_bn=self.P.frozen_bn, above_scal=self.above_scal, lr=self.lr, wd=self.wd, w_vp=self.w_vp,
                    above_ground_weight=self.above_ground_weight, above_ground_from=self.above_ground_from,
                    time_budget=self.time_budget, wall_budget=self.wall_budget)

    def load(self):
        st = torch.load(self.run / "state.pt", weights_only=False)
        mine = self.recipe()
        changed = {k: (v, mine[k]) for k, v in st.get("recipe", {}).items() if k in mine and mine[k] != v}
        if changed:
            print(f"warning: the run continues with another recipe (saved, now): {changed}", flush=True)
        if "class_weights" in st:
            # the weights of the run's start (the cache may have grown since)
            self.class_weights = st["class_weights"]
        for k, v in st["params"].items():
            self.P.t[k] = v.clone().requires_grad_(True)
        self.step = st["step"]
        self.elapsed_before = st.get("elapsed", 0.0)
        self.cpu_before = st.get("cpu", 0.0)
        self.protos_base = st["protos_base"]
        self.protos_novel = st["protos_novel"].clone().requires_grad_(True)
        # build BN entries by a dry forward on the first frame (its statistics are replaced by
        # the saved ones, and the frame order resumes from the saved generator state)
        fr = dataset.load(self.files[0])
        with trainable.scan_patched(), torch.no_grad():
            self.P.t[model.PROTOTYPES] = self.prototypes()
            self.losses(fr)
        self.P.load_bn_state(st["bn"])
        self.order_rng.bit_generator.state = st["rng"]
        self.build_optimizer()
        self.opt.load_state_dict(st["opt"])

    def export_checkpoint(self, path):
        self.P.training = False
        state = self.P.export_state()
        state[model.PROTOTYPES] = self.prototypes().detach().to(torch.float32).contiguous()
        save_checkpoint(state, path, dict(steps=self.step, frames=len(self.files), seed=self.seed))
        self.P.training = True

    # -- the loop
    def train(self, resume=False, time_budget=None, wall_budget=None):
        """time_budget: CPU seconds (all threads); wall_budget: wall seconds; the run ends,
        and its learning-rate schedule with it, at whichever comes first."""
        self.time_budget, self.wall_budget = time_budget, wall_budget
        self.t_start = time.time()
        self.cpu_start = time.process_time()
        t_start = self.t_start
        curves = self.run / "curves.csv"
        if resume and (self.run / "state.pt").exists():
            self.load()
            # A run stopped between two saves logged steps past its state: drop those rows,
            # they are run again.
            if curves.exists():
                lines = curves.read_text().splitlines(keepends=True)
                keep = [ln for ln in lines[1:] if int(ln.split(",", 1)[0]) <= self.step]
                curves.write_text("".join(lines[:1] + keep))
            print(f"resumed at step {self.step}", flush=True)
        else:
            fr = self.next_frame()
            self._init_prototypes(fr)
            with trainable.scan_patched():
                self.P.t[model.PROTOTYPES] = self.prototypes()
                self.losses(fr)                 # creates the batch norms
            self.build_optimizer()
            curves.write_text("step,seconds,cpu_seconds,lr,total,ce,sem_scal,geo_scal,fp,vox_pix,oca,val_miou,val_base,val_novel,val_geo\n")
        acc, n_acc = {}, 0
        t_seg = time.time()
        with trainable.scan_patched():
            while self.step < self.steps:
                for g in self.opt.param_groups:
                    g["lr"] = self.lr_at(self.step)
                fr = self.next_frame()
                L = self.losses(fr)
                total = sum(L.values())
                self.opt.zero_grad(set_to_none=True)
                total.backward()
                torch.nn.utils.clip_grad_norm_(self.opt.param_groups[0]["params"], 5.0)
                self.opt.step()
                self.update_ema(fr)
                self.step += 1
                for k, v in L.items():
                    acc[k] = acc.get(k, 0.0) + float(v.detach())
                acc["total"] = acc.get("total", 0.0) + float(total.detach())
                n_acc += 1
                val = None
                if self.val_every and (self.step % self.val_every == 0 or self.step == self.steps):
                    val = self.validate()
                if self.step % self.log_every == 0 or val is not None:
                    row = [self.step, round(self.elapsed(), 1), round(self.cpu(), 1), f"{self.lr_at(self.step):.2e}"]
                    row += [f"{acc.get(k, 0.0) / n_acc:.4f}" for k in
                            ("total", "ce", "sem_scal", "geo_scal", "fp", "vox_pix", "oca")]
                    row += ["" if val is None else f"{val[k]:.2f}" for k in ("miou", "base", "novel", "geo")]
                    with open(curves, "a") as fh:
                        fh.write(",".join(map(str, row)) + "\n")
                    dt = (time.time() - t_seg) / n_acc
                    print(f"step {self.step}: " + " ".join(f"{k} {acc[k] / n_acc:.3f}" for k in acc)
                          + f" ({dt:.2f} s/step)" + (f" val {val}" if val else ""), flush=True)
                    acc, n_acc, t_seg = {}, 0, time.time()
                if self.step % self.save_every == 0:
                    self.save()
                if (time_budget or wall_budget) and self.progress() >= 1.0:
                    print("time budget reached", flush=True)
                    break
        self.save()
        self.export_checkpoint(self.run / "checkpoint.safetensors")

    def validate(self):
        """mIoU on the first val_frames frames of the `val` split (six QuadOcc names)."""
        from . import evaluate
        self.P.training = False
        cache = self.run.parent / "cache-val"
        dataset.build_cache("val", self.val_frames, cache, jobs=1)
        state = self.P.export_state()
        state[model.PROTOTYPES] = self.prototypes().detach().to(torch.float32)
        from .params import Params
        Pv = Params.load(state, torch.float32)
        res = evaluate.evaluate_frames(Pv, [dataset.load(cache / f"{dataset.SPLITS['val'] + i}.npz")
                                            for i in range(self.val_frames)], list(spec.QUADOCC[1:]))
        self.P.training = True
        s = res["summary"]
        return dict(miou=s["miou"], base=s["base"], novel=s["novel"], geo=s["geo_iou"])


def _light(frame):
    from .world import LIGHTING
    return LIGHTING[int(frame["light"])]


def save_checkpoint(state, path, trained):
    from safetensors.torch import save_file
    meta = json.dumps({
        "format": "o3n-reference-checkpoint", "preset": "tiny", "batch_norm": "folded",
        "prototype_rows": list(spec.QUADOCC[1:]), "trained": trained,
    }, sort_keys=True)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in state.items()}, str(path), metadata={"o3n": meta})
