"""Command line of the reference: python -m o3n_ref {export,case,regen,check,stats,names,scene}
and, for the synthetic world and training (TRAINING.md), {embed,world,dataset,train,evaluate,
texts,curves}."""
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


# ---- the synthetic world, the teacher, training and evaluation (TRAINING.md) ----

def add_world_commands(sub):
    e = sub.add_parser("embed", help="embed the class names with all-MiniLM-L6-v2 into embeddings/")
    e.add_argument("--out", default=None)
    w = sub.add_parser("world", help="render one synthetic frame: image, ground truth, preview")
    w.add_argument("--seed", type=int, required=True)
    w.add_argument("--out", required=True)
    d = sub.add_parser("dataset", help="frames of a split by seed: a training cache, an eval folder "
                       "(o3n eval --data) or calibration panoramas")
    d.add_argument("--split", choices=["train", "dense", "heldout", "val", "calib"], required=True)
    d.add_argument("--count", type=int, required=True)
    d.add_argument("--out", required=True)
    d.add_argument("--layout", choices=["cache", "eval", "panoramas"], default="cache")
    d.add_argument("--jobs", type=int, default=2)
    t = sub.add_parser("train", help="train O3N-tiny on a frame cache (resumable)")
    t.add_argument("--cache", required=True)
    t.add_argument("--run", required=True)
    t.add_argument("--cpu-minutes", type=float, default=90.0,
                   help="budget in CPU minutes of the process, all threads (90 = 45 min of both cores)")
    t.add_argument("--wall-minutes", type=float, default=80.0, help="and a wall-clock cap")
    t.add_argument("--steps", type=int, default=100000)
    t.add_argument("--lr", type=float, default=2e-3)
    t.add_argument("--wd", type=float, default=1e-3)
    t.add_argument("--seed", type=int, default=11)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--val-every", type=int, default=400)
    t.add_argument("--above-ground-weight", type=float, default=1.0,
                   help="cross-entropy weight factor of occupied voxels above the ground layer")
    t.add_argument("--above-ground-from", type=int, default=0, help="... from this step on")
    t.add_argument("--frozen-bn", action="store_true",
                   help="batch norms use their stored statistics in training too (train the folded network)")
    t.add_argument("--above-scal", action="store_true",
                   help="sem_scal and geo_scal once more on the layers above the ground")
    t.add_argument("--vox-pix-weight", type=float, default=1.0, help="weight of L_vox-pix")
    t.add_argument("--frames", type=int, default=None,
                   help="train on the first N frames of the cache only (the overfit test, diagnose.py)")
    v = sub.add_parser("evaluate", help="score a checkpoint in float32 on an eval folder, as o3n eval")
    v.add_argument("--checkpoint", default=None)
    v.add_argument("--data", required=True)
    v.add_argument("--names", default="vehicle,person,road,building,vegetation,terrain")
    v.add_argument("--extended", action="store_true", help="score against labels_ext.npy (world.CLASSES)")
    v.add_argument("--only-with", default=None, help="only frames whose extended ground truth has observed voxels of this class")
    v.add_argument("--json", default=None)
    v.add_argument("--method", default="O3N-tiny (PyTorch f32)")
    v.add_argument("--pred", default=None, help="score these predictions (PRED/<frame>/labels.npy, "
                   "o3n run's layout) instead of running the checkpoint")
    x = sub.add_parser("texts", help="write the committed text embeddings of some names as "
                       "text.npy + names.txt (o3n vocab --texts)")
    x.add_argument("--names", required=True)
    x.add_argument("--out", required=True)
    q = sub.add_parser("confusion", help="where each ground-truth class goes: occupancy channel "
                       "and label per extended class, in % (a checkpoint on an eval folder)")
    q.add_argument("--checkpoint", required=True)
    q.add_argument("--data", required=True)
    q.add_argument("--frames", type=int, default=40, help="the first N frames of DATA")
    q.add_argument("--names", default="vehicle,person,road,building,vegetation,terrain,box")
    dg = sub.add_parser("diagnose", help="where a checkpoint's object voxels go wrong: IoU by distance, "
                        "height and object size, the ground truth in the grid, oracles (diagnose.py)")
    dg.add_argument("--checkpoint")
    dg.add_argument("--data")
    dg.add_argument("--from-json", default=None, help="print the tables of a saved --json instead")
    dg.add_argument("--frames", type=int, default=200, help="the first N frames of DATA")
    dg.add_argument("--json", default=None)
    bc = sub.add_parser("bncheck", help="a run's occupancy head with the batch norms' frame statistics, "
                        "stored statistics (the export) and re-estimated ones (diagnose.py)")
    bc.add_argument("--run", required=True)
    bc.add_argument("--cache", required=True)
    bc.add_argument("--frames", type=int, default=8, help="the first N frames of the cache")
    sn = sub.add_parser("snapshot", help="a run's saved state (state.pt) as a checkpoint, while it trains")
    sn.add_argument("--run", required=True)
    sn.add_argument("--cache", required=True)
    sn.add_argument("--out", required=True)
    sub.add_parser("selfcheck", help="check the synthetic world and the training path (selfcheck.py)")
    c = sub.add_parser("curves", help="plot a run's curves.csv to a PNG")
    c.add_argument("--csv", required=True)
    c.add_argument("--out", required=True)


