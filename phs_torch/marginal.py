r"""The exact negative log marginal likelihood from one Cholesky factorisation, with its closed-form gradient.

.. math::
    \ell(K_y) = \tfrac12 y^\top K_y^{-1} y + \tfrac12 \log|K_y|, \qquad
    \frac{\partial \ell}{\partial K_y} = \tfrac12 (K_y^{-1} - \alpha \alpha^\top), \quad \alpha = K_y^{-1} y .

gpytorch's ``ExactMarginalLogLikelihood`` (and plain autograd through ``torch.linalg.cholesky`` and the
triangular solves) differentiate the factorisation step by step; the closed form needs one
``cholesky_inverse`` instead, about half the time of an L-BFGS evaluation at a few thousand outputs.
Neither gpytorch nor linear_operator offers this fused form, so it is written here. It is
differentiable once (enough for L-BFGS and Adam); the Laplace approximation, which needs second
derivatives, uses gpytorch's likelihood. Batched, it is also the time-GP's per-component likelihood
(:mod:`phs_torch.derivatives.matern`), whose backward through the factorisation cost three times its
forward at 150 points.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor

__all__ = ["negative_log_marginal"]


class _NegativeLogMarginal(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, K: Tensor, y: Tensor, jitter: bool) -> Tensor:
        if jitter:
            L, failed = psd_safe_cholesky(K), None
        else:
            L, info = torch.linalg.cholesky_ex(K)
            failed = info != 0
        alpha = torch.cholesky_solve(y.unsqueeze(-1), L).squeeze(-1)
        ctx.save_for_backward(L, alpha)
        quadratic = y @ alpha if y.dim() == 1 else (y * alpha).sum(-1)
        value = 0.5 * quadratic + L.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        if failed is None:
            return value
        return torch.where(failed, torch.full_like(value, math.inf), torch.nan_to_num(value, nan=math.inf))

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, Tensor, None]:
        L, alpha = ctx.saved_tensors
        if L.dim() == 2:
            half = 0.5 * float(grad)
            dK = torch.cholesky_inverse(L).addr_(alpha, alpha, beta=half, alpha=-half)  # (one pass: no outer product)
        else:
            dK = torch.cholesky_inverse(L).sub_(alpha.unsqueeze(-1) * alpha.unsqueeze(-2)).mul_(0.5 * grad[..., None, None])
        return dK, grad.unsqueeze(-1) * alpha, None  # d/dy of 1/2 y^T K^{-1} y is K^{-1} y


def negative_log_marginal(K: Tensor, y: Tensor, *, jitter: bool = True) -> Tensor:
    """:math:`\\tfrac12 y^\\top K^{-1} y + \\tfrac12 \\log|K|` for dense SPD ``K (..., P, P)`` and ``y (..., P)``
    (without the :math:`\\tfrac P2 \\log 2\\pi`): ``(...)``, differentiable in K and y. ``jitter`` (default): a
    ``K`` that is not numerically PD gets gpytorch's diagonal jitter (``psd_safe_cholesky``, which raises when that
    fails too); without it such a ``K`` (of a batch) gets the value inf (an optimiser's line search then steps back)."""
    return _NegativeLogMarginal.apply(K, y, jitter)
