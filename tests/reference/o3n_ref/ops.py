"""Operators shared by several blocks: the padding rules of SPEC section 3, activations, and
the 2D / polar / 3D conv wrappers that create their parameters through `Params`.

Tensors are unbatched and channel-first: 2D `C x H x W`, polar `C x R x P`, 3D `C x X x Y x Z`.
"""
import math

import torch
import torch.nn.functional as F


def relu(x):
    return torch.relu(x)


def silu(x):
    return x * torch.sigmoid(x)


def gelu_tanh(x):
    return F.gelu(x, approximate="tanh")


def softplus(x):
    # PyTorch's default: beta 1, threshold 20 (x itself above it).
    return F.softplus(x)


def elu1(x):
    return F.elu(x) + 1.0


# ---- 2D, equirectangular: circular along W, zeros along H ----

def pad_erp(x, p=1):
    x = torch.cat([x[..., -p:], x, x[..., :p]], dim=-1)
    return F.pad(x, (0, 0, p, p))


def conv2d_erp(P, name, x, cout, stride=1, relu_out=True):
    """3x3 conv, padding 1 circular along W and zero along H, folded BN."""
    cin = x.shape[0]

    def fn(x, w, b):
        return F.conv2d(pad_erp(x)[None], w, b, stride=stride)[0]

    y = P.conv(name, x, fn, (cout, cin, 3, 3), fan_in=cin * 9, relu_after=relu_out)
    return relu(y) if relu_out else y


def conv1x1_2d(P, name, x, cout, bn=True, relu_out=False):
    cin = x.shape[0]

    def fn(x, w, b):
        return F.conv2d(x[None], w, b)[0]

    y = P.conv(name, x, fn, (cout, cin, 1, 1), fan_in=cin, bn=bn, relu_after=relu_out)
    return relu(y) if relu_out else y


def up2_bilinear(x):
    """x2 bilinear upsample with align_corners=True (ignores the panorama wrap)."""
    return F.interpolate(x[None], scale_factor=2, mode="bilinear", align_corners=True)[0]


# ---- polar grids: every tap maps r -> clamp(r, 0, R-1), p -> p mod P ----

def pad_polar(x, d):
    """Explicit polar padding by d on both sides of R (clamp) and P (wrap)."""
    c, r, p = x.shape
    ri = torch.clamp(torch.arange(-d, r + d), 0, r - 1)
    pi = torch.remainder(torch.arange(-d, p + d), p)
    return x[:, ri][:, :, pi]


def dw_polar(P, name, x, stride=1, dilation=1, bias=True, std=None):
    """Depthwise 3x3 conv on the polar grid (no BN)."""
    c = x.shape[0]
    w = P.get(name + ".weight", (c, 1, 3, 3), std=std if std is not None else 1.0 / 3.0)
    b = P.get(name + ".bias", (c,), init="bias") if bias else None
    xp = pad_polar(x, dilation)
    y = F.conv2d(xp[None], w, b, stride=stride, dilation=dilation, groups=c)[0]
    P.count(y.numel() * 9)
    return y


def dw_polar_bn(P, name, x, stride=1, relu_out=True):
    """Depthwise 3x3 conv on the polar grid with folded BN."""
    c = x.shape[0]

    def fn(x, w, b):
        return F.conv2d(pad_polar(x, 1)[None], w, b, stride=stride, groups=c)[0]

    y = P.conv(name, x, fn, (c, 1, 3, 3), fan_in=9, relu_after=relu_out)
    return relu(y) if relu_out else y


# ---- 3D, zero padding ----

def conv3d(P, name, x, cout, k=(3, 3, 3), stride=(1, 1, 1), dilation=(1, 1, 1), groups=1,
           bn=True, relu_out=False):
    cin = x.shape[0]
    pad = tuple(dl * (kk - 1) // 2 for kk, dl in zip(k, dilation))

    def fn(x, w, b):
        return F.conv3d(x[None], w, b, stride=stride, padding=pad, dilation=dilation,
                        groups=groups)[0]

    fan_in = (cin // groups) * math.prod(k)
    y = P.conv(name, x, fn, (cout, cin // groups) + tuple(k), fan_in=fan_in, bn=bn,
               relu_after=relu_out)
    return relu(y) if relu_out else y


def conv1x1_3d(P, name, x, cout, bn=True, relu_out=False):
    return conv3d(P, name, x, cout, k=(1, 1, 1), bn=bn, relu_out=relu_out)


def up3d(P, name, x, cout, bn=True, relu_out=True):
    """ConvTranspose3d(k3, s2, p1, op1): every axis doubles. Weight Cin x Cout x 3 x 3 x 3."""
    cin = x.shape[0]

    def fn(x, w, b):
        return F.conv_transpose3d(x[None], w, b, stride=2, padding=1, output_padding=1)[0]

    y = P.conv(name, x, fn, (cin, cout, 3, 3, 3), fan_in=cin * 27 / 8, out_axis=1, bn=bn,
               relu_after=relu_out)
    return relu(y) if relu_out else y


def aspp_dw(P, name, x, dilations=(1, 2, 3)):
    """ASPP-dw(c, ds): y = sum_d pw2_d(dw2_d(R(pw1_d(dw1_d(x))))); out = R(x + y)."""
    c = x.shape[0]
    y = 0
    for d in dilations:
        dd = (d, d, d)
        t = conv3d(P, f"{name}.{d}.dw1", x, c, dilation=dd, groups=c, bn=False)
        t = conv1x1_3d(P, f"{name}.{d}.pw1", t, c, relu_out=True)
        t = conv3d(P, f"{name}.{d}.dw2", t, c, dilation=dd, groups=c, bn=False)
        t = conv1x1_3d(P, f"{name}.{d}.pw2", t, c)
        y = y + t
    return relu(x + y)


def channels_last(x):
    """C x ... -> N x C (positions in flat order)."""
    return x.reshape(x.shape[0], -1).t()


def channels_first(x, spatial):
    """N x C -> C x spatial."""
    return x.t().reshape((x.shape[1],) + tuple(spatial))
