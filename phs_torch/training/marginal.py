r"""The exact negative log marginal likelihood from one Cholesky factorisation, with its closed-form gradient.

.. math::
    \ell(K_y) = \tfrac12 y^\top K_y^{-1} y + \tfrac12 \log|K_y|, \qquad
    \frac{\partial \ell}{\partial K_y} = \tfrac12 (K_y^{-1} - \alpha \alpha^\top), \quad \alpha = K_y^{-1} y .

gpytorch's ``ExactMarginalLogLikelihood`` (and plain autograd through ``torch.linalg.cholesky`` and the
triangular solves) differentiate the factorisation step by step; the closed form needs one
``cholesky_inverse`` instead, about half the time of an L-BFGS evaluation at a few thousand outputs.
Neither gpytorch nor linear_operator offers this fused form, so it is written here. It is
differentiable once (enough for L-BFGS and Adam); the Laplace approximation, which needs second
derivatives, uses gpytorch's likelihood.
"""

from __future__ import annotations

from typing import Any

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor

__all__ = ["negative_log_marginal"]


class _NegativeLogMarginal(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, K: Tensor, y: Tensor) -> Tensor:
        L = psd_safe_cholesky(K)
        alpha = torch.cholesky_solve(y.unsqueeze(-1), L).squeeze(-1)
        ctx.save_for_backward(L, alpha)
        return 0.5 * (y @ alpha) + L.diagonal().log().sum()

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, Tensor]:
        L, alpha = ctx.saved_tensors
        half = 0.5 * float(grad)
        dK = torch.cholesky_inverse(L).addr_(alpha, alpha, beta=half, alpha=-half)  # (one pass: no outer product)
        return dK, grad * alpha  # d/dy of 1/2 y^T K^{-1} y is K^{-1} y


def negative_log_marginal(K: Tensor, y: Tensor) -> Tensor:
    """:math:`\\tfrac12 y^\\top K^{-1} y + \\tfrac12 \\log|K|` for a dense SPD ``K (P, P)`` and ``y (P,)``
    (without the :math:`\\tfrac P2 \\log 2\\pi`), differentiable in K and y."""
    return _NegativeLogMarginal.apply(K, y)
