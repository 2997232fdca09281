"""The reference model as a float32, differentiable network: the same block modules and the
same tensor names as the checkpoint (params.py, export.py), with trainable leaves.

Nothing here forks the model. `model.forward` runs unchanged on a `TrainParams`, a `Params`
whose tables hold float32 leaves with `requires_grad`, and whose `conv` puts a batch norm
(training statistics over the sample's positions, as MonoScene trains with one sample per
GPU) after every conv that the checkpoint stores BN-folded. `export_state()` folds those
batch norms with their running statistics exactly as params.py documents
(`W' = W gamma / sqrt(var + eps)`, `b' = (b - mean) gamma / sqrt(var + eps) + beta`), so the
result loads in `Params.load` and in `o3n convert` unchanged.

The one replaced function is the selective scan of block 5 (`b05_psm.selective_scan`, a
step-by-step loop that autograd would record 2,880 times a block): `chunked_scan` computes
the same recurrence in closed form over chunks (`test_trainable.py` checks it against the loop in float64),
and `scan_patched()` swaps it in only while training runs.
"""
import contextlib
import math

import torch

from . import b05_psm, export, scenes, spec, tables
from .params import BN_EPS, Params


def _closed_form(la, x):
    """Inside each row of length K: h_t = sum_{s <= t} exp(c_t - c_s) x_s with c the running
    sum of the log decays la (<= 0), so every exponent is <= 0. la, x: ... x K."""
    K = la.shape[-1]
    c = torch.cumsum(la, dim=-1)
    diff = (c[..., :, None] - c[..., None, :]).clamp_max(0.0)      # [t, s] = c_t - c_s
    w = torch.exp(diff) * torch.ones(K, K, dtype=la.dtype).tril()
    return torch.einsum("...ts,...s->...t", w, x), c


def chunked_scan(u, delta, A, B, chunk=16):
    """h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t (h_0 = 0), as b05_psm.selective_scan,
    without a loop over t: the closed form inside chunks of `chunk` steps, then the same
    closed form over the chunks for the state each chunk starts from."""
    d, L = u.shape
    n = -(-L // chunk)
    pad = n * chunk - L
    la = delta * A[:, None]                      # log decay, <= 0
    x = delta * B[None, :] * u
    if pad:
        la = torch.cat([la, la.new_zeros(d, pad)], dim=1)
        x = torch.cat([x, x.new_zeros(d, pad)], dim=1)
    la = la.reshape(d, n, chunk)
    x = x.reshape(d, n, chunk)
    local, c = _closed_form(la, x)                # D x n x K, from inside the chunk
    # State after chunk i: E_i = exp(c_i,K) E_{i-1} + local_i,K; the chunk-level scan of
    # (log decay c_i,K, input local_i,K), shifted by one, is what enters chunk i.
    ends, _ = _closed_form(c[..., -1], local[..., -1])        # D x n
    h0 = torch.cat([ends.new_zeros(d, 1), ends[:, :-1]], dim=1)
    h = local + torch.exp(c) * h0[..., None]
    return h.reshape(d, n * chunk)[:, :L]


@contextlib.contextmanager
def scan_patched():
    old = b05_psm.selective_scan
    b05_psm.selective_scan = chunked_scan
    try:
        yield
    finally:
        b05_psm.selective_scan = old


class TrainParams(Params):
    """Trainable float32 parameters under the checkpoint's names, plus one batch norm per
    BN-folded conv (`<conv>.bn.{weight,bias,running_mean,running_var}`, kept apart from the
    checkpoint's names and folded away by `export_state`)."""

    def __init__(self, init_state, momentum=0.05):
        tensors = {k: v.detach().to(torch.float32).clone().requires_grad_(True)
                   for k, v in init_state.items()}
        super().__init__(tensors, None, torch.float32)
        self.bn = {}            # conv name -> dict(weight, bias, mean, var, out_axis)
        self.training = True
        self.momentum = momentum
        # Frozen batch norms normalise by their stored statistics in training too, so the
        # network trained is the network exported (BN folded): per-frame statistics of a
        # one-frame batch act as an instance norm that the folded checkpoint cannot reproduce
        # (diagnose.py, docs/RESULTS.md "Why the objects are missed").
        self.frozen_bn = False

    def conv(self, name, x, fn, wshape, fan_in, out_axis=0, bn=True, relu_after=False):
        w = self.get(name + ".weight", wshape)
        b = self.get(name + ".bias", (wshape[out_axis],))
        if not bn:
            return fn(x, w, b)
        cout = wshape[out_axis]
        st = self.bn.get(name)
        if st is None:
            # The initial checkpoint's folded conv stays the conv; the batch norm starts as
            # the identity on its statistics (gamma 1, beta 0).
            st = dict(weight=torch.ones(cout, requires_grad=True),
                      bias=torch.zeros(cout, requires_grad=True),
                      mean=torch.zeros(cout), var=torch.ones(cout), out_axis=out_axis,
                      seen=False)
            self.bn[name] = st
        y = fn(x, w, torch.zeros_like(b))         # the conv bias is beta's job here
        dims = tuple(range(1, y.dim()))
        if self.training and not self.frozen_bn:
            mean = y.mean(dim=dims)
            var = y.var(dim=dims, unbiased=False)
            with torch.no_grad():
                m = 1.0 if not st["seen"] else self.momentum
                st["mean"].mul_(1 - m).add_(m * mean.detach())
                st["var"].mul_(1 - m).add_(m * var.detach())
                st["seen"] = True
        else:
            mean, var = st["mean"], st["var"]
        shape = (-1,) + (1,) * (y.dim() - 1)
        yn = (y - mean.reshape(shape)) / torch.sqrt(var.reshape(shape) + BN_EPS)
        return yn * st["weight"].reshape(shape) + st["bias"].reshape(shape)

    def parameters(self, exclude=()):
        ps = [v for k, v in self.t.items() if v.requires_grad and k not in exclude]
        for st in self.bn.values():
            ps += [st["weight"], st["bias"]]
        return ps

    def export_state(self):
        """The checkpoint's tensors, float32, batch norms folded (params.py's rule)."""
        out = {}
        with torch.no_grad():
            for k, v in self.t.items():
                out[k] = v.detach().clone()
            for name, st in self.bn.items():
                k = st["weight"] / torch.sqrt(st["var"] + BN_EPS)
                w = out[name + ".weight"]
                shape = [1] * w.dim()
                shape[st["out_axis"]] = -1
                out[name + ".weight"] = w * k.reshape(shape)
                out[name + ".bias"] = st["bias"] - st["mean"] * k
        return {k: v.to(torch.float32).contiguous() for k, v in out.items()}

    def bn_state(self):
        return {f"{n}.bn.{f}": st[f].detach().clone() for n, st in self.bn.items()
                for f in ("weight", "bias", "mean", "var")}

    def load_bn_state(self, d):
        for key, v in d.items():
            n, f = key.rsplit(".bn.", 1)
            st = self.bn[n]
            if f in ("weight", "bias"):
                st[f] = v.clone().requires_grad_(True)
            else:
                st[f] = v.clone()
            st["seen"] = True


def initial_state(seed):
    """A seeded reference checkpoint (export.py) as the starting point: its fan-in scaled,
    BN-folded weights give every block unit-scale outputs before any training."""
    return export.export(seed)
