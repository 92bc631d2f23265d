r"""Prior means of the Hamiltonian: :math:`H \sim \mathcal{GP}(m, k)`.

With a prior mean m the GP models :math:`H - m`, so every model regresses

.. math::
    y_b = \dot x_b - G(x_b) u_b - A(x_b) \nabla m(x_b) = A(x_b) \nabla (H - m)(x_b) + \varepsilon_b

(differentiable in learnable J/R and in m's own parameters) and adds m back in every prediction:
:math:`E[H] = m + E[H - m]`, :math:`\nabla m` to the gradient and :math:`A \nabla m` to the vector
field; variances are unchanged. A mean is known structure, not a fit: for second-order (mechanical)
systems in the units of :class:`~phs_torch.derivatives.units.SecondOrderUnits` the kinetic energy
:math:`\tfrac12 \sum_i p_i^2` (unit mass) pins :math:`\partial H / \partial p = p` and leaves the
GP the potential. Without it, on the Silverbox, a zero-mean sparse model's collapsed bound preferred
the trivial fit (H explained as noise).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ..structure import PHSStructure
from ..validation import check_int
from .polynomial import PolynomialBasis

__all__ = ["HamiltonianMean", "KineticEnergy", "ModuleMean", "PolynomialMean", "as_hamiltonian_mean", "mean_drift"]


class HamiltonianMean(nn.Module):
    r"""A prior mean m of H: ``forward(x (..., n)) -> (...)``, ``gradient(x) -> (..., n)``.

    Subclasses implement ``forward``; ``gradient`` defaults to autograd (differentiable in x and in the
    mean's parameters when a graph is being recorded). ``spec()`` returns plain values that rebuild the
    mean (:func:`as_hamiltonian_mean`), or None when only the module itself can.
    """

    n: int

    def gradient(self, x: Tensor) -> Tensor:
        keep_graph = torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in self.parameters()))
        with torch.enable_grad():
            xg = x if x.requires_grad else x.detach().requires_grad_(True)
            (g,) = torch.autograd.grad(self(xg).sum(), xg, create_graph=keep_graph)
        return g

    def spec(self) -> dict[str, Any] | None:
        return None


class KineticEnergy(HamiltonianMean):
    r""":math:`m(x) = \tfrac12 \sum_{i \in V} x_i^2` over the velocity (momentum) components V, closed-form gradient.

    Args:
        n: state dimension.
        velocity: indices of the velocity components, e.g. ``[1]`` for ``x = (q, p)``.
    """

    def __init__(self, n: int, velocity: Sequence[int]) -> None:
        super().__init__()
        self.n = check_int(n, "n")
        index = list(velocity)
        if not index or any(isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < n for i in index) \
                or len(set(index)) != len(index):
            raise ValueError(f"`velocity` must be distinct state indices in [0, {n}); got {velocity!r}")
        mask = torch.zeros(n, dtype=torch.float64)
        mask[index] = 1.0
        self.velocity = tuple(index)
        self.register_buffer("mask", mask)

    def forward(self, x: Tensor) -> Tensor:
        return 0.5 * (x.square() * self.mask.to(x.dtype)).sum(-1)

    def gradient(self, x: Tensor) -> Tensor:
        return x * self.mask.to(x.dtype)

    def spec(self) -> dict[str, Any]:
        return {"type": "kinetic", "n": self.n, "velocity": list(self.velocity)}

    def extra_repr(self) -> str:
        return f"n={self.n}, velocity={list(self.velocity)}"


class ModuleMean(HamiltonianMean):
    """Any differentiable module ``x (..., n) -> (...)`` as a prior mean (gradient by autograd)."""

    def __init__(self, module: nn.Module, n: int) -> None:
        super().__init__()
        self.n = check_int(n, "n")
        self.module = module
        probe = torch.zeros(3, n, dtype=torch.float64)
        out = module(probe)
        if not isinstance(out, Tensor) or out.shape != (3,):
            raise ValueError(f"`hamiltonian_mean` must map states (..., {n}) to (...); for x of shape (3, {n}) it "
                             f"returned {getattr(out, 'shape', type(out).__name__)}")

    def forward(self, x: Tensor) -> Tensor:
        return self.module(x)


class PolynomialMean(HamiltonianMean):
    r""":math:`m(x) = \phi(x)^\top \bar\beta`: explicit polynomial basis functions of H at their posterior mean.

    With :math:`H = \phi(x)^\top \beta + f(x)`, :math:`\beta \sim \mathcal N(0, b^2 I)`, f a GP (Rasmussen &
    Williams 2006, Sec. 2.7), the posterior of the weights is :math:`\mathcal N(\bar\beta, C)` and the GP
    part, given :math:`\beta`, is the usual posterior with targets :math:`y - \Phi \beta`. So the model
    keeps :math:`\bar\beta` as its prior mean (its predictions are conditional on :math:`\bar\beta`), and
    the samples draw :math:`\beta_s \sim \mathcal N(\bar\beta, C)` (``weight_covariance``) and condition
    their GP part on it: an exact draw of the joint posterior, whose spread grows with the polynomial
    outside the training states (:func:`~phs_torch.training.condition_on_basis` builds it).

    Args:
        basis: the :class:`~phs_torch.models.polynomial.PolynomialBasis` (K features).
        weights: ``(K,)`` the posterior mean :math:`\bar\beta`.
        weight_covariance: ``(K, K)`` their posterior covariance C, or None (a fixed polynomial mean).
    """

    def __init__(self, basis: PolynomialBasis, weights: Any, weight_covariance: Any = None) -> None:
        super().__init__()
        self.n = basis.n
        self.basis = basis
        K = basis.num_features
        weights = torch.as_tensor(weights, dtype=torch.float64).reshape(-1)
        if weights.numel() != K or not bool(torch.isfinite(weights).all()):
            raise ValueError(f"`weights` must be {K} finite numbers (one per monomial); got shape {tuple(weights.shape)}")
        self.register_buffer("weights", weights.clone())
        if weight_covariance is not None:
            weight_covariance = torch.as_tensor(weight_covariance, dtype=torch.float64)
            if weight_covariance.shape != (K, K) or not bool(torch.isfinite(weight_covariance).all()):
                raise ValueError(f"`weight_covariance` must be a finite ({K}, {K}) matrix; got shape {tuple(weight_covariance.shape)}")
            weight_covariance = weight_covariance.clone()
        self.register_buffer("weight_covariance", weight_covariance)

    def forward(self, x: Tensor) -> Tensor:
        return self.basis.features(x) @ self.weights.to(x)

    def gradient(self, x: Tensor) -> Tensor:
        return (self.basis.gradients(x) * self.weights.to(x).unsqueeze(-1)).sum(-2)

    def spec(self) -> dict[str, Any]:
        cov = self.weight_covariance
        return {"type": "polynomial", "n": self.n, **self.basis.spec(), "weights": self.weights.tolist(),
                "weight_covariance": None if cov is None else cov.tolist()}

    def extra_repr(self) -> str:
        return f"n={self.n}, degree={self.basis.degree}, weights={self.weights.numel()}"


_SPEC_FIELDS = {"kinetic": {"type", "n", "velocity"},
                "polynomial": {"type", "n", "center", "scale", "degree", "weights", "weight_covariance"}}


def as_hamiltonian_mean(value: Any, n: int) -> HamiltonianMean | None:
    """None, a :class:`HamiltonianMean`, any module ``(..., n) -> (...)`` (wrapped in :class:`ModuleMean`) or a
    spec ``{type: kinetic, velocity: [...]}`` (``n`` optional) -> the mean (or None)."""
    if value is None or isinstance(value, HamiltonianMean):
        if value is not None and value.n != n:
            raise ValueError(f"`hamiltonian_mean` is for n = {value.n} states; the structure has n = {n}")
        return value
    if isinstance(value, nn.Module):
        return ModuleMean(value, n)
    if isinstance(value, Mapping):
        kind = value.get("type")
        if kind not in _SPEC_FIELDS:
            raise ValueError(f"`hamiltonian_mean`: unknown type {kind!r} (known: {sorted(_SPEC_FIELDS)})")
        unknown = set(value) - _SPEC_FIELDS[kind]
        if unknown:
            raise ValueError(f"`hamiltonian_mean`: unknown field(s) {sorted(unknown)} for type {kind!r} "
                             f"({', '.join(sorted(_SPEC_FIELDS[kind] - {'type'}))})")
        if value.get("n", n) != n:
            raise ValueError(f"`hamiltonian_mean` is for n = {value['n']} states; the structure has n = {n}")
        if kind == "polynomial":
            missing = {"center", "scale", "degree", "weights"} - set(value)
            if missing:
                raise ValueError(f"`hamiltonian_mean`: type 'polynomial' needs the field(s) {sorted(missing)}")
            basis = PolynomialBasis(value["center"], value["scale"], value["degree"])
            if basis.n != n:
                raise ValueError(f"`hamiltonian_mean`: the polynomial basis is for n = {basis.n} states; the structure has n = {n}")
            return PolynomialMean(basis, value["weights"], value.get("weight_covariance"))
        return KineticEnergy(n, value.get("velocity", ()))
    raise TypeError(f"`hamiltonian_mean` must be None, an nn.Module or a spec dict; got {type(value).__name__}")


def mean_drift(structure: PHSStructure, mean: HamiltonianMean | None, x: Tensor) -> Tensor:
    r""":math:`A(x) \nabla m(x)` for states ``x (..., n)``: ``(..., n)`` (zeros without a mean)."""
    if mean is None:
        return torch.zeros_like(x)
    grad = mean.gradient(x)
    A = structure.interconnection(None if structure.is_constant else x)
    return grad @ A.transpose(-1, -2) if A.dim() == 2 else (A @ grad.unsqueeze(-1)).squeeze(-1)
