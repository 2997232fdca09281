"""Synthetic QuadOcc-like frames by seed: generation, a cache for training, and the eval data
layout of docs/CLI.md (`o3n eval --data DIR`).

Splits are seed ranges, so nothing generated needs committing: training frames are seeds
TRAIN_SEED + i and DENSE_SEED + i (scenes with more small objects), held-out frames
HELDOUT_SEED + i, the small validation set that training watches VAL_SEED + i, int8
calibration panoramas CALIB_SEED + i (all disjoint for i < 100,000).

A cached frame (`<dir>/<seed>.npz`) holds the image, the per-pixel extended class map, both
ground truths, and the voxel-pixel pairs of L_vox-pix: for every full-resolution pixel whose
ray hits a surface inside the grid, the half-resolution voxel (32 x 32 x 4, the distiller's
grid) holding the hit point (nudged 5 cm into the surface) and the half-resolution teacher
pixel (48 x 192) it falls in. Only the first surface along a ray pairs with a pixel, as OVO's
un-occluded pairs.
"""
import json
from multiprocessing import Pool
from pathlib import Path

import numpy as np

from . import render, scenes, spec, world
from .fixtures import save_png

TRAIN_SEED = 100_000
DENSE_SEED = 200_000      # training frames with more small objects (world.random_scene(dense))
HELDOUT_SEED = 900_000
CALIB_SEED = 700_000
VAL_SEED = 800_000
SPLITS = {"train": TRAIN_SEED, "dense": DENSE_SEED, "heldout": HELDOUT_SEED, "calib": CALIB_SEED, "val": VAL_SEED}
LIGHT_CODE = {k: i for i, k in enumerate(world.LIGHTING)}


def pairs(depth, z_min=spec.QUADOCC_Z[0]):
    """(voxel, pixel) pairs at half resolution, unique, sorted (see the module doc)."""
    d = scenes.rays().reshape(-1, 3)
    t = depth.reshape(-1).astype(np.float64)
    fin = np.isfinite(t)
    p = (t[fin] + 0.05)[:, None] * d[fin]
    vox = render.voxel_index(p, z_min, scale=2)
    v, u = np.divmod(np.nonzero(fin)[0], spec.W)
    pix = (v // 2) * (spec.W // 2) + u // 2
    ok = vox >= 0
    key = np.unique(vox[ok].astype(np.int64) * 100_000 + pix[ok])
    return (key // 100_000).astype(np.int32), (key % 100_000).astype(np.int32)


def is_dense(seed):
    return DENSE_SEED <= seed < DENSE_SEED + 100_000


def make_frame(seed):
    f = render.render_frame(seed, dense=is_dense(seed))
    pv, pp = pairs(f["depth"])
    return dict(seed=np.int64(seed), image=f["image"], cls=f["cls"], labels=f["labels"],
                labels_ext=f["labels_ext"], pair_vox=pv, pair_pix=pp,
                light=np.int8(LIGHT_CODE[f["scene"].light["kind"]]),
                present=np.array(sorted({o.cls for o in f["scene"].objects}), np.uint8))


def _write_cache(args):
    seed, out = args
    path = Path(out) / f"{seed}.npz"
    if not path.exists():
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **make_frame(seed))
        tmp.rename(path)
    return seed


def build_cache(split, count, out, jobs=2, start=0):
    """Frames `start .. start + count - 1` of `split` into `out` (skips those already there)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = [SPLITS[split] + i for i in range(start, start + count)]
    todo = [(s, str(out)) for s in seeds if not (out / f"{s}.npz").exists()]
    if jobs > 1 and len(todo) > 1:
        with Pool(jobs) as pool:
            for k, _ in enumerate(pool.imap_unordered(_write_cache, todo, chunksize=4)):
                if (k + 1) % 200 == 0:
                    print(f"  {k + 1} / {len(todo)} frames", flush=True)
    else:
        for a in todo:
            _write_cache(a)
    return seeds


def load(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def write_eval_dir(split, count, out, jobs=2, cache=None):
    """The eval layout of docs/CLI.md: `<out>/<frame>/{image.png, labels.npy}` plus
    `labels_ext.npy` (extended ids, for open-vocabulary classes) and `frame.json`."""
    out = Path(out)
    cache = Path(cache) if cache else out / ".cache"
    seeds = build_cache(split, count, cache, jobs)
    for i, s in enumerate(seeds):
        f = load(cache / f"{s}.npz")
        d = out / f"{split}-{i:04d}"
        d.mkdir(parents=True, exist_ok=True)
        save_png(d / "image.png", f["image"])
        np.save(d / "labels.npy", np.ascontiguousarray(f["labels"]))
        np.save(d / "labels_ext.npy", np.ascontiguousarray(f["labels_ext"]))
        (d / "frame.json").write_text(json.dumps({
            "seed": int(s), "lighting": world.LIGHTING[int(f["light"])],
            "classes_present": [world.CLASSES[c] for c in f["present"]]}, sort_keys=True) + "\n")
    return seeds


def write_panoramas(split, count, out):
    """Just the panoramas (`o3n convert --int8 --calib DIR`): <out>/<split>-<i>.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        img, _, _ = render.render(world.random_scene(SPLITS[split] + i))
        save_png(out / f"{split}-{i:02d}.png", img)
