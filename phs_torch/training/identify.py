r"""Identification of a port-Hamiltonian system from noisy trajectories, robust by default.

:func:`identify` is the recommended path for a system nobody tuned the library for. Every step is a
default chosen by measurement on the generalisation suite (README, "Generalisation"):

1. **Derivatives and their error model**: a Matern-5/2 time-GP per trajectory
   (:func:`~phs_torch.derivatives.estimate_derivatives_matern`) gives the smoothed states, the
   derivatives and their *joint* posterior covariances. (Measured on the suite: the SE time-GP's joint
   covariance rules out the actual errors of nonlinear trajectories; the Matern-5/2 one overstates their
   variance about 2x, the smoother Matern-7/2 one about 1.6x, whose bands are closer to nominal inside the
   training region but shorter outside it, and whose fits take more L-BFGS evaluations: README.)
2. **Units**: states, time and energy are standardised (:class:`~phs_torch.structure.StandardisedStructure`),
   so that the fit is the same in any units; predictions are converted back.
3. **Start**: the learnable J/R/G entries start at a polynomial-H pre-fit
   (:func:`~phs_torch.training.prefit.prefit_structure`), which also warns about entries the data do not identify.
4. **Noise**: the regression noise is the errors-in-variables covariance of the joint error model
   (:func:`~phs_torch.noise.errors_in_variables_covariance`, dense per trajectory) plus a learned i.i.d.
   part, with the Jacobian of the vector field of a first fit on at most ``coarse_points`` rows; the
   exact MLL is then maximised on all rows from that first fit's values.
5. **Checks**: every learnable entry that ends at a bound, or that the GP fit moved more than
   ``disagreement`` times from the pre-fit, is named in a warning.
"""

from __future__ import annotations

import time
import warnings
from typing import Any, Literal

import torch
from gpytorch.kernels import Kernel, MaternKernel, ScaleKernel
from torch import Tensor

from ..derivatives import (
    DerivativeEstimate,
    estimate_derivatives,
    estimate_derivatives_matern,
    measured_derivatives,
    se_joint,
)
from ..kernels import RadialKind
from ..models import ExactPHSModel, PolynomialBasis
from ..noise import DenseNoiseGaussianLikelihood, errors_in_variables_covariance
from ..structure import (
    PHSStructure,
    StandardisedStructure,
    entry_labels,
    standardisation_from_data,
)
from ..validation import check_int, check_positive
from .basis import BasisPrior, basis_marginal_loss, condition_on_basis
from .exact import fit_exact
from .identification import Identification
from .prefit import field_jacobian, prefit_structure, structure_parameters

__all__ = ["Identification", "hamiltonian_base_kernel", "identify"]  # (Identification lives in .identification)


