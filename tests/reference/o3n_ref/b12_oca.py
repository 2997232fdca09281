"""Block 12: Occupancy Cost Aggregation, d_o = 8 (SPEC section 6).
1. embed: Conv3d(1 -> d_o, k3) R on each class slice (shared).
2. spatial: x = R(1x1([x ; gs]) -> d_o), gs = R(1x1(V3D -> 8)); then ASPP-dw(d_o, [1,2,3]).
3. class aggregation per voxel over the Nc tokens: linear attention, one head.
4. head: Conv3d(d_o -> 1, k3) per class + C(:, l); p = softmax over classes."""
import torch

from . import spec
from .ops import aspp_dw, conv3d, conv1x1_3d, elu1, relu

GUIDE = 8


def guidance(P, T):
    """gt_l = R(Linear(512 -> 8)(T~_l)): Nc x 8 (precomputed in the vocabulary blob)."""
    return relu(P.linear("oca.guidance", T, spec.EMB, GUIDE, relu_after=True))


def forward(P, cost, v3d, T):
    nc = cost.shape[0]
    spatial = cost.shape[1:]
    d = spec.D_O
    gs = conv1x1_3d(P, "oca.gs", v3d, GUIDE, relu_out=True)
    xs = []
    for l in range(nc):
        x = conv3d(P, "oca.embed", cost[l:l + 1], d, relu_out=True)
        x = conv1x1_3d(P, "oca.fuse", torch.cat([x, gs]), d, relu_out=True)
        xs.append(aspp_dw(P, "oca.aspp", x))
    x = torch.stack(xs)                                   # Nc x d x X x Y x Z
    x = x.reshape(nc, d, -1).permute(2, 0, 1)              # S x Nc x d (tokens per voxel)
    gt = guidance(P, T)[None].expand(x.shape[0], nc, GUIDE)
    xn = P.layer_norm("oca.ln1", x, d)
    qk_in = torch.cat([xn, gt], dim=-1)
    q = elu1(P.linear("oca.q", qk_in, d + GUIDE, d))
    k = elu1(P.linear("oca.k", qk_in, d + GUIDE, d))
    v = P.linear("oca.v", xn, d, d)
    S = torch.einsum("sma,smb->sab", k, v)                  # sum_m phi(k_m) v_m^T
    z = k.sum(dim=1)                                       # S x d
    o = torch.einsum("sla,sab->slb", q, S) / (torch.einsum("sla,sa->sl", q, z)[..., None] + 1e-6)
    x = x + o
    P.count(x.shape[0] * (3 * nc * d * d + nc * d))              # S, phi(q) S, phi(q) z
    m = relu(P.linear("oca.mlp.fc1", P.layer_norm("oca.ln2", x, d), d, 2 * d, relu_after=True))
    x = x + P.linear("oca.mlp.fc2", m, 2 * d, d)
    x = x.permute(1, 2, 0).reshape((nc, d) + tuple(spatial))
    logits = torch.stack([conv3d(P, "oca.head", x[l], 1, bn=False)[0] for l in range(nc)])
    return torch.softmax(logits + cost, dim=0)