def cmd_embed(a):
    from . import teacher
    teacher.write_embeddings(a.out or teacher.EMB_DIR)
    print(f"wrote {len(teacher.NAMES)} embeddings of {teacher.PROMPT!r}")


def cmd_world(a):
    from . import dataset, render
    from .fixtures import save_png
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    f = dataset.make_frame(a.seed)
    save_png(out / "image.png", f["image"])
    np.save(out / "labels.npy", f["labels"])
    np.save(out / "labels_ext.npy", f["labels_ext"])
    np.save(out / "classes.npy", f["cls"])
    print(f"seed {a.seed}: wrote {out}/image.png, labels.npy, labels_ext.npy, classes.npy")


def cmd_dataset(a):
    from . import dataset
    if a.layout == "cache":
        dataset.build_cache(a.split, a.count, a.out, a.jobs)
    elif a.layout == "eval":
        dataset.write_eval_dir(a.split, a.count, a.out, a.jobs, cache=Path(a.out) / ".cache")
    else:
        dataset.write_panoramas(a.split, a.count, a.out)
    print(f"{a.split}: {a.count} frames in {a.out} ({a.layout})")


def cmd_train(a):
    from . import train
    tr = train.Trainer(a.cache, a.run, steps=a.steps, lr=a.lr, wd=a.wd, seed=a.seed, log_every=25,
                       val_every=a.val_every, val_frames=8, save_every=100, frames=a.frames,
                       frozen_bn=a.frozen_bn, above_scal=a.above_scal, w_vp=a.vox_pix_weight,
                       above_ground_weight=a.above_ground_weight, above_ground_from=a.above_ground_from)
    tr.train(resume=True, time_budget=a.cpu_minutes * 60, wall_budget=a.wall_minutes * 60)
    print(f"checkpoint {Path(a.run) / 'checkpoint.safetensors'}")


def cmd_evaluate(a):
    import json
    from . import evaluate
    names = [n for n in a.names.split(",") if n]
    if a.pred:
        res = evaluate.score_predictions(a.pred, a.data, names, a.extended, a.only_with)
    else:
        frames = evaluate.read_eval_dir(a.data, extended=a.extended or bool(a.only_with))
        frames = evaluate.with_class(frames, a.only_with)
        P = evaluate.load_model(a.checkpoint)
        res = evaluate.evaluate_frames(P, frames, names, extended=a.extended)
        res["frames"] = len(frames)
    res["names"] = names
    print(f"{res['frames']} frames, vocabulary {names}")
    print(evaluate.table(res, a.method))
    if a.extended:
        print("extended classes: " + ", ".join(f"{n} {evaluate.fmt(res['per_class'][n])}"
                                                for n in ("box", "bench", "pole")))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, sort_keys=True) + "\n")


