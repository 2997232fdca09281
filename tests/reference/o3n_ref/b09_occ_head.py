"""Block 9: occupancy head: conv3x3x3 16->16 R, ASPP-dw(16, [1,2,3]), ConvTranspose3d(16->8,
k3, s2, p1, op1) R, linear 1x1 8->5: logits 5 x 64 x 64 x 8."""
from . import spec
from .ops import aspp_dw, conv3d, conv1x1_3d, up3d


def forward(P, v3d):
    c = v3d.shape[0]
    x = conv3d(P, "head.conv", v3d, c, relu_out=True)
    x = aspp_dw(P, "head.aspp", x)
    x = up3d(P, "head.up", x, 8)
    return conv1x1_3d(P, "head.cls", x, spec.OCC_CLASSES, bn=False)
