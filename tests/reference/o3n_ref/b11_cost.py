"""Block 11: cost C(i, l) = cos(V_i, T~_l) for every vocabulary entry l, computed the long way
(explicit 512-d V) with PyTorch 2.x's cosine_similarity rule: divide by
max(|V|, 1e-8) * max(|T~|, 1e-8)."""
import torch


def forward(V, T):
    c = V.shape[0]
    spatial = V.shape[1:]
    v = V.reshape(c, -1)                                   # 512 x S
    dots = T @ v                                           # Nc x S
    nv = torch.linalg.vector_norm(v, dim=0).clamp_min(1e-8)
    nt = torch.linalg.vector_norm(T, dim=1).clamp_min(1e-8)
    return (dots / (nt[:, None] * nv[None, :])).reshape((T.shape[0],) + tuple(spatial))
