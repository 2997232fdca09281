"""Golden cases: one folder per case (see tests/reference/README.md for the layout)."""
import shutil
from pathlib import Path

import numpy as np
import torch

from . import export, model, spec, tables
from .fixtures import load_png, save_json, save_npy, save_png, sha256
from .vocab import Vocab, seeded_text

# Which tensor is each block's input, for the std ratio the manifest records (SPEC: every
# block's output within a factor 10 of its input's). The labels are categorical: no ratio.
BLOCK_INPUT = {
    "01_encoder_1_2": "00_input", "01_encoder_1_4": "01_encoder_1_2",
    "01_encoder_1_8": "01_encoder_1_4", "01_encoder_1_16": "01_encoder_1_8",
    "02_decoder_1_8": "01_encoder_1_16", "02_decoder_1_4": "01_encoder_1_16",
    "02_decoder_1_2": "01_encoder_1_16", "03_flosp_cube": "02_decoder_1_2",
    "04_flosp_cylinder": "02_decoder_1_2", "05_psm_stage1": "04_flosp_cylinder",
    "06_psm_stage2": "05_psm_stage1", "07_voxelise_l2": "05_psm_stage1",
    "07_voxelise_l3": "06_psm_stage2", "08_unet": "03_flosp_cube",
    "09_occupancy_logits": "08_unet", "10_distiller_hidden": "08_unet",
    "11_cost": "10_distiller_hidden", "12_oca": "11_cost",
}
# Blocks kept for a case whose trace is not full: the 3D part and the outputs.
FINAL_BLOCKS = ("03_flosp_cube", "08_unet", "09_occupancy_logits", "10_distiller_hidden",
                "11_cost", "12_oca", "13_labels")
# A label may differ from the reference's only at a voxel whose top-two scores are closer than
# this (the manifest's near_ties count them; the Rust runners read it from the tolerance).
NEAR_TIE_GAP = 1e-4
TOLERANCE = {
    "float32": {"class": "close", "rtol_of_max_abs": 1e-4,
                "meaning": "max |rust - ref| <= 1e-4 * max |ref| per block"},
    "uint8": {"class": "exact", "except": "voxels whose top-two scores are within 1e-4",
              "near_tie_gap": NEAR_TIE_GAP},
    "tables": {"class": "exact"},
    "regen": {"class": "close", "rtol_of_max_abs": 1e-6,
              "meaning": "regen.sh --check: float fixtures against a fresh regeneration"},
}


def std_ratios(trace):
    std = {k: float(v.double().std()) for k, v in trace.items() if k != "13_labels"}
    ratio = {k: std[k] / std[i] for k, i in BLOCK_INPUT.items()}
    return std, ratio


def near_ties(trace, vocab):
    """Voxels whose label rests on a top-two gap below NEAR_TIE_GAP (occupancy logits, or the
    novel scores cos + p at their half-resolution cell)."""
    lg = trace["09_occupancy_logits"].double()
    top2 = torch.topk(lg, 2, dim=0).values
    ties = (top2[0] - top2[1]) < NEAR_TIE_GAP
    novel = vocab.novel_entries()
    if len(novel) >= 2:
        s = (trace["11_cost"] + trace["12_oca"])[novel].double()
        t2 = torch.topk(s, 2, dim=0).values
        half = (t2[0] - t2[1]) < NEAR_TIE_GAP
        up = half.repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
        ties = ties | (up & (torch.argmax(lg, dim=0) == 4))
    return int(ties.sum())


def write_case(out, ckpt_path, ckpt_rel, seed, image, cal, names, text, command, full=True,
               extra_names=None):
    """Run the reference on one image and write the case folder `out`."""
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    P = export.load(ckpt_path)
    prototypes = P.get(model.PROTOTYPES, (len(spec.QUADOCC) - 1, spec.EMB))
    text = torch.as_tensor(np.asarray(text, np.float32))
    vocab = Vocab.compile(names, text.double(), prototypes)
    tabs = tables.all_tables(cal)
    trace, vocab = model.forward(P, image, tabs, vocab)
    files = {}

    def put(rel, arr):
        save_npy(out / rel, arr)
        files[rel] = {"dtype": str(arr.dtype), "shape": list(arr.shape)}

    save_png(out / "image.png", image)
    files["image.png"] = {"dtype": "uint8", "shape": list(image.shape)}
    save_json(out / "calibration.json", cal.to_json())
    for k, v in tabs.items():
        put(f"tables/{k}.npy", v)
    (out / "vocab").mkdir()
    (out / "vocab" / "names.txt").write_text("".join(n + "\n" for n in names))
    put("vocab/text.npy", text.numpy())
    put("vocab/aligned.npy", vocab.aligned.numpy().astype(np.float32))
    keep = trace.keys() if full else FINAL_BLOCKS
    for k in keep:
        v = trace[k]
        arr = v.numpy() if v.dtype == torch.uint8 else v.numpy().astype(np.float32)
        put(f"blocks/{k}.npy", arr)
    std, ratio = std_ratios(trace)
    for rel in files:
        files[rel]["sha256"] = sha256(out / rel)
    manifest = {
        "case": out.name,
        "command": command,
        "checkpoint": {"seed": seed, "file": ckpt_rel, "sha256": sha256(ckpt_path)},
        "calibration": cal.to_json(),
        "vocab": {"names": list(names), "roles": vocab.roles,
                  "nma": {"beta": spec.NMA_BETA, "lambda": spec.NMA_LAMBDA}},
        "trace": "full" if full else "final",
        "tolerance": TOLERANCE,
        "near_ties": near_ties(trace, vocab),
        "block_std": std,
        "std_ratio": ratio,
        "files": files,
        "reference_dtype": "float64 compute from float32 weights; stored as float32",
    }
    save_json(out / "manifest.json", manifest)
    bad = {k: r for k, r in ratio.items() if not 0.1 <= r <= 10.0}
    return manifest, bad


def read_image(path):
    img = load_png(path)
    if img.shape != (spec.H, spec.W, 3):
        raise SystemExit(f"{path}: image is {img.shape[1]} x {img.shape[0]}, the tiny preset "
                         f"needs {spec.W} x {spec.H} (W x H)")
    return img


def default_text(ckpt_path, seed):
    P = export.load(ckpt_path)
    protos = P.get(model.PROTOTYPES, (len(spec.QUADOCC) - 1, spec.EMB))
    return seeded_text(protos.numpy(), seed).astype(np.float32)
