"""Block 4: FLoSP on the stage-1 cylinder centres, fused with the Z collapse: per (r, p) the
8 heights x 16 channels (channel c * 8 + z) -> linear 1x1 (folded BN) -> 16."""
from . import spec
from .b03_flosp_cube import gather
from .ops import conv1x1_2d


def forward(P, feats, tables):
    g = gather(feats, tables["flosp_cyl_u"], tables["flosp_cyl_v"], tables["flosp_cyl_mask"])
    f, r, p, z = g.shape                       # 16 x R x P x Z
    g = g.permute(0, 3, 1, 2).reshape(f * z, r, p)   # channel c * Z + z
    return conv1x1_2d(P, "cyl.collapse", g, spec.C1)
