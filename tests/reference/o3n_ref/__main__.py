"""Command line of the reference: python -m o3n_ref {export,case,regen,check,stats}."""
import argparse
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from . import export, golden, model, nma, scenes, spec, tables
from .fixtures import compare_dirs, save_json, save_npy, sha256

CKPT_SEED = 7
CKPT_REL = "checkpoints/seed-7.safetensors"

# The committed cases: (name, scene seed, calibration, vocabulary names, full trace).
CASES = [
    ("a-default", 1, tables.Calibration(), list(export.CLASS_NAMES), True),
    ("b-rotated-fov", 2,
     tables.Calibration(band_deg=(-55.0, 35.0), fov_deg=220.0, rotation_deg=(15.0, 4.0, -3.0),
                        translation=(0.2, -0.1, 0.0)),
     list(export.CLASS_NAMES), True),
    ("c-human360-box", 3, tables.Calibration(z_min=-2.4),
     ["person", "vegetation", "vehicle", "building", "box"], False),
]


def case_text(ckpt, seed, names):
    """Text rows for `names`: the seeded stand-ins of the six QuadOcc names, and for any other
    name a seeded random unit vector (a class nobody trained on)."""
    base = golden.default_text(ckpt, seed)
    g = np.random.default_rng(seed + 1000)
    rows = []
    for n in names:
        if n in export.CLASS_NAMES:
            rows.append(base[export.CLASS_NAMES.index(n)])
        else:
            r = g.standard_normal(spec.EMB)
            rows.append((r / np.linalg.norm(r)).astype(np.float32))
    return np.stack(rows)


def write_nma_case(out, ckpt):
    P = export.load(ckpt)
    protos = P.get(model.PROTOTYPES, (len(export.CLASS_NAMES), spec.EMB)).to(torch.float32)
    text = torch.as_tensor(golden.default_text(ckpt, CKPT_SEED))
    T0, P0 = text.double(), protos.double()
    closed = nma.closed_form(T0, P0)
    walk = nma.iterate(T0, P0)
    gap = float((closed - walk).abs().max())
    assert gap < 1e-6, gap
    out.mkdir(parents=True, exist_ok=True)
    save_npy(out / "text.npy", text.numpy())
    save_npy(out / "prototypes.npy", protos.numpy())
    save_npy(out / "aligned.npy", closed.numpy())
    save_npy(out / "iterated.npy", walk.numpy())
    files = {f: {"sha256": sha256(out / f), "dtype": str(np.load(out / f).dtype)}
             for f in ("text.npy", "prototypes.npy", "aligned.npy", "iterated.npy")}
    save_json(out / "manifest.json", {
        "names": export.CLASS_NAMES, "beta": spec.NMA_BETA, "lambda": spec.NMA_LAMBDA,
        "spectral_radius": nma.spectral_radius(T0, P0),
        "closed_vs_iteration_max_abs": gap,
        "cos_text_prototype_before": nma.cosines(T0, P0).tolist(),
        "cos_text_prototype_after": nma.cosines(closed, P0).tolist(),
        "tolerance": {"class": "close", "atol": 1e-6},
        "command": "tests/reference/regen.sh", "files": files,
    })


CALIB_SCENES = 32
CALIB_SCENE_SEED = 1000


def write_calibration_scenes(out):
    """The representative panoramas int8 calibration runs on (`o3n convert --int8 --calib`):
    scenes rendered from seeds 1000..1031, disjoint from the golden cases' scenes."""
    from .fixtures import save_png
    out.mkdir(parents=True, exist_ok=True)
    for i in range(CALIB_SCENES):
        save_png(out / f"scene-{i:02d}.png", scenes.render_seed(CALIB_SCENE_SEED + i))


def regen(root):
    root = Path(root)
    ckpt = root / CKPT_REL
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    export.save(export.export(CKPT_SEED), ckpt, CKPT_SEED)
    bad_all = {}
    for name, scene_seed, cal, names, full in CASES:
        img = scenes.render_seed(scene_seed)
        man, bad = golden.write_case(root / "cases" / name, ckpt, "../../" + CKPT_REL, CKPT_SEED,
                                     img, cal, names, case_text(ckpt, CKPT_SEED, names),
                                     "tests/reference/regen.sh", full=full)
        man_std = man["std_ratio"]
        print(f"{name}: near ties {man['near_ties']}, std ratio "
              f"{min(man_std.values()):.2f} .. {max(man_std.values()):.2f}")
        bad_all.update({f"{name}/{k}": v for k, v in bad.items()})
    write_nma_case(root / "nma", ckpt)
    write_calibration_scenes(root / "calib-scenes")
    if bad_all:
        raise SystemExit(f"blocks outside a factor 10 of their input's std: {bad_all}")


def cmd_case(a):
    out = Path(a.out)
    img = golden.read_image(a.image)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.safetensors"
    export.save(export.export(a.seed), ckpt, a.seed)
    cal = tables.Calibration(fov_deg=a.fov)
    names = list(export.CLASS_NAMES)
    command = "tests/reference/regen.sh case " + " ".join(shlex.quote(x) for x in sys.argv[2:])
    # write_case clears its folder: write the case into a sibling, then move the checkpoint.
    man, bad = golden.write_case(out / "case", ckpt, "../checkpoint.safetensors", a.seed, img,
                                 cal, names, case_text(ckpt, a.seed, names), command)
    print(f"wrote {out}/case (near ties {man['near_ties']}); checkpoint {ckpt}")
    if bad:
        print(f"warning: std ratio outside [0.1, 10]: {bad}")


