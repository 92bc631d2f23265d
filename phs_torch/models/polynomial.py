r"""Polynomial features of the state: explicit basis functions for the Hamiltonian.

:math:`\phi_k(x) = \prod_i z_i^{P_{ki}}` with :math:`z = (x - c) / s` (a centre and a scale per state)
for every monomial of total degree 1..d (the constant is dropped: H is defined up to one). There are
:math:`K = \binom{n + d}{d} - 1` of them, ordered by degree and then as
``itertools.combinations_with_replacement``. Values and gradients are vectorised over the monomials
(one power table, exclusive products), so they are cheap inside an ODE solver's right-hand side.
"""

from __future__ import annotations

import itertools
from typing import Any

import torch
from torch import Tensor, nn

from ..validation import check_int

__all__ = ["PolynomialBasis", "monomial_gradients", "monomial_powers", "monomial_values"]


def monomial_powers(n: int, degree: int) -> Tensor:
    """The exponents ``(K, n)`` (long) of all monomials of degree 1..``degree`` in n variables."""
    rows = [torch.bincount(torch.tensor(combo), minlength=n)
            for d in range(1, degree + 1) for combo in itertools.combinations_with_replacement(range(n), d)]
    return torch.stack(rows)


def monomial_values(z: Tensor, powers: Tensor) -> Tensor:
    r""":math:`\phi_k(z) = \prod_i z_i^{P_{ki}}` for ``z (..., n)``, ``powers (K, n)``: ``(..., K)``."""
    return (z.unsqueeze(-2) ** powers.to(z)).prod(-1)


def monomial_gradients(z: Tensor, powers: Tensor) -> Tensor:
    r""":math:`\partial \phi_k / \partial z_i = P_{ki} z_i^{P_{ki} - 1} \prod_{j \ne i} z_j^{P_{kj}}` for
    ``z (..., n)``: ``(..., K, n)`` (the product over j != i as left and right cumulative products, exact at 0)."""
    p = powers.to(z)
    terms = z.unsqueeze(-2) ** p  # (..., K, n)
    ones = torch.ones_like(terms[..., :1])
    left = torch.cumprod(torch.cat([ones, terms[..., :-1]], -1), -1)
    right = torch.cumprod(torch.cat([ones, terms[..., 1:].flip(-1)], -1), -1).flip(-1)
    lowered = torch.where(p > 0, z.unsqueeze(-2) ** (p - 1).clamp_min(0), torch.zeros_like(terms))
    return p * lowered * left * right


class PolynomialBasis(nn.Module):
    r"""The monomials of degree 1..d of the scaled state :math:`z = (x - c)/s` (see the module doc).

    Args:
        center: ``(n,)`` c (e.g. the mean of the training states).
        scale: ``(n,)`` s > 0 (e.g. their standard deviation).
        degree: d >= 1.
    """

    def __init__(self, center: Any, scale: Any, degree: int) -> None:
        super().__init__()
        center = torch.as_tensor(center, dtype=torch.float64).reshape(-1)
        scale = torch.as_tensor(scale, dtype=torch.float64).reshape(-1)
        self.degree = check_int(degree, "degree")
        if scale.shape != center.shape or not bool(torch.isfinite(center).all()) or not bool((scale > 0).all()):
            raise ValueError(f"`center` and `scale` must be finite (n,) vectors with scale > 0; got {tuple(center.shape)} "
                             f"and {tuple(scale.shape)}")
        self.n = center.numel()
        self.register_buffer("center", center.clone())
        self.register_buffer("scale", scale.clone())
        self.register_buffer("powers", monomial_powers(self.n, self.degree))

    @property
    def num_features(self) -> int:
        """K, the number of monomials."""
        return self.powers.shape[0]

    def features(self, x: Tensor) -> Tensor:
        r""":math:`\phi(x)` for ``x (..., n)``: ``(..., K)``."""
        return monomial_values((x - self.center) / self.scale, self.powers)

    def gradients(self, x: Tensor) -> Tensor:
        r""":math:`\partial \phi_k / \partial x_i` for ``x (..., n)``: ``(..., K, n)``."""
        return monomial_gradients((x - self.center) / self.scale, self.powers) / self.scale

    def spec(self) -> dict[str, Any]:
        return {"center": self.center.tolist(), "scale": self.scale.tolist(), "degree": self.degree}

    def extra_repr(self) -> str:
        return f"n={self.n}, degree={self.degree}, num_features={self.num_features}"