def _thinned_rows(estimate: DerivativeEstimate, points: int) -> Tensor:
    step = -(-estimate.t.shape[0] // points)
    return torch.cat([torch.nonzero(estimate.trajectory == k).reshape(-1)[::step] for k in range(estimate.num_trajectories)])


TimeKernel = Literal["matern52", "matern72", "se"]
NoiseModel = Literal["errors_in_variables", "derivatives", "diagonal"]


def identify(t: Any, x: Any, structure: PHSStructure, u: Any = None, *, degree: int = 4, coarse_points: int = 150,
             max_iter: int = 200, tolerance: float = 1e-9, warn_rel_std: float = 0.25, disagreement: float = 3.0,
             time_kernel: TimeKernel = "matern52", noise: NoiseModel = "errors_in_variables", start: Literal["prefit", "given"] = "prefit",
             iterate: bool = True, basis_degree: int | None = None, basis_variance: float = 1e4,
             learn_basis_variance: bool = False, noise_scale: Literal["fixed", "learned"] = "fixed",
             hamiltonian_kernel: RadialKind = "se", dx: Any = None, dx_var: Any = None) -> Identification:
    """Identify H and the learnable entries of ``structure`` from trajectories (see the module doc).

    Args:
        t: times, ``(N,)`` or a list of ``(N_k,)`` (one per trajectory).
        x: noisy states, ``(N, n)`` or a list of ``(N_k, n)``.
        structure: the known and learnable structure; fitted in place (read its entries after).
        u: inputs at the observation times, ``(N, m)`` or a list of ``(N_k, m)``; None without input.
        degree: polynomial degree of the pre-fit's H.
        coarse_points: rows of the first fit (whose vector field's Jacobian enters the noise).
        max_iter, tolerance: L-BFGS budget and stopping tolerance of each fit.
        warn_rel_std: warn about entries whose pre-fit relative standard error exceeds this.
        disagreement: warn when the GP fit and the pre-fit of an entry differ by more than this factor.
        dx, dx_var: measured derivatives (like ``x``; ``G(x) u`` not subtracted) and their variances (None: exact,
            a scalar, or like ``x``), instead of the time-GP's (:func:`~phs_torch.derivatives.measured_derivatives`).
            The states then enter as measured, and the noise is the variances (diagonal) plus the learned i.i.d.
            part: ``time_kernel``, ``noise`` and ``iterate`` do not apply.

    The levers of the recipe (each measured on the generalisation suite, which chose the defaults; README):
        time_kernel: ``"matern52"`` (default), ``"matern72"`` (smoother: derivative variances less
            conservative, bands narrower) or ``"se"`` (the SE time-GP of
            :func:`~phs_torch.derivatives.estimate_derivatives`).
        noise: ``"errors_in_variables"`` (the joint error model with the vector field's Jacobian),
            ``"derivatives"`` (the dense derivative covariance ``C_dd`` alone) or ``"diagonal"`` (the
            derivatives' marginal variances), each plus a learned i.i.d. part.
        noise_scale: ``"fixed"`` (the error model's covariance as it is) or ``"learned"`` (times a scale that
            the marginal likelihood learns; it shrinks the scale to 0.2-0.45 and the bands then under-cover,
            on the generalisation suite 80 % inside and 76 % outside at a nominal 95 %: the GP prior's bias
            in H is not in the error model).
        start: ``"prefit"`` (the polynomial-H pre-fit sets the learnable entries) or ``"given"`` (the
            structure's own values; the pre-fit still runs for its warnings and Jacobian).
        iterate: take the noise's Jacobian from the first GP fit (True) or from the pre-fit (False).
        hamiltonian_kernel: the GP prior's kernel of H: ``"se"`` (default) or ``"matern52"`` (a rougher prior,
            closed form, :mod:`~phs_torch.kernels.closed_form`: entries, H and rollouts; no sample paths, and on the
            generalisation suite its posterior mean extrapolates worse, README).
        basis_degree: None (default): H is the GP alone. An integer d: H is a polynomial of degree d with
            Gaussian weights plus the GP (:mod:`~phs_torch.training.basis`, Rasmussen & Williams 2006,
            Sec. 2.7); both fits maximise its marginal likelihood and the samples draw the weights from
            their posterior, so the bands widen like the polynomial outside the training states. For
            polynomial energies (springs, Duffing-type stiffness); on bounded or periodic potentials
            (a pendulum) the extrapolated polynomial can be unbounded below and trajectories diverge
            (measured on the generalisation suite, README).
        basis_variance: the prior variance of the basis weights (standardised units; default 1e4, the
            vague limit): their value, or the start of the learned ones with ``learn_basis_variance``
            (one per degree, by the marginal likelihood).
    """
    began = time.perf_counter()
    coarse_points = check_int(coarse_points, "coarse_points", minimum=10)
    if time_kernel not in ("matern52", "matern72", "se"):
        raise ValueError(f"`time_kernel` must be 'matern52', 'matern72' or 'se'; got {time_kernel!r}")
    if noise not in ("errors_in_variables", "derivatives", "diagonal"):
        raise ValueError(f"`noise` must be 'errors_in_variables', 'derivatives' or 'diagonal'; got {noise!r}")
    if hamiltonian_kernel not in ("se", "matern52"):
        raise ValueError(f"`hamiltonian_kernel` must be 'se' or 'matern52'; got {hamiltonian_kernel!r}")
    if noise_scale not in ("fixed", "learned"):
        raise ValueError(f"`noise_scale` must be 'fixed' or 'learned'; got {noise_scale!r}")
    if start not in ("prefit", "given"):
        raise ValueError(f"`start` must be 'prefit' or 'given'; got {start!r}")
    if basis_degree is not None:
        basis_degree = check_int(basis_degree, "basis_degree")
    basis_variance = check_positive(basis_variance, "basis_variance")
    U = _stacked_inputs(t, u, structure.m)  # checked before the (seconds-long) derivative estimation
    info: dict[str, Any] = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if dx is not None:
            estimate, joint, noise = measured_derivatives(t, x, dx, dx_var), None, "diagonal"
        elif time_kernel in ("matern52", "matern72"):
            estimate, joint = estimate_derivatives_matern(t, x, kind=time_kernel)
        elif time_kernel == "se":
            estimate = estimate_derivatives(t, x)
            joint = se_joint(estimate)
        st = standardisation_from_data(estimate.x_smooth, estimate.dx, structure)
        X, DX = st.states(estimate.x_smooth), st.derivatives(estimate.dx)
        var = estimate.dx_var * st.derivative_scale().square()
        joint_std = None if joint is None else joint.scaled(st.D, st.D / st.T)
        info["t_derivatives"] = time.perf_counter() - began
        standardised = StandardisedStructure(structure, st)
        with torch.no_grad():
            Y = standardised.drift_targets(X, DX, U)
        given = {name: p.detach().clone() for name, p, _ in structure_parameters(structure)}
        weights = 1.0 / var.clamp_min(1e-12 * float(var.mean())) if bool((var > 0).any()) else torch.ones_like(var)
        prefit = prefit_structure(standardised, X, Y, weights=weights, degree=degree, warn_rel_std=warn_rel_std)
        if start == "given":
            with torch.no_grad():
                for name, p, _ in structure_parameters(structure):
                    p.copy_(given[name])
        messages = list(prefit.warnings)
        prefit_values = _values(structure)

        def build(jacobian: Tensor | None, rows: Tensor | None = None) -> ExactPHSModel:
            if noise == "diagonal":
                Sigma = torch.diag(var.reshape(-1))
            else:
                Sigma = errors_in_variables_covariance(joint_std, jacobian if noise == "errors_in_variables" else None)
            sel = slice(None) if rows is None else rows
            if rows is not None:
                n = X.shape[1]
                idx = (rows[:, None] * n + torch.arange(n, device=rows.device)).reshape(-1)
                Sigma = Sigma[idx][:, idx]
            model = ExactPHSModel(X[sel], DX[sel], StandardisedStructure(structure, st), None if U is None else U[sel],
                                  likelihood=DenseNoiseGaussianLikelihood(Sigma, learn_scale=noise_scale == "learned"),
                                  base_kernel=hamiltonian_base_kernel(hamiltonian_kernel, X.shape[1], X))
            with torch.no_grad():  # (exact measured derivatives: 1 % of the standardised derivatives' variance)
                level = Sigma.diagonal().mean()  # (a float64 tensor: a Python float would pass through float32)
                model.likelihood.noise = 1e-2 * (level if level > 0 else torch.ones_like(level))
            return model

        prior = None
        if basis_degree is not None:
            prior = BasisPrior(PolynomialBasis(X.mean(0), X.std(0), basis_degree).to(X.device), basis_variance, learn_basis_variance)
        objective = None if prior is None else (lambda m: basis_marginal_loss(m, prior))
        jacobian = prefit.jacobian
        evaluations = 0
        first = build(jacobian, _thinned_rows(estimate, coarse_points) if X.shape[0] > coarse_points else None)
        if prior is not None:  # its variances are trained with the model's hyperparameters
            first.basis_prior = prior
        evaluations += fit_exact(first, max_iter=max_iter, tolerance=tolerance, check_bounds=False, start="given",
                                 objective=objective).evaluations
        state = {k: v for k, v in first.state_dict().items() if "fixed_covariance" not in k}
        if iterate and noise == "errors_in_variables":  # (the other noise models use no Jacobian)
            if prior is not None:
                condition_on_basis(first, prior)
            jacobian = field_jacobian(first.drift, X)
        del first
        model = build(jacobian)
        if prior is not None:
            model.basis_prior = prior
        model.load_state_dict(state, strict=False)
        fit = fit_exact(model, max_iter=max_iter, tolerance=tolerance, start="given", objective=objective)
        if prior is not None:
            condition_on_basis(model, prior)
            del model.basis_prior  # the fitted variances live on in the weights' posterior covariance
            info["basis_variances"] = prior.variances().detach().tolist()
        info.update(evaluations=evaluations + fit.evaluations, loss=fit.loss, t_prefit=prefit.seconds)
        messages += _disagreements(structure, prefit_values, disagreement)  # (fit_exact warned about bounds)
    messages = [str(w.message) for w in caught] + messages
    for message in dict.fromkeys(messages):
        warnings.warn(message, UserWarning, stacklevel=2)
    return Identification(model, structure, st, estimate, list(dict.fromkeys(messages)), time.perf_counter() - began, info)


def hamiltonian_base_kernel(kind: RadialKind, n: int, like: Tensor) -> Kernel | None:
    """The base kernel of H for ``kind`` (``hamiltonian_kernel``) on ``like``'s dtype and device (None: the
    model's default SE)."""
    if kind == "se":
        return None
    return ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=n)).to(dtype=like.dtype, device=like.device)