def cmd_stats(a):
    P = export.load(Path(a.golden) / CKPT_REL)
    ckpt = Path(a.golden) / CKPT_REL
    for nc in (6, 16):
        names = list(export.CLASS_NAMES) + [f"novel{i}" for i in range(nc - 6)]
        P.macs = {}
        trace, _ = model.forward(P, scenes.render_seed(1), tables.all_tables(tables.Calibration()),
                                 golden.Vocab.compile(names, torch.as_tensor(
                                     case_text(ckpt, CKPT_SEED, names)).double(),
                                     P.get(model.PROTOTYPES, (6, spec.EMB))))
        if nc == 6:
            params = {}
            for n, b in P.param_block.items():
                b = b or "nma_prototypes (host only)"
                params[b] = params.get(b, 0) + P.t[n].numel()
            rows = []
            blocks = ["00_input", "01_encoder", "02_decoder", "03_flosp_cube",
                      "04_flosp_cylinder", "05_psm_stage1", "06_psm_stage2", "07_voxelise",
                      "08_unet", "09_occupancy_head", "10_distiller", "11_cost", "12_oca",
                      "13_merge", "nma_prototypes (host only)"]
            assert set(P.macs) | set(params) <= set(blocks)
            print(f"| block | MACs (Nc = 6) | parameters | output bytes (f32) |")
            print("|---|---:|---:|---:|")
            for b in blocks:
                outs = [k for k in trace if k.split("_")[0] == b.split("_")[0]]
                nbytes = sum(trace[k].numel() * (1 if trace[k].dtype == torch.uint8 else 4)
                             for k in outs)
                print(f"| {b} | {P.macs.get(b, 0):,} | {params.get(b, 0):,} | {nbytes:,} |")
            print(f"| total | {sum(P.macs.values()):,} | {sum(params.values()):,} | |")
            macs6 = P.macs.copy()
        else:
            print(f"\nTotal MACs at Nc = 16: {sum(P.macs.values()):,} "
                  f"(OCA {P.macs.get('12_oca', 0):,}; at Nc = 6 {macs6.get('12_oca', 0):,}). "
                  "The distiller's 32->512 layer and the explicit 512-d cosine are counted as "
                  "the reference runs them; the core folds both (SPEC section 6).")


def main():
    ap = argparse.ArgumentParser(prog="python -m o3n_ref")
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write a random, BN-folded checkpoint")
    e.add_argument("--seed", type=int, required=True)
    e.add_argument("--out", required=True)
    c = sub.add_parser("case", help="make a new golden case from a seed and a PNG")
    c.add_argument("--seed", type=int, required=True)
    c.add_argument("--image", required=True)
    c.add_argument("--out", required=True)
    c.add_argument("--fov", type=float, default=360.0)
    r = sub.add_parser("regen", help="regenerate every committed fixture into a folder")
    r.add_argument("--out", required=True)
    k = sub.add_parser("check", help="compare two fixture folders")
    k.add_argument("--expected", required=True)
    k.add_argument("--actual", required=True)
    s = sub.add_parser("stats", help="MACs, parameters and output bytes per block")
    s.add_argument("--golden", default=str(Path(__file__).resolve().parents[2] / "golden"))
    nm = sub.add_parser("names", help="the checkpoint's tensor names and shapes (markdown)")
    nm.add_argument("--golden", default=str(Path(__file__).resolve().parents[2] / "golden"))
    fq = sub.add_parser("fakequant", help="the int8 scheme simulated on the 2D part: SQNR per block")
    fq.add_argument("--checkpoint", required=True)
    fq.add_argument("--image", required=True)
    sc = sub.add_parser("scene", help="render a test scene to a PNG")
    sc.add_argument("--seed", type=int, required=True)
    sc.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.cmd == "export":
        export.save(export.export(a.seed), a.out, a.seed)
    elif a.cmd == "case":
        cmd_case(a)
    elif a.cmd == "regen":
        regen(a.out)
    elif a.cmd == "fakequant":
        from . import fakequant
        fakequant.report(a.checkpoint, golden.read_image(a.image))
    elif a.cmd == "check":
        problems, worst = compare_dirs(a.expected, a.actual)
        print(f"largest float difference: {worst:.3e} of max |x| (tolerance 1e-6)")
        for p in problems:
            print("MISMATCH", p)
        if problems:
            raise SystemExit(f"{len(problems)} fixture(s) differ")
        print("all fixtures agree")
    elif a.cmd == "stats":
        cmd_stats(a)
    elif a.cmd == "names":
        from safetensors.numpy import load_file
        t = load_file(str(Path(a.golden) / CKPT_REL))
        print("| tensor | shape |\n|---|---|")
        for k in export.export_order(t):
            print(f"| `{k}` | {' x '.join(map(str, t[k].shape))} |")
    elif a.cmd == "scene":
        from .fixtures import save_png
        save_png(a.out, scenes.render_seed(a.seed))


if __name__ == "__main__":
    main()
