r"""Closed-form derivatives of the radial base kernels of H: squared exponential and Matern-5/2.

For :math:`k = s_f^2\, \varphi(\rho)`, :math:`\rho^2 = (x - x')^\top \Lambda^{-1} (x - x')` and
:math:`v = \Lambda^{-1}(x - x')`:

.. math::
    \frac{\partial k}{\partial x'} = c_1\, v, \qquad
    \frac{\partial^2 k}{\partial x\, \partial x'^\top} = c_1\, \Lambda^{-1} - c_2\, v v^\top, \qquad
    c_1 = -s_f^2\, \varphi'(\rho) / \rho, \quad c_2 = -c_1'(\rho) / \rho,

(:func:`radial_coefficients`; both are smooth in :math:`\rho^2` or bounded at :math:`\rho = 0`):

* SE, :math:`\varphi = e^{-\rho^2/2}`: :math:`c_1 = c_2 = k`;
* Matern-5/2, :math:`u = \sqrt5 \rho`, :math:`\varphi = (1 + u + u^2/3) e^{-u}`:
  :math:`c_1 = \tfrac53 s_f^2 (1 + u) e^{-u}`, :math:`c_2 = \tfrac{25}{3} s_f^2 e^{-u}`.

(Rasmussen & Williams 2006, Sec. 4.2; a Matern-nu GP is twice mean-square differentiable for nu > 2, so
grad H exists for nu = 5/2 but not for gpytorch's other choices, 1/2 and 3/2.) With constant A the PHS blocks are assembled
as matrix products (:func:`constant_blocks`), so that the reductions of the backward pass are BLAS calls; the
point-major matrix of the training covariance is assembled from per-component planes over the point pairs
(:func:`constant_matrix`), whose elementwise passes run over long contiguous rows in both directions.
gpytorch's Matern kernel has no derivative at coincident points (its distance is a square root), which is
why these coefficients are written out here.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from gpytorch.kernels import Kernel, MaternKernel, RBFKernel, ScaleKernel
from torch import Tensor

__all__ = ["RadialKind", "constant_blocks", "constant_matrix", "radial_coefficients", "radial_hyperparameters", "radial_kind",
           "radial_terms", "to_point_major", "unwrap_scale"]

RadialKind = Literal["se", "matern52"]


def unwrap_scale(kernel: Kernel) -> tuple[ScaleKernel | None, Kernel]:
    """``(the ScaleKernel or None, the kernel inside it)``: the one lookup of a base kernel's signal
    variance and its lengthscale-carrying kernel."""
    if isinstance(kernel, ScaleKernel):
        return kernel, kernel.base_kernel
    return None, kernel


def radial_kind(kernel: Kernel) -> RadialKind | None:
    """``"se"`` for ``RBFKernel``, ``"matern52"`` for ``MaternKernel(nu=2.5)`` (each optionally inside a
    ``ScaleKernel``, without ``active_dims``), else None."""
    _, k = unwrap_scale(kernel)
    if k.active_dims is not None:
        return None
    if type(k) is RBFKernel:
        return "se"
    if type(k) is MaternKernel and float(k.nu) == 2.5:
        return "matern52"
    return None


def radial_hyperparameters(kernel: Kernel, n: int) -> tuple[RadialKind, Tensor, Tensor] | None:
    """``(kind, outputscale (*batch), inverse squared lengthscales (*batch, n))`` of a radial base kernel
    with a closed form here (:func:`radial_kind`), else None."""
    kind = radial_kind(kernel)
    if kind is None:
        return None
    scale_kernel, k = unwrap_scale(kernel)
    inv_lam = k.lengthscale.squeeze(-2).pow(-2)  # (*batch, n)  (a single lengthscale broadcasts)
    inv_lam = inv_lam.expand(*inv_lam.shape[:-1], n)
    if scale_kernel is None:
        return kind, torch.ones(k.batch_shape, dtype=inv_lam.dtype, device=inv_lam.device), inv_lam
    return kind, scale_kernel.outputscale, inv_lam


def radial_coefficients(kind: RadialKind, rho2: Tensor, scale: Tensor) -> tuple[Tensor, Tensor]:
    r"""``(c1, c2)`` (module doc) at squared scaled distances ``rho2``, times ``scale`` (broadcastable to
    ``rho2``). For the SE kernel both are k, one tensor. (k itself comes from the gpytorch kernel.)"""
    if kind == "se":
        k = scale * torch.exp(-0.5 * rho2)
        return k, k
    rho2 = rho2.clamp_min(0)
    # the clamp's zero gradient at rho = 0 is the right one: every term that differentiates rho there
    # multiplies v = 0 (sqrt's own derivative would be inf * 0)
    rho = torch.where(rho2 > 0, rho2, torch.ones_like(rho2)).sqrt() * (rho2 > 0)
    if kind == "matern52":
        u = math.sqrt(5.0) * rho
        e = scale * torch.exp(-u)
        return e * (5.0 / 3.0) * (1 + u), e * (25.0 / 3.0)
    raise ValueError(f"unknown radial kernel kind {kind!r}")


def radial_terms(x1: Tensor, x2: Tensor, diag: bool, kind: RadialKind, scale: Tensor,
                 inv_lam: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """c1, c2 ``(..., N1, N2)`` and v = Lambda^{-1}(x1 - x2) ``(..., N1, N2, n)`` (``(..., N)``,
    ``(..., N, n)`` with ``diag``)."""
    lam = inv_lam.unsqueeze(-2)  # (*batch, 1, n)
    if diag:
        diff = x1 - x2  # (..., N, n)
        s = scale.unsqueeze(-1)
    else:
        diff = x1.unsqueeze(-2) - x2.unsqueeze(-3)  # (..., N1, N2, n)
        lam = lam.unsqueeze(-2)
        s = scale[..., None, None]
    c1, c2 = radial_coefficients(kind, (diff.pow(2) * lam).sum(-1), s)
    return c1, c2, diff * lam


def constant_blocks(D2: Tensor, DD: Tensor, pair_shape: torch.Size, kind: RadialKind, scale: Tensor, inv_lam: Tensor,
                    A1: Tensor | None, A2: Tensor | None) -> Tensor:
    r"""Blocks for constant A as matrix products (fast in both directions):
    :math:`c_1 M_1 A_2^\top - c_2 \sum_{pq} D_p D_q (M_1 \otimes M_2)_{ij,pq}` with :math:`M = A \Lambda^{-1}`.

    Args:
        D2, DD: the pair geometry ``(..., P, n)`` (squared differences) and ``(..., P, n n)``
            (their outer products) of P point pairs with shape ``pair_shape``.
        A1, A2: ``(*batch, n, n)`` interconnections on the left and right, or None for the identity.

    Returns:
        ``(..., *pair_shape, n, n)`` blocks.
    """
    n = inv_lam.shape[-1]
    c1, c2 = radial_coefficients(kind, (D2 @ inv_lam.unsqueeze(-1)).squeeze(-1), scale.unsqueeze(-1))  # (..., P)
    eye = torch.eye(n, dtype=inv_lam.dtype, device=inv_lam.device)
    B1 = eye if A1 is None else A1
    B2 = eye if A2 is None else A2
    M1 = B1 * inv_lam.unsqueeze(-2)  # A Lambda^{-1}: (*batch, n, n)
    M2 = B2 * inv_lam.unsqueeze(-2)
    P = (M1 @ B2.transpose(-1, -2)).reshape(*M1.shape[:-2], 1, n * n)
    kron = (M1[..., :, None, :, None] * M2[..., None, :, None, :]).reshape(*M1.shape[:-2], n * n, n * n)
    quad = DD @ kron.transpose(-1, -2)
    if kind == "se":  # one coefficient
        blocks = c1.unsqueeze(-1) * (P - quad)
    else:
        blocks = c1.unsqueeze(-1) * P - c2.unsqueeze(-1) * quad
    return blocks.reshape(*blocks.shape[:-2], *pair_shape, n, n)


def constant_matrix(D: Tensor, D2: Tensor, pair_shape: torch.Size, kind: RadialKind, scale: Tensor, inv_lam: Tensor,
                    A1: Tensor | None, A2: Tensor | None) -> Tensor:
    r"""The point-major matrix ``to_point_major(constant_blocks(...))`` (equal to rounding), assembled per pair of
    components :math:`(i, j)` over all point pairs :math:`(a, b)`:

    .. math::
        K_{(a i), (b j)} = c_1^{ab} (M_1 A_2^\top)_{ij} - c_2^{ab}\, (M_1 d_{ab})_i\, (M_2 d_{ab})_j, \qquad
        M = A \Lambda^{-1},\ d_{ab} = x_a - x_b,

    so every elementwise pass (and its backward) runs over rows of :math:`N_1 N_2` pairs and one copy makes the
    point-major layout (no per-pair ``(n^2, n^2)`` products).

    Args:
        D, D2: the pair differences :math:`x_a - x_b` component-major, ``(..., n, P)`` over the P pairs of
            ``pair_shape`` ``(N1, N2)``, and their squares.
        A1, A2: ``(*batch, n, n)`` interconnections on the left and right, or None for the identity.

    Returns:
        ``(..., N1 n, N2 n)``.
    """
    n = inv_lam.shape[-1]
    N1, N2 = pair_shape
    c1, c2 = radial_coefficients(kind, (inv_lam.unsqueeze(-2) @ D2).squeeze(-2), scale.unsqueeze(-1))  # (..., P)
    eye = torch.eye(n, dtype=inv_lam.dtype, device=inv_lam.device)
    B1 = eye if A1 is None else A1
    B2 = eye if A2 is None else A2
    M1 = B1 * inv_lam.unsqueeze(-2)  # A Lambda^{-1}: (*batch, n, n)
    P = (M1 @ B2.transpose(-1, -2)).unsqueeze(-1)  # (*batch, n, n, 1)
    v1 = M1 @ D  # (M1 d)_i: (..., n, P)
    v2 = v1 if B2 is B1 else (B2 * inv_lam.unsqueeze(-2)) @ D
    quad = v1.unsqueeze(-2) * v2.unsqueeze(-3)  # (..., n, n, P)
    e1 = c1[..., None, None, :]
    if kind == "se":  # one coefficient
        K = e1 * (P - quad)
    else:
        K = e1 * P - c2[..., None, None, :] * quad
    K = K.reshape(*K.shape[:-3], n, n, N1, N2).movedim(-2, -4)  # (..., N1, n, n, N2) -> point-major below
    return K.transpose(-2, -1).reshape(*K.shape[:-4], N1 * n, N2 * n)


def to_point_major(blocks: Tensor) -> Tensor:
    """(..., N1, N2, n, n) -> (..., N1 n, N2 n) with row index point * n + component."""
    *batch, N1, N2, n1, n2 = blocks.shape
    return blocks.transpose(-3, -2).reshape(*batch, N1 * n1, N2 * n2)
