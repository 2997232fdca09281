"""Block 8: the cube UNet (MonoScene's, F = 16) with the PsM fusion at l2 and l3."""
from .ops import conv3d, conv1x1_3d, relu, up3d
import torch.nn.functional as F


def conv_axis(P, name, x, axis, d=1, stride=1):
    k, s, dl = [1, 1, 1], [1, 1, 1], [1, 1, 1]
    k[axis], s[axis], dl[axis] = 3, stride, d
    c = x.shape[0]
    return conv3d(P, name, x, c, k=tuple(k), stride=tuple(s), dilation=tuple(dl))


def bottleneck(P, name, x, d):
    """Bottleneck3D(c, d), stride 1 (MonoScene's DDR block)."""
    c = x.shape[0]
    o1 = conv1x1_3d(P, f"{name}.conv1", x, c // 4, relu_out=True)
    o2 = conv_axis(P, f"{name}.conv_z", o1, 2, d)
    o3 = conv_axis(P, f"{name}.conv_y", relu(o2), 1, d) + o2
    o4 = conv_axis(P, f"{name}.conv_x", relu(o3), 0, d) + o2 + o3
    return relu(conv1x1_3d(P, f"{name}.conv5", relu(o4), c) + x)


def pool_1x1(P, name, x, kernel, cout):
    """AvgPool(kernel = stride) then a linear 1x1 (folded BN)."""
    return conv1x1_3d(P, name, F.avg_pool3d(x[None], kernel)[0], cout)


def down(P, name, x):
    """Down(c -> 2c): Bottleneck3D with each axis conv strided along its own axis."""
    c = x.shape[0]
    q = c // 4
    o1 = conv1x1_3d(P, f"{name}.conv1", x, q, relu_out=True)
    o2 = conv_axis(P, f"{name}.conv_z", o1, 2, stride=2)
    s2 = pool_1x1(P, f"{name}.sc2", o2, (1, 2, 1), q)
    o3 = conv_axis(P, f"{name}.conv_y", relu(o2), 1, stride=2) + s2
    s3 = pool_1x1(P, f"{name}.sc3", s2, (2, 1, 1), q)
    s4 = pool_1x1(P, f"{name}.sc4", o3, (2, 1, 1), q)
    o4 = conv_axis(P, f"{name}.conv_x", relu(o3), 0, stride=2) + s3 + s4
    res = pool_1x1(P, f"{name}.sc_res", x, (2, 2, 2), 2 * c)
    return relu(conv1x1_3d(P, f"{name}.conv5", relu(o4), 2 * c) + res)


def process(P, name, x):
    for i, d in enumerate((1, 2, 3)):
        x = bottleneck(P, f"{name}.{i}", x, d)
    return x


def forward(P, vc1, phi2, phi3):
    l2 = down(P, "unet.d1", process(P, "unet.p1", vc1)) + phi2
    l3 = down(P, "unet.d2", process(P, "unet.p2", l2)) + phi3
    up2 = up3d(P, "unet.up2", l3, l2.shape[0]) + l2
    return up3d(P, "unet.up1", up2, vc1.shape[0]) + vc1
