"""Times the PyTorch reference of O3N-tiny in float32 on ONE thread: the whole forward pass and
each block, on the reference checkpoint and golden case a-default (its image, calibration and
vocabulary), median over --runs passes after --warmup untimed ones. Prints a markdown table.

    tests/reference/.venv/bin/python tests/reference/bench_torch.py [--runs 5] [--warmup 1]

The model code is dtype-generic: the golden fixtures run it in float64, this runs it in float32
(`export.load(..., dtype=torch.float32)`). Blocks are timed from the `P.block = name`
assignment model.forward makes before each block to the next one (merge: to the return), so the
reference itself is unchanged. The P-SMamba selective scan is the reference's Python loop over
the 2,880 (stage 1) and 720 (stage 2) positions, timed as it is. Vocabulary compilation (NMA)
and the calibration tables are host work and are done once, before timing, as on the Rust side.
"""
import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from o3n_ref import export, golden, model, spec, tables  # noqa: E402
from o3n_ref.params import Params  # noqa: E402
from o3n_ref.vocab import Vocab  # noqa: E402

GOLDEN = HERE.parent / "golden"
CKPT = GOLDEN / "checkpoints" / "seed-7.safetensors"
CASE = GOLDEN / "cases" / "a-default"
BLOCKS = ["00_input", "01_encoder", "02_decoder", "03_flosp_cube", "04_flosp_cylinder",
          "05_psm_stage1", "06_psm_stage2", "07_voxelise", "08_unet", "09_occupancy_head",
          "10_distiller", "11_cost", "12_oca", "13_merge"]


class TimedParams(Params):
    """The loaded parameters, timestamping every `P.block = name` of model.forward."""

    def __init__(self, base):
        self.marks = None
        super().__init__(base.t, base.g, base.dtype)

    def __setattr__(self, key, value):
        if key == "block" and getattr(self, "marks", None) is not None:
            self.marks.append((value, time.perf_counter()))
        object.__setattr__(self, key, value)


def inputs(P):
    image = golden.read_image(CASE / "image.png")
    cal = tables.Calibration.from_json(json.loads((CASE / "calibration.json").read_text()))
    tabs = tables.all_tables(cal)
    names = [n for n in (CASE / "vocab" / "names.txt").read_text().splitlines() if n]
    text = torch.as_tensor(np.load(CASE / "vocab" / "text.npy"))
    prototypes = P.get(model.PROTOTYPES, (len(spec.QUADOCC) - 1, spec.EMB))
    vocab = Vocab.compile(names, text.double(), prototypes)
    return image, tabs, vocab


def one_pass(P, image, tabs, vocab):
    """Per-block seconds (in BLOCKS order), the whole pass's seconds, and the labels."""
    P.marks = []
    t0 = time.perf_counter()
    out, _ = model.forward(P, image, tabs, vocab)
    end = time.perf_counter()
    marks, P.marks = P.marks, None
    names = [n for n, _ in marks]
    assert names == BLOCKS, names
    starts = [t for _, t in marks] + [end]
    return [b - a for a, b in zip(starts, starts[1:])], end - t0, out["13_labels"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(1)
    P = TimedParams(export.load(CKPT, dtype=torch.float32))
    image, tabs, vocab = inputs(P)
    per_block = [[] for _ in BLOCKS]
    whole = []
    with torch.inference_mode():
        for i in range(a.warmup + a.runs):
            blocks, total, labels = one_pass(P, image, tabs, vocab)
            if i < a.warmup:
                continue
            for acc, t in zip(per_block, blocks):
                acc.append(t)
            whole.append(total)
    want = np.load(CASE / "blocks" / "13_labels.npy")
    differ = int((labels.numpy() != want).sum())
    med = [statistics.median(v) for v in per_block]
    print(f"PyTorch {torch.__version__} reference, float32, {torch.get_num_threads()} thread, "
          f"case a-default, {a.runs} timed runs after {a.warmup} warm-up "
          f"({differ} of {want.size} labels differ from the float64 fixture)\n")
    print("| block | median ms | min ms | share |")
    print("|---|---:|---:|---:|")
    for name, m, v in zip(BLOCKS, med, per_block):
        print(f"| {name} | {m * 1e3:.2f} | {min(v) * 1e3:.2f} | {100 * m / sum(med):.1f} % |")
    print(f"| whole pass | {statistics.median(whole) * 1e3:.2f} | {min(whole) * 1e3:.2f} | |")
    print(f"\n(sum of the block medians: {sum(med) * 1e3:.2f} ms)")


if __name__ == "__main__":
    main()
