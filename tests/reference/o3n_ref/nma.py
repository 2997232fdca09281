"""Natural Modality Alignment (SPEC section 8), in f64: the closed form and the random walk."""
import torch

from . import spec


def _unit(x):
    return x / torch.linalg.vector_norm(x, dim=1, keepdim=True)


def affinity(T0, P0, lam=spec.NMA_LAMBDA):
    return lam * (_unit(T0) @ _unit(P0).t())


def spectral_radius(T0, P0, beta=spec.NMA_BETA, lam=spec.NMA_LAMBDA):
    S = affinity(T0, P0, lam)
    return float(torch.linalg.eigvalsh(beta * beta * (S @ S.t())).abs().max().detach())


def closed_form(T0, P0, beta=spec.NMA_BETA, lam=spec.NMA_LAMBDA):
    """T~ = (1 - beta) (I - beta^2 S S^T)^-1 (beta S P0 + T0); refuses when the walk diverges."""
    T0, P0 = _unit(T0.double()), _unit(P0.double())
    rho = spectral_radius(T0, P0, beta, lam)
    if not rho < 1.0:
        raise ValueError(f"NMA: spectral radius of beta^2 A is {rho:.4f} >= 1; the walk diverges")
    S = affinity(T0, P0, lam)
    A = S @ S.t()
    I = torch.eye(A.shape[0], dtype=torch.float64)
    return (1 - beta) * torch.linalg.solve(I - beta * beta * A, beta * S @ P0 + T0)


def iterate(T0, P0, beta=spec.NMA_BETA, lam=spec.NMA_LAMBDA, steps=200):
    """P^k = beta S^T T^{k-1} + (1 - beta) P0;  T^k = beta S P^k + (1 - beta) T0."""
    T0, P0 = _unit(T0.double()), _unit(P0.double())
    S = affinity(T0, P0, lam)
    T = T0
    for _ in range(steps):
        Pk = beta * S.t() @ T + (1 - beta) * P0
        T = beta * S @ Pk + (1 - beta) * T0
    return T


def cosines(T, P):
    """Row-wise cosine between T[i] and P[i] (a text and its own prototype)."""
    return (_unit(T) * _unit(P)).sum(dim=1)
