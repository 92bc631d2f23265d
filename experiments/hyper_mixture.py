"""A lever of the generalisation suite: bands that integrate over the hyperparameters (a Laplace mixture).

Type-II maximum likelihood fixes the kernel hyperparameters, the learned noise and the J/R entries at
their optimum. Their joint Laplace approximation, theta ~ N(theta_hat, H^-1) with H the Hessian of the
negative log marginal likelihood in all raw (unconstrained) parameters
(:func:`phs_torch.training.laplace.marginal_hessian`), is drawn G times; each draw conditions S / G pathwise samples of H, and
the bands are the quantiles of the mixture. Directions whose curvature is not positive (a noise at its
floor, an entry at its bound) get no spread. Used by ``generalisation.py --recipes identify-hypermix``;
measured there (docs/generalisation.md), it is not part of the library.
"""

from __future__ import annotations

import torch
from torch import Tensor

from phs_torch.models import ExactPHSModel
from phs_torch.sampling import HamiltonianSamples, sample_hamiltonians
from phs_torch.training.laplace import marginal_hessian

__all__ = ["hyperparameter_laplace", "mixture_samples"]


def hyperparameter_laplace(model: ExactPHSModel, rel_floor: float = 1e-8) -> tuple[list[torch.nn.Parameter], Tensor, Tensor]:
    """``(params, mean (k,), covariance (k, k))`` over every learnable raw parameter of the fitted model."""
    params = [p for p in model.parameters() if p.requires_grad and p.numel()]
    hess = marginal_hessian(model, params)
    model.eval()
    lam, V = torch.linalg.eigh(hess)
    keep = lam > rel_floor * lam.abs().max()
    inv = torch.where(keep, 1.0 / lam.clamp_min(1e-300), torch.zeros_like(lam))
    return params, torch.cat([p.detach().reshape(-1) for p in params]), (V * inv) @ V.T


def _assign(params: list[torch.nn.Parameter], theta: Tensor) -> None:
    offset = 0
    with torch.no_grad():
        for p in params:
            p.copy_(theta[offset : offset + p.numel()].reshape(p.shape))
            offset += p.numel()


def mixture_samples(model: ExactPHSModel, num_samples: int, groups: int = 8, seed: int = 0,
                    num_features: int = 2048) -> list[HamiltonianSamples]:
    """``groups`` sets of ``num_samples // groups`` posterior paths, each conditioned on one Laplace draw of
    all hyperparameters (point J/R within a set); the model is restored to its fitted values afterwards."""
    params, mean, cov = hyperparameter_laplace(model)
    lam, V = torch.linalg.eigh(0.5 * (cov + cov.T))
    root = V * lam.clamp_min(0).sqrt()
    gen = torch.Generator().manual_seed(seed)
    out = []
    try:
        for g in range(groups):
            _assign(params, mean + root @ torch.randn(mean.numel(), generator=gen, dtype=mean.dtype))
            model.train()
            model.eval()  # drops the cached posterior factors
            try:
                out.append(sample_hamiltonians(model, num_samples // groups, seed=seed * 1000 + g, num_features=num_features))
            except (ValueError, RuntimeError, torch.linalg.LinAlgError):  # a draw with a non-PD K_y: left out
                continue
    finally:
        _assign(params, mean)
        model.train()
        model.eval()
    return out
