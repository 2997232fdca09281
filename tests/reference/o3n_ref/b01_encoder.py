"""Block 1: the 2D encoder, 4 stages of [conv3x3 s2 R, conv3x3 R] (widths 16, 24, 32, 48)."""
from . import spec
from .ops import conv2d_erp


def forward(P, x):
    feats = []
    for i, c in enumerate(spec.ENC_WIDTHS):
        x = conv2d_erp(P, f"enc.{i}.0", x, c, stride=2)
        x = conv2d_erp(P, f"enc.{i}.1", x, c)
        feats.append(x)
    return feats        # 1/2, 1/4, 1/8, 1/16
