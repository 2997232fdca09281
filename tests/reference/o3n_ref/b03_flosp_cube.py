"""Block 3: FLoSP on the cube centres at scale 2. For every voxel, the features at its pixel
(u div k, v div k) on each 2D scale k in (2, 4, 8) are summed; out-of-view voxels get zeros."""
import torch

from . import spec


def gather(feats, u, v, mask):
    """Sum over scales of feats[k][:, v // k, u // k] at every table entry; zeros off view.
    u, v, mask: integer arrays of one shape S. Returns F x S."""
    u = torch.as_tensor(u, dtype=torch.long)
    v = torch.as_tensor(v, dtype=torch.long)
    m = torch.as_tensor(mask, dtype=torch.bool)
    out = 0
    for k in spec.FEATURE_SCALES:
        f = feats[k]
        out = out + f[:, v // k, u // k]
    return out * m.to(out.dtype)


def forward(feats, tables):
    return gather(feats, tables["flosp_cube_u"], tables["flosp_cube_v"], tables["flosp_cube_mask"])
