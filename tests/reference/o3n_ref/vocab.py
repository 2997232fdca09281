"""A vocabulary: names, roles (base channel k or novel), text embeddings T0 and their
NMA-aligned form T~ (SPEC sections 7, 8)."""
from dataclasses import dataclass

import numpy as np
import torch

from . import nma, spec


@dataclass
class Vocab:
    names: list
    roles: list              # occupancy-head channel 1..3 for a base entry, 0 for novel
    text: torch.Tensor       # T0, Nc x 512 (rows L2-normalised)
    aligned: torch.Tensor    # T~, Nc x 512

    def base_entry(self, k):
        for i, r in enumerate(self.roles):
            if r == k:
                return i
        return None

    def novel_entries(self):
        return [i for i, r in enumerate(self.roles) if r == 0]

    @classmethod
    def compile(cls, names, text, prototypes):
        if not 1 <= len(names) <= spec.MAX_VOCAB:
            raise ValueError(f"vocabulary of {len(names)} entries; 1 to {spec.MAX_VOCAB} allowed")
        if len(set(names)) != len(names):
            raise ValueError("duplicate vocabulary names")
        roles = [spec.BASE_CHANNEL.get(n, 0) for n in names]
        text = torch.as_tensor(text, dtype=torch.float64)
        text = text / torch.linalg.vector_norm(text, dim=1, keepdim=True)
        aligned = nma.closed_form(text, torch.as_tensor(prototypes, dtype=torch.float64))
        return cls(list(names), roles, text, aligned)


def seeded_text(prototypes, seed, gap=0.55):
    """Stand-in text embeddings for the six QuadOcc names: each class's prototype plus a
    seeded random direction of norm `gap` (a modality gap: cos(text, prototype) ~ 0.87, as the
    paper's 0.874 for person), L2-normalised. Rows follow spec.QUADOCC[1:]."""
    g = np.random.default_rng(seed)
    P = np.asarray(prototypes, dtype=np.float64)
    n = g.standard_normal(P.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t = P / np.linalg.norm(P, axis=1, keepdims=True) + gap * n
    return t / np.linalg.norm(t, axis=1, keepdims=True)