def cmd_texts(a):
    from . import teacher
    names = [n for n in a.names.split(",") if n]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "text.npy", teacher.text(names).astype(np.float32))
    (out / "names.txt").write_text("".join(n + "\n" for n in names))
    print(f"wrote {out}/text.npy ({len(names)} x 512) and names.txt")


def cmd_curves(a):
    from . import plot
    plot.curves(a.csv, a.out)
    print(f"wrote {a.out}")


def cmd_confusion(a):
    from . import evaluate
    names = [n for n in a.names.split(",") if n]
    frames = evaluate.read_eval_dir(a.data, extended=True)[: a.frames]
    occ, lab, heads = evaluate.occupancy_confusion(evaluate.load_model(a.checkpoint), frames, names)
    print(f"{len(frames)} frames, vocabulary {names}; rows: ground truth, % of its scored voxels\n")
    print(evaluate.confusion_tables(occ, lab, heads, names))


def cmd_diagnose(a):
    from . import diagnose
    if a.from_json:
        print(diagnose.report(diagnose.from_json(a.from_json)))
    else:
        diagnose.main(a.checkpoint, a.data, a.frames, a.json)


def cmd_bncheck(a):
    from . import diagnose
    diagnose.batch_norm_check(a.run, a.cache, a.frames)


def cmd_snapshot(a):
    from . import train
    tr = train.Trainer(a.cache, a.run, steps=1, frames=1)
    tr.load()
    tr.export_checkpoint(a.out)
    print(f"step {tr.step} ({tr.cpu_before / 60:.1f} CPU minutes): wrote {a.out}")


def cmd_selfcheck(a):
    from . import selfcheck
    selfcheck.main()


WORLD_COMMANDS = {"selfcheck": cmd_selfcheck, "embed": cmd_embed, "world": cmd_world, "dataset": cmd_dataset, "train": cmd_train,
                  "evaluate": cmd_evaluate, "texts": cmd_texts, "curves": cmd_curves,
                  "confusion": cmd_confusion, "diagnose": cmd_diagnose,
                  "bncheck": cmd_bncheck, "snapshot": cmd_snapshot}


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
    pq = sub.add_parser("psmquant", help="the int8 scheme simulated on P-SMamba: SQNR per block")
    pq.add_argument("--checkpoint", required=True)
    pq.add_argument("--image", action="append", required=True, help="a panorama (repeat)")
    pq.add_argument("--full", action="store_true", help="every variant (docs/QUANTIZATION.md)")
    pq.add_argument("--oca", help="instead: OCA's own int8 tensors, against these text "
                    "embeddings (.npy with names.txt beside it)")
    pq.add_argument("--oca-rows", type=int, help="with --oca: only the first N names")
    sc = sub.add_parser("scene", help="render a test scene to a PNG")
    sc.add_argument("--seed", type=int, required=True)
    sc.add_argument("--out", required=True)
    add_world_commands(sub)
    a = ap.parse_args()
    torch.set_num_threads(getattr(a, "threads", 1) or 1)
    if a.cmd in WORLD_COMMANDS:
        WORLD_COMMANDS[a.cmd](a)
        return
    if a.cmd == "export":
        export.save(export.export(a.seed), a.out, a.seed)
    elif a.cmd == "case":
        cmd_case(a)
    elif a.cmd == "regen":
        regen(a.out)
    elif a.cmd == "fakequant":
        from . import fakequant
        fakequant.report(a.checkpoint, golden.read_image(a.image))
    elif a.cmd == "psmquant":
        from . import psmquant
        if a.oca:
            psmquant.oca_report(a.checkpoint, a.image, a.oca, a.oca_rows)
        else:
            psmquant.report(a.checkpoint, a.image, a.full)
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
