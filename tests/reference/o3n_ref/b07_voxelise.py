"""Block 7: voxelise a polar stage for the cube UNet: linear 1x1 to F_l * Z_l (channel
c * Z_l + z, folded BN), resampled nearest to the level's cube centres through the
polar-to-cube table (SPEC section 5); centres with r >= 12.8 m get zeros."""
import torch

from .ops import conv1x1_2d


def forward(P, name, x, f_l, z_l, cell, slot):
    y = conv1x1_2d(P, name, x, f_l * z_l)              # (F_l * Z_l) x R x P
    y = y.reshape(f_l, z_l, -1)                         # F_l x Z_l x (R * P)
    cell = torch.as_tensor(cell, dtype=torch.long)
    slot = torch.as_tensor(slot, dtype=torch.long)
    valid = cell >= 0
    out = y[:, slot.clamp_min(0), cell.clamp_min(0)]     # F_l x X x Y x Z
    return out * valid.to(out.dtype)
