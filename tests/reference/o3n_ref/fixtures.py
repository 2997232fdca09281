"""Writing and comparing fixture folders: .npy arrays, PNG images, JSON manifests."""
import hashlib
import json
from pathlib import Path

import numpy as np
from PIL import Image


def sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_npy(path, a):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.ascontiguousarray(a), allow_pickle=False)


def save_png(path, img):
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img, "RGB").save(path, optimize=False, compress_level=9)


def load_png(path):
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def save_json(path, obj):
    Path(path).write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


def compare_dirs(expected, actual, rtol=1e-6):
    """Compare two fixture folders file by file. Integer arrays, images and text exactly;
    float arrays within rtol of each array's max magnitude; JSON exactly except the sha256
    of float files (whose last bits may differ across processors). Returns (problems,
    largest relative float difference)."""
    expected, actual = Path(expected), Path(actual)
    problems, worst = [], 0.0
    files_e = sorted(p.relative_to(expected) for p in expected.rglob("*") if p.is_file())
    files_a = sorted(p.relative_to(actual) for p in actual.rglob("*") if p.is_file())
    for missing in sorted(set(files_e) ^ set(files_a)):
        problems.append(f"{missing}: present on one side only")
    for rel in sorted(set(files_e) & set(files_a)):
        e, a = expected / rel, actual / rel
        suffix = rel.suffix
        if suffix == ".npy":
            x, y = np.load(e), np.load(a)
            if x.shape != y.shape or x.dtype != y.dtype:
                problems.append(f"{rel}: {x.dtype}{x.shape} vs {y.dtype}{y.shape}")
            elif np.issubdtype(x.dtype, np.floating):
                scale = float(np.max(np.abs(x))) if x.size else 0.0
                diff = float(np.max(np.abs(x.astype(np.float64) - y))) if x.size else 0.0
                rel_d = diff / scale if scale > 0 else diff
                worst = max(worst, rel_d)
                if rel_d > rtol:
                    problems.append(f"{rel}: float difference {rel_d:.3e} of max |x| > {rtol}")
            elif not np.array_equal(x, y):
                problems.append(f"{rel}: integer arrays differ at {int(np.sum(x != y))} places")
        elif suffix == ".png":
            if not np.array_equal(load_png(e), load_png(a)):
                problems.append(f"{rel}: image pixels differ")
        elif suffix == ".safetensors":
            from safetensors.numpy import load_file
            x, y = load_file(str(e)), load_file(str(a))
            if sorted(x) != sorted(y):
                problems.append(f"{rel}: tensor names differ")
                continue
            for k in x:
                scale = float(np.max(np.abs(x[k]))) or 1.0
                d = float(np.max(np.abs(x[k].astype(np.float64) - y[k]))) / scale
                worst = max(worst, d)
                if x[k].shape != y[k].shape or d > rtol:
                    problems.append(f"{rel}:{k}: differs ({d:.3e})")
        elif suffix == ".json":
            x, y = json.loads(e.read_text()), json.loads(a.read_text())
            if _strip(x) != _strip(y):
                problems.append(f"{rel}: JSON differs")
        elif e.read_bytes() != a.read_bytes():
            problems.append(f"{rel}: bytes differ")
    return problems, worst


def _strip(obj):
    """Manifest comparison: drop float files' hashes and float statistics (compared as arrays)."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if isinstance(v, dict) and v.get("dtype", "").startswith("float"):
                v = {kk: vv for kk, vv in v.items() if kk != "sha256"}
            if k in ("block_std", "std_ratio"):
                v = {kk: round(vv, 4) for kk, vv in v.items()} if isinstance(v, dict) else v
            out[k] = _strip(v)
        return out
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    if isinstance(obj, float):
        return round(obj, 9)
    return obj