def _stacked_inputs(t: Any, u: Any, m: int) -> Tensor | None:
    """The inputs ``(N, m)`` of all trajectories, stacked like the estimate's rows, after checking them against
    the trajectories of ``t`` (None without input)."""
    if u is None:
        if m:
            raise ValueError(f"`u`: the structure has m = {m} input(s) (G) but no inputs were given")
        return None
    ts, us = (list(v) if isinstance(v, (list, tuple)) else [v] for v in (t, u))
    rows = [len(v) for v in ts]
    if len(us) != len(ts) or any(len(uk) != r for uk, r in zip(us, rows)):
        raise ValueError(f"`u` must hold one ({m},) input per observation, trajectories of {rows} rows like "
                         f"`t`; got {[len(uk) for uk in us]} rows")
    U = torch.cat([torch.as_tensor(p, dtype=torch.float64).reshape(len(p), -1) for p in us])
    if U.shape[1] != m:
        raise ValueError(f"`u` must hold one ({m},) input per observation, ({sum(rows)}, {m}) in all; got {tuple(U.shape)}")
    if not bool(torch.isfinite(U).all()):
        raise ValueError("`u` has NaN/inf values")
    return U


def _values(structure: PHSStructure) -> dict[str, Tensor]:
    return {name: (p if c is None else c.transform(p)).detach().clone().reshape(-1) for name, p, c in structure_parameters(structure)}


def _disagreements(structure: PHSStructure, before: dict[str, Tensor], factor: float) -> list[str]:
    out, labels = [], entry_labels(structure)
    for name, value in _values(structure).items():
        label = labels.get(name, [f"{name}[{i}]" for i in range(value.numel())])
        for i, (v, b) in enumerate(zip(value.tolist(), before[name].tolist())):
            if b != 0 and not (1 / factor <= abs(v / b) <= factor):
                out.append(f"learnable structure entry {label[i]}: the GP fit ({v:.4g}) and the polynomial-H pre-fit "
                           f"({b:.4g}) differ by more than {factor:g}x: the data may not identify it (the GP prior on H, "
                           "not the data, decides)")
    return out
