r"""Closed-form GP-PHS covariance for a state-dependent interconnection :math:`A(x) = J(x) - R(x)`.

For a radial base kernel (:mod:`.closed_form`: SE, Matern-5/2), with
:math:`r_{ab} = \Lambda^{-1}(x_a - x_b)` and the coefficients :math:`c_1, c_2` of its mixed Hessian
(both equal to k for the SE), the block of points a, b is

.. math::
    K_{ab} = c_{1,ab}\, A_a \Lambda^{-1} A_b^\top - c_{2,ab}\, (A_a r_{ab})(A_b r_{ab})^\top,
    \qquad A_a = A(x_a),\ A_b = A(x'_b).

Writing :math:`V = A \Lambda^{-1}` (columns of A scaled) and :math:`u_a = V_a x_a`, :math:`w_b = V_b x'_b`,
both vectors of the rank-one term are affine in the *other* point:

.. math::
    A_a r_{ab} = u_a - V_a x'_b, \qquad A_b r_{ab} = V_b x_a - w_b .

So the whole point-major matrix (row ``a n + i``, column ``b n + j``) is a few GEMMs and one
broadcast elementwise expression (:func:`state_dependent_matrix`), with no per-pair
``(n, n)`` matmuls, whose backward pass is again GEMMs and reductions:

* :math:`P = \mathrm{flat}(V_1)\,\mathrm{flat}(A_2)^\top`: ``(N1 n, n) @ (n, N2 n)``, :math:`P_{ai,bj} = (A_a\Lambda^{-1}A_b^\top)_{ij}`;
* :math:`E_1 = u_1 1^\top - \mathrm{flat}(V_1)\, X_2^\top`: ``(N1 n, N2)``, :math:`E_1[ai, b] = (A_a r_{ab})_i`;
* :math:`E_2 = X_1\, \mathrm{flat}(V_2)^\top - 1 w^\top`: ``(N1, N2 n)``, :math:`E_2[a, bj] = (A_b r_{ab})_j`;
* :math:`K[ai, bj] = c_{1,ab} P[ai, bj] - c_{2,ab} E_1[ai, b]\,E_2[a, bj]`.

:math:`c_{1,ab}, c_{2,ab}` come from the exact squared differences (not :math:`|x|^2 + |x'|^2 - 2 x^\top x'`),
so nearby points lose no accuracy there. The affine form of :math:`E_1, E_2` cancels terms of size
:math:`|V||x|`: the absolute error is a few ulps of :math:`|A \Lambda^{-1}|\,|x|` (states of
moderate scale, as the models standardise them).

:func:`state_dependent_blocks` is the earlier per-pair form, ``(N1, N2, n, n)`` blocks by
broadcast products; it stays for the ``diag`` mode (N pairs, where it is cheap) and as a reference.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .closed_form import RadialKind, radial_coefficients, radial_terms

__all__ = ["state_dependent_blocks", "state_dependent_matrix"]


def _identity(x: Tensor, n: int) -> Tensor:
    eye = torch.eye(n, dtype=x.dtype, device=x.device)
    return eye.expand(*x.shape[:-1], n, n)


def state_dependent_matrix(x1: Tensor, x2: Tensor, D2: Tensor, kind: RadialKind, scale: Tensor, inv_lam: Tensor,
                           A1: Tensor | None, A2: Tensor | None) -> Tensor:
    r"""Point-major GP-PHS covariance :math:`A(x_1)\,\partial^2 k\,A(x_2)^\top` as GEMMs.

    Args:
        x1, x2: states ``(..., N1, n)``, ``(..., N2, n)``.
        D2: squared differences ``(..., N1 N2, n)`` of all pairs (pair ``a N2 + b``).
        kind: the radial base kernel (:data:`~phs_torch.kernels.closed_form.RadialKind`).
        scale: outputscale :math:`s_f^2` ``(*batch)``; inv_lam: :math:`\Lambda^{-1}` diagonal ``(*batch, n)``.
        A1, A2: per-point interconnections ``(..., N1, n, n)``, ``(..., N2, n, n)``, or None for the
            identity (e.g. cov(grad H, f)).

    Returns:
        ``(..., N1 n, N2 n)``, row ``a n + i`` = component i of point a (broadcast over all batch axes).
    """
    N1, n = x1.shape[-2:]
    N2 = x2.shape[-2]
    A1 = _identity(x1, n) if A1 is None else A1
    A2 = _identity(x2, n) if A2 is None else A2
    lam = inv_lam[..., None, None, :]  # (*batch, 1, 1, n): scales the columns of A
    V1 = A1 * lam  # (..., N1, n, n)
    V2 = V1 if (A2 is A1 and x2 is x1) else A2 * lam
    V1f = V1.reshape(*V1.shape[:-3], N1 * n, n)
    V2f = V2.reshape(*V2.shape[:-3], N2 * n, n)
    A2f = A2.reshape(*A2.shape[:-3], N2 * n, n)
    u1 = (V1 * x1.unsqueeze(-2)).sum(-1).reshape(*V1.shape[:-3], N1 * n, 1)  # V_a x_a
    w2 = (V2 * x2.unsqueeze(-2)).sum(-1).reshape(*V2.shape[:-3], 1, N2 * n)  # V_b x_b
    P = V1f @ A2f.transpose(-1, -2)  # (..., N1 n, N2 n)
    E1 = u1 - V1f @ x2.transpose(-1, -2)  # (..., N1 n, N2)
    E2 = x1 @ V2f.transpose(-1, -2) - w2  # (..., N1, N2 n)
    c1, c2 = radial_coefficients(kind, (D2 @ inv_lam.unsqueeze(-1)).squeeze(-1), scale.unsqueeze(-1))  # (..., N1 N2)
    c1, c2 = (c.reshape(*c.shape[:-1], N1, 1, N2, 1) for c in (c1, c2))
    P4 = P.unflatten(-1, (N2, n)).unflatten(-3, (N1, n))
    EE = E1.unflatten(-2, (N1, n)).unsqueeze(-1) * E2.unflatten(-1, (N2, n)).unsqueeze(-3)
    K = c1 * (P4 - EE) if kind == "se" else c1 * P4 - c2 * EE  # (..., N1, n, N2, n)
    return K.reshape(*K.shape[:-4], N1 * n, N2 * n)


def state_dependent_blocks(x1: Tensor, x2: Tensor, diag: bool, kind: RadialKind, scale: Tensor, inv_lam: Tensor,
                           A1: Tensor | None, A2: Tensor | None) -> Tensor:
    r"""Per-pair blocks :math:`c_1 A_1\Lambda^{-1}A_2^\top - c_2 (A_1 r)(A_2 r)^\top`.

    Args:
        A1, A2: ``(..., N1, n, n)``, ``(..., N2, n, n)`` (``(..., N, n, n)`` with ``diag``), or None (identity).

    Returns:
        ``(..., N1, N2, n, n)``, or ``(..., N, n, n)`` with ``diag`` (pairs (x1_b, x2_b)).
    """
    if not diag:
        A1 = None if A1 is None else A1.unsqueeze(-3)  # (..., N1, 1, n, n)
        A2 = None if A2 is None else A2.unsqueeze(-4)  # (..., 1, N2, n, n)

    def apply(A: Tensor | None, v: Tensor) -> Tensor:  # A v for v (..., n), without tiny batched matmuls
        return v if A is None else (A * v.unsqueeze(-2)).sum(-1)

    c1, c2, r = radial_terms(x1, x2, diag, kind, scale, inv_lam)
    A1r, A2r = apply(A1, r), apply(A2, r)
    lam = torch.diag_embed(inv_lam)  # (*batch, n, n)
    P = lam.unsqueeze(-3) if diag else lam.unsqueeze(-3).unsqueeze(-3)
    if A1 is not None:
        P = A1 @ P
    if A2 is not None:
        P = P @ A2.transpose(-1, -2)
    return c1[..., None, None] * P - c2[..., None, None] * (A1r.unsqueeze(-1) * A2r.unsqueeze(-2))
