"""Block 0: u8 RGB panorama (H x W x 3) -> normalised 3 x H x W."""
import numpy as np
import torch

from . import spec


def forward(image_u8, dtype=torch.float64):
    assert tuple(image_u8.shape) == (spec.H, spec.W, 3), image_u8.shape
    x = torch.as_tensor(np.array(image_u8, copy=True)).to(dtype).permute(2, 0, 1)
    mean = torch.tensor(spec.MEAN, dtype=dtype)[:, None, None]
    std = torch.tensor(spec.STD, dtype=dtype)[:, None, None]
    return (x - mean) / std
