r"""Laplace approximation of the learnable J/R entries at the fitted marginal-likelihood optimum.

:math:`\theta \sim \mathcal N(\hat\theta, (-\nabla^2_\theta \log p(y \mid \theta))^{-1})` over the raw
(unconstrained) J/R parameters, the other hyperparameters at their fitted values; the Hessian in closed form
from one factorisation (:func:`marginal_hessian_closed_form`), or by autograd for an objective or targets that
move with the entries. Posterior samples can draw one J/R
per path from it (``structure_posterior="laplace"``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor

from ..models import ExactPHSModel, VariationalPHSModel
from ..rng import randn
from ..structure import PHSStructure, named_entries
from .bounds import at_bound_mask
from .exact import exact_mll_loss
from .prefit import structure_parameters

__all__ = ["StructurePosterior", "entry_standard_errors", "laplace_structure", "marginal_hessian",
           "marginal_hessian_closed_form"]


@dataclass
class StructurePosterior:
    r"""Gaussian (Laplace) approximation of the posterior of the learnable raw J/R parameters.

    :math:`\theta \sim \mathcal N(\hat\theta, (-\nabla^2_\theta \log p(y \mid \theta))^{-1})` with the
    other hyperparameters at their fitted values (flat prior on the raw, unconstrained entries, so a
    softplus-constrained damping stays positive in every sample).

    Attributes:
        names: the structure's parameter names, in the order of ``mean``.
        shapes: their shapes.
        mean: ``(k,)`` the fitted raw values.
        covariance: ``(k, k)`` the inverse Hessian of the negative log marginal likelihood.
    """

    names: list[str]
    shapes: list[torch.Size]
    mean: Tensor
    covariance: Tensor

    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """``(num_samples, k)`` raw parameter draws (entries held at a bound have zero variance: they stay)."""
        free = self.covariance.diagonal() > 0
        L = torch.zeros_like(self.covariance)
        if bool(free.any()):
            L[free.nonzero()[:, 0][:, None], free.nonzero()[:, 0][None, :]] = torch.linalg.cholesky(self.covariance[free][:, free])
        z = randn((num_samples, self.mean.numel()), generator, self.mean)
        return self.mean + z @ L.T

    def to_dict(self) -> dict[str, Any]:
        """Plain values and tensors (a checkpoint's entry, read with ``weights_only``)."""
        return {"names": list(self.names), "shapes": [list(s) for s in self.shapes],
                "mean": self.mean.detach().cpu().clone(), "covariance": self.covariance.detach().cpu().clone()}

    @classmethod
    def from_dict(cls, record: dict[str, Any], structure: PHSStructure) -> "StructurePosterior":
        """The posterior of :meth:`to_dict`, checked against the ``structure`` whose raw entries it draws (a
        ValueError naming what does not fit), on the structure's dtype and device."""
        params = dict(structure.named_parameters())
        names, shapes = list(record["names"]), [torch.Size(s) for s in record["shapes"]]
        for name, shape in zip(names, shapes, strict=True):
            if name not in params or params[name].shape != shape:
                raise ValueError(f"its entry {name!r} {tuple(shape)} is not a parameter of the model's structure")
        ref = next(iter(params.values()))
        mean, cov = (torch.as_tensor(record[k]).to(ref) for k in ("mean", "covariance"))
        k = sum(s.numel() for s in shapes)
        if mean.shape != (k,) or cov.shape != (k, k) or not bool(torch.isfinite(cov).all() & torch.isfinite(mean).all()):
            raise ValueError(f"its mean and covariance must be finite, ({k},) and ({k}, {k}); got "
                             f"{tuple(mean.shape)} and {tuple(cov.shape)}")
        return cls(names, shapes, mean, cov)

    def interconnections(self, structure: PHSStructure, theta: Tensor) -> tuple[Tensor, Tensor]:
        """``(J_s, R_s)``, each ``(S, n, n)``, of the constant ``structure`` at raw values ``theta (S, k)``."""
        params = dict(structure.named_parameters())
        saved = {name: params[name].detach().clone() for name in self.names}
        Js, Rs = [], []
        try:
            with torch.no_grad():
                for row in theta:
                    offset = 0
                    for name, shape in zip(self.names, self.shapes):
                        size = shape.numel()
                        params[name].copy_(row[offset : offset + size].reshape(shape))
                        offset += size
                    Js.append(structure.skew().clone())
                    Rs.append(structure.dissipation().clone())
        finally:
            with torch.no_grad():
                for name, value in saved.items():
                    params[name].copy_(value)
        return torch.stack(Js), torch.stack(Rs)


def laplace_structure(model: ExactPHSModel | VariationalPHSModel,
                      objective: Callable[[], Tensor] | None = None) -> StructurePosterior:
    r"""Laplace approximation of the learnable J/R entries at the fitted marginal-likelihood optimum.

    The Hessian of :math:`-\log p(y \mid X, \theta)` (total, not per observation) with respect to the
    raw J/R parameters is :func:`marginal_hessian`'s. For a
    variational model ``objective`` gives the total negative evidence bound it was fitted by (e.g. the collapsed
    bound times the number of outputs); the exact model's is its marginal likelihood.

    Raises:
        ValueError: the structure has no learnable entries, is state-dependent, or the Hessian is not
            positive definite (the model is not at a maximum: fit it first).
    """
    structure = model.structure
    if not structure.is_constant:
        raise ValueError("`laplace_structure` supports constant J/R structures only")
    if objective is None and not isinstance(model, ExactPHSModel):
        raise ValueError("`objective`: a variational model's Laplace approximation needs the bound it was fitted by")
    named, covariance = _raw_covariance(model, objective)
    params = [p for _, p in named]
    mean = torch.cat([p.detach().reshape(-1) for p in params])
    return StructurePosterior(
        names=[name for name, _ in named],
        shapes=[p.shape for p in params],
        mean=mean,
        covariance=covariance,
    )


def marginal_hessian(model: ExactPHSModel | VariationalPHSModel, params: list[torch.nn.Parameter],
                     objective: Callable[[], Tensor] | None = None) -> Tensor:
    r"""The Hessian ``(k, k)`` of the total negative log marginal likelihood of ``model`` (or of ``objective()``)
    in ``params``, symmetrised.

    For an exact model whose targets do not depend on ``params`` (no learnable G with inputs, no prior mean of H)
    and without priors, in closed form from one factorisation of :math:`K = K_y(\theta)` ``(P, P)``
    (:func:`marginal_hessian_closed_form`); otherwise (an ``objective``, priors, targets that move with the
    entries) by autograd, a double backward through gpytorch's exact MLL or the objective."""
    was_training = model.training
    model.train()
    try:
        with torch.enable_grad():
            if objective is None and isinstance(model, ExactPHSModel) and not any(True for _ in model.named_priors()) \
                    and not model.train_targets.requires_grad:
                return marginal_hessian_closed_form(model.training_covariance, model.train_targets.detach(), params)
            loss = objective() if objective is not None else exact_mll_loss(model, fused=False) * model.train_targets.numel()
            grads = torch.autograd.grad(loss, params, create_graph=True)
            g = torch.cat([gr.reshape(-1) for gr in grads])
            rows = [torch.cat([h.reshape(-1) for h in torch.autograd.grad(g[i], params, retain_graph=True)])
                    for i in range(g.numel())]
    finally:
        model.train(was_training)
    hess = torch.stack(rows).detach()
    return 0.5 * (hess + hess.T)


def marginal_hessian_closed_form(covariance: Callable[[], Tensor], y: Tensor, params: list[torch.nn.Parameter]) -> Tensor:
    r"""The Hessian ``(k, k)`` of :math:`L(\theta) = \tfrac12 y^\top K^{-1} y + \tfrac12 \log|K|` in ``params``
    (:math:`\theta`, k elements in all), ``covariance()`` the SPD :math:`K(\theta)` ``(P, P)``, differentiable twice
    in them, ``y (P,)`` fixed. With :math:`\alpha = K^{-1} y`, :math:`W = K^{-1} - \alpha\alpha^\top` and
    :math:`K_i = \partial K / \partial\theta_i` (Rasmussen & Williams 2006, Gaussian Processes for Machine
    Learning, eq. 5.9, differentiated once more):

    .. math::
        \frac{\partial^2 L}{\partial\theta_i \partial\theta_j} = \tfrac12 \operatorname{tr}(W K_{ij})
        - \tfrac12 \operatorname{tr}(K^{-1} K_i K^{-1} K_j) + (K_i\alpha)^\top K^{-1} (K_j \alpha).

    The first term is the Hessian of :math:`\tfrac12 \langle W, K(\theta)\rangle` with :math:`W` held fixed (a
    double backward through the kernel alone); each :math:`K_i = \partial_U \partial_{\theta_i} \langle U,
    K(\theta)\rangle` is a backward of the backward (the inner gradient is linear in :math:`U`); the other terms take
    one Cholesky factorisation, its inverse and k matrix products :math:`K^{-1} K_i` (no factorisation is
    differentiated)."""
    with torch.enable_grad():
        K = covariance()
        L = psd_safe_cholesky(K.detach())
        alpha = torch.cholesky_solve(y.reshape(-1, 1).to(K), L)
        K_inv = torch.cholesky_inverse(L)
        W = K_inv - alpha @ alpha.T
        first = torch.autograd.grad(0.5 * (W * K).sum(), params, create_graph=True)
        first = torch.cat([g.reshape(-1) for g in first])
        k = first.numel()
        U = torch.zeros_like(K, requires_grad=True)
        probe = torch.autograd.grad((U * K).sum(), params, create_graph=True)  # (linear in U: its U-gradient is K_i)
        probe = torch.cat([g.reshape(-1) for g in probe])
        curvature = torch.stack([torch.cat([h.reshape(-1) for h in torch.autograd.grad(first[i], params, retain_graph=True)])
                                 for i in range(k)])
        K_i = [torch.autograd.grad(probe[i], U, retain_graph=True)[0] for i in range(k)]
    M = [K_inv @ D for D in K_i]  # K^-1 K_i
    v = torch.cat([D @ alpha for D in K_i], 1)  # (P, k): K_i alpha
    traces = torch.stack([torch.stack([(M[i] * M[j].T).sum() for j in range(k)]) for i in range(k)])
    hess = curvature.detach() - 0.5 * traces + v.T @ (K_inv @ v)
    return 0.5 * (hess + hess.T)


def _structure_hessian(model: ExactPHSModel | VariationalPHSModel, objective: Callable[[], Tensor] | None = None
                       ) -> tuple[list[tuple[str, torch.nn.Parameter]], Tensor, Tensor]:
    """``(named raw parameters, Hessian (k, k) of the total negative log marginal likelihood, indices of the
    elements not at a bound)`` of the learnable structure entries."""
    structure = model.structure
    named = [(name, p) for name, p in structure.named_parameters() if p.requires_grad and p.numel()]
    if not named:
        raise ValueError("the structure has no learnable J/R entries: nothing to put a Laplace approximation on")
    hess = marginal_hessian(model, [p for _, p in named], objective)
    # an entry at the bound of its constraint (a damping at 0: raw value -> -inf) has a flat likelihood and no
    # Gaussian approximation: it is held at its value (zero variance) and the others are approximated
    free = ~at_bound_mask(structure, [name for name, _ in named])
    if not bool(free.any()):
        raise ValueError("every learnable J/R entry is at a bound of its constraint: no Laplace approximation")
    return named, hess, free.nonzero()[:, 0]


def _raw_covariance(model: ExactPHSModel | VariationalPHSModel, objective: Callable[[], Tensor] | None = None
                    ) -> tuple[list[tuple[str, torch.nn.Parameter]], Tensor]:
    """``(named raw parameters, their Laplace covariance (k, k))``: the inverse Hessian over the entries not
    at a bound, zero rows and columns for those at a bound."""
    named, hess, idx = _structure_hessian(model, objective)
    sub = hess[idx[:, None], idx[None, :]]
    eig = torch.linalg.eigvalsh(sub)
    if bool((eig <= 0).any()):
        raise ValueError(
            "the Hessian of the negative marginal likelihood w.r.t. the structure entries is not positive definite "
            f"(eigenvalues {eig.tolist()}): the model is not at an interior maximum of the marginal likelihood. Fit it "
            "first; an entry driven to its bound (e.g. a damping at 0, raw value -> -inf) has a flat likelihood"
        )
    covariance = torch.zeros_like(hess)
    covariance[idx[:, None], idx[None, :]] = torch.linalg.inv(sub)
    return named, covariance


def entry_standard_errors(model: ExactPHSModel | VariationalPHSModel, posterior: StructurePosterior | None = None,
                          objective: Callable[[], Tensor] | None = None) -> dict[str, tuple[float, float]]:
    r"""``{entry: (value, standard error)}`` of every learnable J/R/G entry of a fitted exact model (or of any
    model with its ``posterior``).

    The Laplace approximation of the marginal likelihood over the raw (unconstrained) parameters,
    :math:`\Sigma = H^{-1}`, is carried to the entries v by the delta method,
    :math:`\operatorname{Cov}(v) \approx D \Sigma D^\top`, :math:`D = \partial v / \partial \theta` (autograd).
    The library's constant J, R and G modules are reported as matrix entries (``R[2,2]``, named as in the fit
    summary; a wrapper such as a standardised structure reports its user's entries, in the data's units);
    the parameters of a module of the state under their own names (their constrained values). Entries at a
    bound get 0. ``posterior``: the model's :func:`laplace_structure`, if already computed (its covariance is
    used instead of a second Hessian); ``objective``: a variational model's bound, as for :func:`laplace_structure`.
    """
    if posterior is None:
        if objective is None and not isinstance(model, ExactPHSModel):
            raise ValueError("`objective`: a variational model's standard errors need the bound it was fitted by")
        named, cov = _raw_covariance(model, objective)
    else:
        params_by_name = dict(model.structure.named_parameters())
        named = [(name, params_by_name[name]) for name in posterior.names if name in params_by_name]
        if len(named) != len(posterior.names):
            raise ValueError("`posterior` names structure parameters this model does not have: "
                             f"{[n for n in posterior.names if n not in params_by_name]}")
        cov = posterior.covariance
    params = [p for _, p in named]
    base = getattr(model.structure, "original", model.structure)
    constraints = {name: c for name, _, c in structure_parameters(model.structure)}
    values: list[tuple[str, Tensor, tuple[Tensor | None, ...]]] = []  # (label, value, its gradients)
    with torch.enable_grad():

        def add(label: str, value: Tensor) -> None:
            values.append((label, value, torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)))

        if isinstance(base, PHSStructure):
            for label, v, _ in named_entries(base)[0]:
                add(label, v)
        covered = {id(p) for _, _, grads in values for p, g in zip(params, grads) if g is not None}
        for name, p in named:  # parameters of modules of the state: their constrained values, element by element
            if id(p) not in covered:
                c = constraints.get(name)
                flat = (p if c is None else c.transform(p)).reshape(-1)
                for i in range(p.numel()):
                    add(f"{name}[{i}]" if p.numel() > 1 else name, flat[i])
    D = torch.stack([torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for g, p in zip(grads, params)])
                     for _, _, grads in values])
    se = (D @ cov @ D.T).diagonal().clamp_min(0).sqrt()
    return {label: (float(v.detach()), float(e)) for (label, v, _), e in zip(values, se)}
