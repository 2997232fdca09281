"""`fakequant --checkpoint C --image I.png`: the int8 scheme of SPEC section 10 simulated in
float64 on the 2D part (blocks 0-2), independently of the Rust core: weights symmetric int8 per
output channel (max-abs scale), every conv output and the normalised input asymmetric int8 per
tensor (this image's own min / max, zero included). Prints each block's SQNR against the
float run, with weights only, activations only and both quantised, so `o3n compare` on the
same image can be judged: a core that matches this simulation adds no error of its own, and
what remains is the scheme on this network."""
import math

import torch

from . import b00_input, export, model, tables
from .params import Params


def _fake_act(y):
    lo, hi = min(y.min().item(), 0.0), max(y.max().item(), 0.0)
    s = (hi - lo) / 255 or 1.0
    z = round(-128 - lo / s)
    return ((torch.round(y / s) + z).clamp(-128, 127) - z) * s


def _fake_weight(w):
    m = w.abs().reshape(w.shape[0], -1).max(dim=1).values.clamp_min(1e-12)
    s = (m / 127).reshape([-1] + [1] * (w.dim() - 1))
    return torch.round(w / s).clamp(-127, 127) * s


def sqnr(ref, x):
    return 10 * math.log10(ref.pow(2).sum() / (ref - x).pow(2).sum().clamp_min(1e-300))


def run(ckpt, image_u8, quant_w, quant_a):
    """Block outputs of blocks 0-2 with the chosen parts fake-quantised."""
    P = export.load(ckpt)
    real_conv, real_input = Params.conv, b00_input.forward

    def conv(self, name, x, fn, wshape, fan_in, out_axis=0, bn=True, relu_after=False):
        if not name.startswith(("enc.", "dec.")):
            return real_conv(self, name, x, fn, wshape, fan_in, out_axis, bn, relu_after)
        w = self.get(name + ".weight", wshape)
        b = self.get(name + ".bias", (wshape[out_axis],))
        y = fn(x, _fake_weight(w) if quant_w else w, b)
        # The caller applies the ReLU; int8 stores the ReLU'd output, and ReLU commutes with
        # this rounding (zero is exact), so quantising before it is the same.
        return _fake_act(y) if quant_a else y

    def normalise(im, dtype):
        x = real_input(im, dtype)
        return _fake_act(x) if quant_a else x

    Params.conv, b00_input.forward = conv, normalise
    try:
        out, _ = model.forward(P, image_u8, tables.all_tables(tables.Calibration()),
                               export.default_vocab(0))
    finally:
        Params.conv, b00_input.forward = real_conv, real_input
    return {k: v for k, v in out.items() if k.startswith(("00_", "01_", "02_"))}


def report(ckpt, image_u8):
    ref = run(ckpt, image_u8, False, False)
    cols = {"weights": (True, False), "activations": (False, True), "both": (True, True)}
    res = {c: run(ckpt, image_u8, *f) for c, f in cols.items()}
    print("| block | " + " | ".join(f"{c} (dB)" for c in cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for k in sorted(ref):
        print(f"| {k} | " + " | ".join(f"{sqnr(ref[k], res[c][k]):.1f}" for c in cols) + " |")
