r"""A data-driven start for the learnable J/R/G entries: a polynomial-Hamiltonian pre-fit.

With H replaced by a polynomial of degree d in the standardised states,
:math:`H_c(x) = \sum_k c_k \phi_k((x - \mu)/\sigma)`, the PHS is linear in c for fixed structure
parameters :math:`\theta`:

.. math::
    y_b = \dot x_b - G(x_b) u_b \approx A(x_b; \theta)\, \nabla_x H_c(x_b) = \Psi_b(\theta)\, c .

c is eliminated in closed form (weighted ridge regression: *variable projection*, Golub & Pereyra,
SIAM J. Numer. Anal. 10(2), 1973), leaving a smooth objective
:math:`r(\theta) = \min_c \|W^{1/2}(y - \Psi(\theta) c)\|^2 + \lambda\|c\|^2` in the few structure
parameters only, minimised by L-BFGS from a few starts (the current values and x0.1, x10). It works for
any structure whose learnable entries are parameters (constant J/R, state-dependent modules), costs
milliseconds, and also gives (i) the Jacobian of the parametric vector field, for the
errors-in-variables noise, and (ii) the curvature of r, whose inverse gives a relative standard error
per entry: an entry the data do not pin (a flat direction, e.g. every entry of J - R unknown) is
reported in a warning.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from gpytorch.likelihoods import FixedNoiseGaussianLikelihood
from torch import Tensor, nn

from ..models.polynomial import monomial_gradients, monomial_powers
from ..structure import PHSStructure, entry_labels

__all__ = ["PrefitResult", "field_jacobian", "polynomial_gradients", "prefit_start", "prefit_structure", "structure_parameters"]


def structure_parameters(structure: nn.Module) -> list[tuple[str, nn.Parameter, object]]:
    """The learnable parameters of ``structure`` as ``(name, parameter, gpytorch constraint or None)``."""
    constraints = {}
    if hasattr(structure, "named_parameters_and_constraints"):
        constraints = {name: c for name, _, c in structure.named_parameters_and_constraints()}
    return [(name, p, constraints.get(name)) for name, p in structure.named_parameters() if p.requires_grad and p.numel()]


def polynomial_gradients(z: Tensor, degree: int) -> Tensor:
    r"""Gradients (w.r.t. z) of all monomials of degree 1..d of ``z (N, n)``: ``(N, K, n)``
    (:func:`~phs_torch.models.polynomial.monomial_gradients`, in its monomial order)."""
    return monomial_gradients(z, monomial_powers(z.shape[-1], degree).to(z.device))


@dataclass
class PrefitResult:
    """Outcome of :func:`prefit_structure`: the objective at the best start, per-entry relative standard
    errors (name -> list), warnings, the parametric drift's Jacobian ``(N, n, n)`` at the states, seconds."""

    loss: float
    rel_std: dict[str, list[float]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    jacobian: Tensor | None = None
    seconds: float = 0.0


def _value(raw: Tensor, constraint) -> Tensor:
    return raw if constraint is None else constraint.transform(raw)


def _raw(value: Tensor, constraint) -> Tensor:
    return value if constraint is None else constraint.inverse_transform(value)


def prefit_structure(structure: PHSStructure, x: Tensor, y: Tensor, *, weights: Tensor | None = None, degree: int = 4,
                     scales: tuple[float, ...] = (1.0, 0.1, 10.0), max_iter: int = 100, ridge: float = 1e-6,
                     warn_rel_std: float = 0.25) -> PrefitResult:
    r"""Fit the learnable structure parameters with a polynomial H (see the module doc), in place.

    Args:
        structure: its learnable parameters are set to the best start's optimum.
        x: smoothed states ``(N, n)``.
        y: targets ``(N, n)``: derivatives minus the input term.
        weights: ``(N, n)`` inverse variances of y (default: 1 / the variance of each component of y).
        degree: polynomial degree of H.
        scales: starting values = the current (constrained) values times each factor.
        ridge: ridge on c, relative to the mean diagonal of the normal matrix.
        warn_rel_std: warn when an entry's relative standard error exceeds this.
    """
    start_time = time.perf_counter()
    N, n = x.shape
    mu, sd = x.mean(0), x.std(0).clamp_min(1e-12)
    dphi = polynomial_gradients((x - mu) / sd, degree) / sd  # (N, K, n)
    K = dphi.shape[1]
    w = (1.0 / y.var(0).clamp_min(1e-300)).expand_as(y) if weights is None else weights
    sw = w.sqrt().reshape(-1)
    yw = y.reshape(-1) * sw
    params = structure_parameters(structure)
    if not params:
        return PrefitResult(float("nan"), seconds=time.perf_counter() - start_time)
    initial = [p.detach().clone() for _, p, _ in params]

    if structure.is_constant:
        # A constant: the normal equations are quadratic in A, through moments of the data that do not depend on
        # it (accumulated once), so an evaluation costs O(n^3 K^2), not O(N n K):
        # T_i[k j, l m] = sum_b w_bi dphi_bkj dphi_blm, V_i[k j] = sum_b w_bi y_bi dphi_bkj, s = sum w y^2
        flat = dphi.reshape(N, K * n)
        T = torch.stack([(flat * w[:, i, None]).T @ flat for i in range(n)]).view(n, K, n, K, n)
        V = torch.stack([flat.T @ (w[:, i] * y[:, i]) for i in range(n)]).view(n, K, n)
        s = (w * y.square()).sum()

    def objective(rel_ridge: float = ridge) -> tuple[Tensor, Tensor]:
        A = structure.interconnection(None if structure.is_constant else x)
        eye = torch.eye(K, dtype=x.dtype, device=x.device)
        if structure.is_constant:
            normal = torch.einsum("ij,im,ikjlm->kl", A, A, T)
            normal = 0.5 * (normal + normal.T)
            lam = rel_ridge * normal.diagonal().mean().clamp_min(1e-300)
            rhs = torch.einsum("ij,ikj->k", A, V)
            c = torch.linalg.solve(normal + lam * eye, rhs)
            return (s - 2 * c @ rhs + c @ normal @ c + lam * c.pow(2).sum()) / (N * n), c
        Psi = torch.einsum("bij,bkj->bik", A, dphi).reshape(N * n, K) * sw[:, None]
        normal = Psi.T @ Psi
        lam = rel_ridge * normal.diagonal().mean().clamp_min(1e-300)
        c = torch.linalg.solve(normal + lam * eye, Psi.T @ yw)
        return ((yw - Psi @ c).pow(2).sum() + lam * c.pow(2).sum()) / (N * n), c

    best: tuple[float, list[Tensor]] | None = None
    for factor in scales:
        with torch.no_grad():
            for p0, (_, p, c) in zip(initial, params):
                p.copy_(_raw(_value(p0, c) * factor, c))
        opt = torch.optim.LBFGS([p for _, p, _ in params], lr=1.0, max_iter=max_iter, tolerance_change=1e-12,
                                tolerance_grad=1e-10, line_search_fn="strong_wolfe")

        def closure() -> Tensor:
            opt.zero_grad()
            loss = objective()[0]
            loss.backward()
            return loss

        try:
            opt.step(closure)
            with torch.no_grad():
                loss = float(objective()[0])
        except (torch.linalg.LinAlgError, RuntimeError):
            continue
        if math.isfinite(loss) and (best is None or loss < best[0]):
            best = (loss, [p.detach().clone() for _, p, _ in params])
    with torch.no_grad():
        for (_, p, _), v in zip(params, initial if best is None else best[1]):
            p.copy_(v)
    if best is None:
        failed = "the polynomial pre-fit of the structure failed from every start; the given start values are kept"
        return PrefitResult(float("nan"), warnings=[failed], seconds=time.perf_counter() - start_time)
    rel_std, messages = _relative_errors(params, objective, best[0], N * n, K, warn_rel_std, entry_labels(structure))
    return PrefitResult(best[0], rel_std, messages, _drift_jacobian(structure, x, mu, sd, degree, objective()[1].detach()),
                        time.perf_counter() - start_time)


def _relative_errors(params, objective, loss: float, P: int, K: int, warn_rel_std: float,
                     labels: dict[str, list[str]]) -> tuple[dict, list[str]]:
    """Curvature of the objective in the raw parameters (double backward), mapped to relative standard
    errors of the values (delta method), and the warnings for poorly identified entries."""
    plist = [p for _, p, _ in params]
    messages: list[str] = []
    try:
        total = objective(rel_ridge=1e-12)[0] * P  # (almost) no ridge: it would fake curvature where data leave it flat
        g = torch.cat([gr.reshape(-1) for gr in torch.autograd.grad(total, plist, create_graph=True)])
        hess = torch.stack([torch.cat([h.reshape(-1) for h in torch.autograd.grad(g[i], plist, retain_graph=True)])
                            for i in range(g.numel())]).detach()
    except (RuntimeError, torch.linalg.LinAlgError):
        return {}, messages
    hess = 0.5 * (hess + hess.T)
    sigma2 = loss * P / max(1, P - K)  # residual variance per whitened observation
    eig = torch.linalg.eigvalsh(hess)
    flat = bool((eig <= 1e-9 * eig.abs().max()).any())
    if flat:
        messages.append("the learnable structure entries are not identified by the data: the fit is flat along a "
                        "direction (e.g. every entry of J - R unknown, or more unknown entries than the data pin)")
    cov = (torch.linalg.pinv if flat else torch.linalg.inv)(0.5 * hess) * sigma2
    std_raw = cov.diagonal().clamp_min(0).sqrt()
    rel_std, offset = {}, 0
    for name, p, c in params:
        raw = p.detach().reshape(-1).clone().requires_grad_(True)
        with torch.enable_grad():
            value = _value(raw, c)
            (slope,) = torch.autograd.grad(value.sum(), raw)
        value = value.detach()
        rel = (slope.abs() * std_raw[offset : offset + raw.numel()] / value.abs().clamp_min(1e-300)).tolist()
        rel_std[name] = rel
        label = labels.get(name, [f"{name}[{i}]" for i in range(raw.numel())])
        messages += [f"learnable structure entry {label[i]} = {float(value[i]):.4g} is poorly identified by the data "
                     f"(relative standard error {r:.0%} in a polynomial-H pre-fit)" for i, r in enumerate(rel) if r > warn_rel_std]
        offset += raw.numel()
    return rel_std, messages


def field_jacobian(fn: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """Jacobian ``(N, n, n)`` of a pointwise vector field ``fn: (N, n) -> (N, n)`` at ``x (N, n)``, by autograd
    (one backward pass per output component; rows of different points do not mix)."""
    xg = x.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        f = fn(xg)
        rows = [torch.autograd.grad(f[:, i].sum(), xg, retain_graph=True)[0] for i in range(x.shape[1])]
    return torch.stack(rows, 1).detach()


def _drift_jacobian(structure: PHSStructure, x: Tensor, mu: Tensor, sd: Tensor, degree: int, c: Tensor) -> Tensor:
    """Jacobian ``(N, n, n)`` of the parametric drift :math:`A(x)\nabla H_c(x)` at x."""

    def drift(xg: Tensor) -> Tensor:
        grad = torch.einsum("bkj,k->bj", polynomial_gradients((xg - mu) / sd, degree) / sd, c)
        A = structure.interconnection(None if structure.is_constant else xg)
        return grad @ A.detach().T if A.dim() == 2 else (A @ grad.unsqueeze(-1)).squeeze(-1)

    # (pointwise: in chunks of rows, so that autograd's graph of the monomials stays small for long data)
    return torch.cat([field_jacobian(drift, x[a:a + _JACOBIAN_ROWS]) for a in range(0, x.shape[0], _JACOBIAN_ROWS)])


#: rows per chunk of the pre-fit's drift Jacobian
_JACOBIAN_ROWS = 1 << 16


def prefit_start(model: nn.Module, degree: int = 4, warn_rel_std: float = 0.25) -> PrefitResult:
    """Set the learnable structure entries of an exact model to the pre-fit of its own training data
    (states ``train_x``, targets ``dx - G u``, weighted by the inverse known noise variances where the
    likelihood has them) and issue its warnings. Nothing happens without learnable entries."""
    structure = model.structure
    if not structure_parameters(structure):
        return PrefitResult(float("nan"))
    x = model.train_x
    y = model.train_targets.reshape(x.shape)
    weights = None
    if isinstance(model.likelihood, FixedNoiseGaussianLikelihood):
        noise = model.likelihood.noise_covar.noise.detach().reshape(x.shape)
        weights = 1.0 / noise.clamp_min(1e-12 * float(noise.mean()))
    with torch.no_grad():
        x, y = x.detach(), y.detach()
    result = prefit_structure(structure, x, y, weights=weights, degree=degree, warn_rel_std=warn_rel_std)
    for message in result.warnings:
        warnings.warn(message, UserWarning, stacklevel=3)
    return result
