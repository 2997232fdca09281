"""Block 6: polar down (1x1 C->C R, depthwise 3x3 s2 R, 1x1 C->2C linear; folded BN), then
P-SMamba stage 2 (4 blocks, C = 32) on the 16 x 45 grid."""
from . import spec
from .b05_psm import stage
from .ops import conv1x1_2d, dw_polar_bn


def forward(P, x):
    c = x.shape[0]
    x = conv1x1_2d(P, "pdown.pw1", x, c, relu_out=True)
    x = dw_polar_bn(P, "pdown.dw", x, stride=2)
    x = conv1x1_2d(P, "pdown.pw2", x, 2 * c)
    return stage(P, "psm2", x, spec.DEPTHS[1])
