"""Parameters: a flat name -> tensor table, created on first use when exporting a checkpoint.

Every block asks for its parameters through `Params`. Loading a checkpoint fills the table and
any missing or mis-shaped name is an error. Exporting (`Params.fresh`) creates each parameter
the first time the forward pass asks for it, in forward order, from one seeded generator, and
folds batch norm into the preceding conv with statistics measured on the calibration image:

    running_mean = batch mean * (1 + 0.1 n1) + 0.1 * batch std * n2
    running_var  = batch var * exp(0.3 n3)
    gamma ~ U(0.7, 1.3), beta = 0.1 n4                 (n_i standard normal per channel)
    W' = W * gamma / sqrt(var + 1e-5)   (on the output-channel axis)
    b' = (b - mean) * gamma / sqrt(var + 1e-5) + beta

so every conv-BN output is close to N(beta, gamma^2): this is the scaling rule that keeps every
block's output within a factor 10 of its input's (the manifest records it). Weights without BN
use fan-in scaling (std 1 / sqrt(fan_in), or sqrt(2 / fan_in) before a ReLU).
"""
import math

import torch

BN_EPS = 1e-5


class Params:
    def __init__(self, tensors, generator=None, dtype=torch.float64):
        self.t = tensors
        self.g = generator
        self.dtype = dtype
        self.order = []           # names in creation / first-use order
        self.block = None         # the SPEC block being run (for `stats`)
        self.macs = {}            # block -> multiply-accumulates (every nominal tap)
        self.param_block = {}     # tensor name -> block that first used it

    def count(self, macs):
        self.macs[self.block] = self.macs.get(self.block, 0) + int(macs)

    @classmethod
    def fresh(cls, seed, dtype=torch.float64):
        g = torch.Generator().manual_seed(seed)
        return cls({}, g, dtype)

    @classmethod
    def load(cls, tensors, dtype=torch.float64):
        return cls({k: v.to(dtype) for k, v in tensors.items()}, None, dtype)

    @property
    def creating(self):
        return self.g is not None

    # -- random draws (float64, deterministic) --
    def randn(self, *shape):
        return torch.randn(*shape, generator=self.g, dtype=torch.float64)

    def rand(self, *shape):
        return torch.rand(*shape, generator=self.g, dtype=torch.float64)

    def _new(self, name, value):
        if name in self.t:
            raise KeyError(f"parameter {name} created twice")
        # Round to f32 once: the checkpoint is f32 and both sides compute from these values.
        self.t[name] = value.to(torch.float32).to(self.dtype)
        self.order.append(name)
        return self.t[name]

    def get(self, name, shape, init="normal", std=None):
        """The tensor `name` of `shape`; created with `init` when exporting."""
        shape = tuple(shape)
        if name not in self.t:
            if not self.creating:
                raise KeyError(f"checkpoint has no tensor {name}")
            if init == "normal":
                v = self.randn(*shape) * std
            elif init == "zeros":
                v = torch.zeros(shape, dtype=torch.float64)
            elif init == "ones":
                v = torch.ones(shape, dtype=torch.float64)
            elif init == "ln_weight":
                v = 1.0 + 0.1 * self.randn(*shape)
            elif init == "ln_bias":
                v = 0.1 * self.randn(*shape)
            elif init == "bias":
                v = 0.05 * self.randn(*shape)
            else:
                raise ValueError(init)
            self._new(name, v)
        t = self.t[name]
        if tuple(t.shape) != shape:
            raise ValueError(f"tensor {name}: shape {tuple(t.shape)}, expected {shape}")
        if name not in self.order:
            self.order.append(name)
        self.param_block.setdefault(name, self.block)
        return t

    def conv(self, name, x, fn, wshape, fan_in, out_axis=0, bn=True, relu_after=False):
        """Apply `fn(x, weight, bias)`; when exporting, create the weight (and fold BN)."""
        wname, bname = name + ".weight", name + ".bias"
        cout = wshape[out_axis]
        if self.creating and wname not in self.t:
            gain = 2.0 if relu_after else 1.0
            w = self.randn(*wshape) * math.sqrt(gain / fan_in)
            b = torch.zeros(cout, dtype=torch.float64) if bn else 0.05 * self.randn(cout)
            if bn:
                y = fn(x, w.to(x.dtype), torch.zeros(cout, dtype=x.dtype))
                dims = [d for d in range(1, y.dim())]    # unbatched: channel axis 0
                mean = y.mean(dim=dims).to(torch.float64)
                var = y.var(dim=dims, unbiased=False).to(torch.float64)
                std = var.clamp_min(1e-12).sqrt()
                run_mean = mean * (1 + 0.1 * self.randn(cout)) + 0.1 * std * self.randn(cout)
                run_var = var.clamp_min(1e-8) * torch.exp(0.3 * self.randn(cout))
                gamma = 0.7 + 0.6 * self.rand(cout)
                beta = 0.1 * self.randn(cout)
                k = gamma / torch.sqrt(run_var + BN_EPS)
                bshape = [1] * len(wshape)
                bshape[out_axis] = cout
                w = w * k.reshape(bshape)
                b = (b - run_mean) * k + beta
            self._new(wname, w)
            self._new(bname, b)
        w = self.get(wname, wshape)
        b = self.get(bname, (cout,))
        y = fn(x, w, b)
        # Per output element of a conv, or per input element of a transposed conv.
        self.count((y.numel() if out_axis == 0 else x.numel()) * math.prod(wshape[1:]))
        return y

    def linear(self, name, x, cin, cout, bias=True, relu_after=False):
        """Per-position linear on the last axis of x (`..., cin`)."""
        w = self.get(name + ".weight", (cout, cin), std=math.sqrt((2.0 if relu_after else 1.0) / cin))
        y = x @ w.t()
        self.count(x.numel() * cout)
        if bias:
            y = y + self.get(name + ".bias", (cout,), init="bias")
        return y

    def layer_norm(self, name, x, c):
        """LayerNorm over the last axis (eps 1e-5, affine)."""
        w = self.get(name + ".weight", (c,), init="ln_weight")
        b = self.get(name + ".bias", (c,), init="ln_bias")
        return torch.nn.functional.layer_norm(x, (c,), w, b, eps=BN_EPS)

    def state_dict(self):
        return {k: self.t[k].to(torch.float32).contiguous() for k in self.order}
