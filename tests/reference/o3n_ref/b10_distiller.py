"""Block 10: the distiller on V3D: 1x1 16->32 R, 32->32 R, 32->32 R (folded BN), then a
linear 32->512. The 512-d embedding V is never stored by the core (SPEC section 6); the
reference computes it explicitly, so the folded cosine of the core is checked against it."""
from . import spec
from .ops import conv1x1_3d


def hidden(P, v3d):
    h = v3d
    for i in range(3):
        h = conv1x1_3d(P, f"dist.{i}", h, spec.DIST_HIDDEN, relu_out=True)
    return h                                          # 32 x X x Y x Z


def embed(P, h):
    return conv1x1_3d(P, "dist.3", h, spec.EMB, bn=False)   # 512 x X x Y x Z
