"""Block 5 (and the stage-2 blocks of block 6): P-SMamba, Spatial-Mamba on the polar BEV grid
(SPEC section 4). The spiral scan is the raster order of the R x P grid with r outer."""
import math

import torch

from . import spec
from .ops import dw_polar, gelu_tanh, silu, softplus


def selective_scan(u, delta, A, B):
    """h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t over t (N = 1). u, delta: D x L; A: D;
    B: L. Returns h: D x L."""
    d, L = u.shape
    decay = torch.exp(delta * A[:, None])
    drive = delta * B[None, :] * u
    h = torch.empty_like(u)
    state = torch.zeros(d, dtype=u.dtype)
    for t in range(L):
        state = decay[:, t] * state + drive[:, t]
        h[:, t] = state
    return h


def ssm(P, name, x):
    """x: C x R x P (already layer-normed). Returns C x R x P."""
    c, R, Pn = x.shape
    D = 2 * c
    r = spec.dt_rank(c)
    N = 1
    L = R * Pn
    xl = x.reshape(c, L).t()                                     # L x C
    az = P.linear(f"{name}.in_proj", xl, c, 2 * D, bias=False)   # L x 2D
    a, z = az[:, :D], az[:, D:]
    a = a.t().reshape(D, R, Pn)
    u = silu(dw_polar(P, f"{name}.conv", a))                     # D x R x P
    ul = u.reshape(D, L).t()                                     # L x D
    xdbc = P.linear(f"{name}.x_proj", ul, D, r + 2 * N, bias=False)
    dr, B, Cc = xdbc[:, :r], xdbc[:, r:r + N], xdbc[:, r + N:]
    dt_w = P.get(f"{name}.dt_proj.weight", (D, r), std=1.0 / math.sqrt(r))
    if P.creating and f"{name}.dt_proj.bias" not in P.t:
        # Mamba's init: dt = exp(U(log 1e-3, log 1e-1)), bias = softplus^-1(dt).
        dt = torch.exp(P.rand(D) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
        P._new(f"{name}.dt_proj.bias", dt + torch.log(-torch.expm1(-dt)))
        P._new(f"{name}.A_log", torch.log(0.5 + 3.5 * P.rand(D, N)))
        P._new(f"{name}.D", 1.0 + 0.1 * P.randn(D))
    dt_b = P.get(f"{name}.dt_proj.bias", (D,))
    A_log = P.get(f"{name}.A_log", (D, N))
    Dskip = P.get(f"{name}.D", (D,))
    delta = softplus(dr @ dt_w.t() + dt_b)                       # L x D
    A = -torch.exp(A_log)[:, 0]                                  # D
    h = selective_scan(ul.t(), delta.t(), A, B[:, 0])            # D x L
    P.count(3 * D * L)                                           # decay, drive, update
    h = h.reshape(D, R, Pn)
    hf = 0
    for k in (1, 3, 5):
        hf = hf + dw_polar(P, f"{name}.fuse{k}", h, dilation=k, bias=False, std=1.0 / 3.0 / math.sqrt(3))
    y = Cc[:, 0][None, :] * hf.reshape(D, L) + Dskip[:, None] * ul.t()   # D x L
    P.count(2 * D * L)
    y = P.layer_norm(f"{name}.out_norm", y.t(), D) * silu(z)     # L x D
    out = P.linear(f"{name}.out_proj", y, D, c, bias=False)      # L x C
    return out.t().reshape(c, R, Pn)


def block(P, name, x):
    c, R, Pn = x.shape
    x = x + dw_polar(P, f"{name}.dw1", x, std=0.1)
    xn = P.layer_norm(f"{name}.ln1", x.reshape(c, -1).t(), c).t().reshape(c, R, Pn)
    x = x + ssm(P, f"{name}.ssm", xn)
    x = x + dw_polar(P, f"{name}.dw2", x, std=0.1)
    xl = P.layer_norm(f"{name}.ln2", x.reshape(c, -1).t(), c)
    m = gelu_tanh(P.linear(f"{name}.mlp.fc1", xl, c, 4 * c))
    m = P.linear(f"{name}.mlp.fc2", m, 4 * c, c)
    return x + m.t().reshape(c, R, Pn)


def stage(P, name, x, depth):
    for i in range(depth):
        x = block(P, f"{name}.{i}", x)
    return x


def forward(P, bp1):
    return stage(P, "psm1", bp1, spec.DEPTHS[0])
