"""Block 2: the 2D decoder. Up x2 (bilinear, align_corners=True) of the deeper map, concat
[up; skip], two conv3x3 R; to 1/8 (32), 1/4 (24), 1/2 (16). Then linear 1x1 heads to F = 16."""
from . import spec
from .ops import conv1x1_2d, conv2d_erp, up2_bilinear
import torch


def forward(P, feats):
    e2, e4, e8, e16 = feats
    x = e16
    outs = {}
    for i, (skip, c, scale) in enumerate(
        [(e8, spec.ENC_WIDTHS[2], 8), (e4, spec.ENC_WIDTHS[1], 4), (e2, spec.ENC_WIDTHS[0], 2)]
    ):
        x = torch.cat([up2_bilinear(x), skip], dim=0)
        x = conv2d_erp(P, f"dec.{i}.0", x, c)
        x = conv2d_erp(P, f"dec.{i}.1", x, c)
        outs[scale] = x
    # Heads: linear (no BN), F = 16 at 1/2, 1/4, 1/8.
    return {s: conv1x1_2d(P, f"dec.head_{s}", outs[s], spec.F2D, bn=False) for s in (2, 4, 8)}
