r"""Identification of a port-Hamiltonian system from noisy trajectories: the one recipe from Python.

:func:`identify` runs the steps of :mod:`phs_torch.training.recipe` (the Lightning module
:class:`~phs_torch.lightning.ExactPHSLightningModule` runs the same functions): derivatives with their joint
error model, standardised units kept on the model as its transform, the polynomial-H pre-fit start with its
identifiability warnings, the errors-in-variables noise with a first fit on a thinned subset and the fit on all
rows, and the bound and disagreement warnings. Every default was chosen by measurement on the generalisation
suite (``experiments/generalisation.py``).

``model="variational"`` runs the same steps for large data: the time-GP's error model kept within a band of
lags (windows of ``window`` points, :func:`~phs_torch.derivatives.estimate_with_error_model`), the same
standardisation, pre-fit and first exact fit on a thinned subset, then a
:class:`~phs_torch.models.VariationalPHSModel` with ``num_inducing`` inducing values of H, fitted by the
collapsed bound (:func:`~phs_torch.training.fit_collapsed`) with the banded errors-in-variables noise
(:mod:`phs_torch.noise.banded`), in O(N) time and memory; q(v) is then widened so that the drift's posterior
covers the time-GP's smoothing bias where the states carry it, which the banded error model takes as averaging
out over a long trajectory (:func:`cover_smoothing_bias`; the mean widening of the drift's variance in
``info["bias_inflation"]``).
"""

from __future__ import annotations

import copy
import time
import warnings
from collections.abc import Callable
from typing import Any, Literal

import torch
from torch import Tensor

from ..derivatives import TIME_KERNELS, TimeKernel, estimate_derivatives_matern, estimate_with_error_model
from ..kernels import RadialKind
from torch.utils.data import TensorDataset

from ..models import VariationalPHSModel
from ..noise import BandedNoise
from ..structure import PHSStructure
from ..validation import check_int, check_positive
from .basis import condition_on_basis
from .bounds import warn_at_bounds
from .collapsed import collapsed_bound, fit_collapsed, set_optimal_variational_distribution
from .exact import fit_exact
from .identification import Identification
from .optimizers import best_of_starts
from .recipe import (
    NOISE_MODELS,
    NoiseModel,
    RecipeProblem,
    attach_basis_prior,
    basis_prior,
    coarse_fit,
    entry_disagreements,
    entry_values,
    final_tolerance,
    recipe_model,
    standardised_problem,
    start_entries,
    variational_recipe_model,
)

__all__ = ["Identification", "identify"]  # (Identification lives in .identification)


def identify(t: Any, x: Any, structure: PHSStructure, u: Any = None, *, degree: int = 4, coarse_points: int = 150,
             max_iter: int = 200, tolerance: float = 1e-9, tolerance_nats: float | None = None, warn_rel_std: float = 0.25, disagreement: float = 3.0,
             time_kernel: TimeKernel = "matern52", noise: NoiseModel = "errors_in_variables", start: Literal["prefit", "given"] = "prefit",
             iterate: bool = True, basis_degree: int | None = None, basis_variance: float = 1e4,
             learn_basis_variance: bool = False, noise_scale: Literal["fixed", "learned"] = "fixed",
             hamiltonian_kernel: RadialKind = "se", dx: Any = None, dx_var: Any = None,
             hamiltonian_mean: Any = None, model: Literal["exact", "variational"] = "exact", num_inducing: int = 256,
             window: int = 256, band: int | None = None, progress: Callable[[str], None] | None = None) -> Identification:
    """Identify H and the learnable entries of ``structure`` from trajectories (see the module doc).

    Args:
        t: times, ``(N,)`` or a list of ``(N_k,)`` (one per trajectory).
        x: noisy states, ``(N, n)`` or a list of ``(N_k, n)``.
        structure: the known and learnable structure; fitted in place (read its entries after).
        u: inputs at the observation times, ``(N, m)`` or a list of ``(N_k, m)``; None without input.
        degree: polynomial degree of the pre-fit's H.
        coarse_points: rows of the first fit (whose vector field's Jacobian enters the noise).
        max_iter, tolerance: L-BFGS budget and stopping tolerance (of the loss per observation) of each fit.
        tolerance_nats: None (default): the exact fit on all rows starts from the first fit's values alone and runs
            to ``tolerance``. A number: it also starts from the first fit's L-BFGS curvature pairs and stops once an
            iteration changes the total log marginal likelihood by less than this many nats
            (:func:`~phs_torch.training.recipe.final_tolerance`): fewer evaluations and a higher likelihood on the
            magnet, but along a ridge of the likelihood (signal variance and lengthscales growing together) it climbs
            further, and on the generalisation suite the pendulum's extrapolation outside its training states got
            worse with it (docs/benchmarks.md), so it is not the default.
        warn_rel_std: warn about entries whose pre-fit relative standard error exceeds this.
        disagreement: warn when the GP fit and the pre-fit of an entry differ by more than this factor.
        dx, dx_var: measured derivatives (like ``x``; ``G(x) u`` not subtracted) and their variances (None: exact,
            a scalar, or like ``x``), instead of the time-GP's (:func:`~phs_torch.derivatives.measured_derivatives`).
            The states then enter as measured, and the noise is the variances (diagonal) plus the learned i.i.d.
            part: ``time_kernel``, ``noise`` and ``iterate`` do not apply.
        model: ``"exact"`` (the exact GP, up to a few thousand rows) or ``"variational"`` (large data, see the
            module doc; no basis prior).
        num_inducing: inducing values of H of the variational model (k-means centres of the smoothed states).
        window, band: the variational model's time-GP windows (points) and error-model band (lags; default 3
            time-GP lengthscales, clamped to [4, 16]).

        hamiltonian_mean: a known part of the energy, a torch function of the data's states ``(..., n) -> (...)``
            (grey-box): the GP's prior mean, so that the GP learns the residual energy H - H_known and every
            prediction and sample adds H_known back. None (default): a zero mean.

    The levers of the recipe (each measured on the generalisation suite, which chose the defaults; docs/generalisation.md):
        time_kernel: ``"matern52"`` (default), ``"matern72"`` (smoother: derivative variances less
            conservative, bands narrower) or ``"se"`` (the SE time-GP of
            :func:`~phs_torch.derivatives.estimate_derivatives`).
        noise: ``"errors_in_variables"`` (the joint error model with the vector field's Jacobian),
            ``"derivatives"`` (the dense derivative covariance ``C_dd`` alone) or ``"diagonal"`` (the
            derivatives' marginal variances), each plus a learned i.i.d. part.
        noise_scale: ``"fixed"`` (the error model's covariance as it is) or ``"learned"`` (times a scale that
            the marginal likelihood learns; on the generalisation suite it shrinks the scale well below 1 and
            the bands then under-cover, inside and outside the training region, docs/generalisation.md: the GP
            prior's bias in H is not in the error model).
        start: ``"prefit"`` (the polynomial-H pre-fit sets the learnable entries) or ``"given"`` (the
            structure's own values; the pre-fit still runs for its warnings and Jacobian).
        iterate: take the noise's Jacobian from the first GP fit (True) or from the pre-fit (False).
        hamiltonian_kernel: the GP prior's kernel of H: ``"se"`` (default) or ``"matern52"`` (a rougher prior,
            closed form, :mod:`~phs_torch.kernels.closed_form`: entries, H and rollouts; no sample paths, and on the
            generalisation suite its posterior mean extrapolates worse, docs/generalisation.md).
        basis_degree: None (default): H is the GP alone. An integer d: H is a polynomial of degree d with
            Gaussian weights plus the GP (:mod:`~phs_torch.training.basis`, Rasmussen & Williams 2006,
            Sec. 2.7); both fits maximise its marginal likelihood and the samples draw the weights from
            their posterior, so the bands widen like the polynomial outside the training states. For
            polynomial energies (springs, Duffing-type stiffness); on bounded or periodic potentials
            (a pendulum) the extrapolated polynomial can be unbounded below and trajectories diverge
            (measured on the generalisation suite, docs/generalisation.md).
        basis_variance: the prior variance of the basis weights (standardised units; default 1e4, the
            vague limit): their value, or the start of the learned ones with ``learn_basis_variance``
            (one per degree, by the marginal likelihood).
        progress: called with one line after each stage (derivatives, pre-fit, coarse fit, final fit), saying
            what was done and its seconds (a command's progress lines); None: silent.
    """
    began = time.perf_counter()
    stage = [began]

    def done(line: str) -> None:
        if progress is not None:
            now = time.perf_counter()
            progress(f"{line} ({now - stage[0]:.1f} s)")
            stage[0] = now

    coarse_points = check_int(coarse_points, "coarse_points", minimum=10)
    if tolerance_nats is not None:
        tolerance_nats = check_positive(tolerance_nats, "tolerance_nats", allow_zero=True)
    if time_kernel not in TIME_KERNELS:
        raise ValueError(f"`time_kernel` must be 'matern52', 'matern72' or 'se'; got {time_kernel!r}")
    if noise not in NOISE_MODELS:
        raise ValueError(f"`noise` must be 'errors_in_variables', 'derivatives' or 'diagonal'; got {noise!r}")
    if hamiltonian_kernel not in ("se", "matern52"):
        raise ValueError(f"`hamiltonian_kernel` must be 'se' or 'matern52'; got {hamiltonian_kernel!r}")
    if noise_scale not in ("fixed", "learned"):
        raise ValueError(f"`noise_scale` must be 'fixed' or 'learned'; got {noise_scale!r}")
    if start not in ("prefit", "given"):
        raise ValueError(f"`start` must be 'prefit' or 'given'; got {start!r}")
    if model not in ("exact", "variational"):
        raise ValueError(f"`model` must be 'exact' or 'variational'; got {model!r}")
    variational = model == "variational"
    if variational:
        num_inducing = check_int(num_inducing, "num_inducing")
        if basis_degree is not None:
            raise ValueError("`basis_degree`: the variational model takes no basis prior (use model='exact')")
        if noise_scale != "fixed":
            raise ValueError("`noise_scale`: the variational model keeps the error model's covariance fixed")
        if time_kernel == "se" and dx is None:
            raise ValueError("`time_kernel`: the variational model's banded error model needs a Matern time kernel")
    if basis_degree is not None:
        basis_degree = check_int(basis_degree, "basis_degree")
    basis_variance = check_positive(basis_variance, "basis_variance")
    if hamiltonian_mean is not None and (not callable(hamiltonian_mean) or basis_degree is not None):
        raise ValueError("`hamiltonian_mean` must be a torch function of the states (..., n) -> (...), and it takes the "
                         "place of the basis functions (`basis_degree` must be None with it)")
    U = _stacked_inputs(t, u, structure.m)  # checked before the (seconds-long) derivative estimation
    info: dict[str, Any] = {  # the settings a checkpoint keeps as its module's hyperparameters, the inputs' range
        "options": dict(max_iter=max_iter, tolerance=tolerance, tolerance_nats=tolerance_nats, start=start, noise=noise, coarse_points=coarse_points,
                        degree=degree, warn_rel_std=warn_rel_std, disagreement=disagreement, window=window, band=band,
                        time_kernel=time_kernel, hamiltonian_kernel=hamiltonian_kernel, model=model,
                        noise_scale=noise_scale, iterate=iterate, basis_degree=basis_degree,
                        basis_variance=basis_variance, learn_basis_variance=learn_basis_variance),
        "input_range": None if U is None else {"low": U.amin(0).tolist(), "high": U.amax(0).tolist()},
    }
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        estimate, joint = estimate_with_error_model(t, x, time_kernel=time_kernel, dx=dx, dx_var=dx_var,
                                                    window=window if variational else None, band=band)
        problem = standardised_problem(estimate, joint, U, structure, noise)
        info["t_derivatives"] = time.perf_counter() - began
        done(f"derivatives and their error model: {time_kernel} time-GP on {problem.num_points} points")
        prefit = start_entries(problem, structure, degree=degree, warn_rel_std=warn_rel_std, start=start)
        messages = list(prefit.warnings)
        prefit_values = entry_values(structure)
        prefit_state = copy.deepcopy(structure.state_dict())
        done(f"start of the learnable entries: {'polynomial-H pre-fit' if start == 'prefit' else 'as given'}")
        prior = basis_prior(problem, basis_degree, basis_variance, learn_basis_variance)
        options = dict(noise_scale=noise_scale, hamiltonian_kernel=hamiltonian_kernel, hamiltonian_mean=hamiltonian_mean)
        state, jacobian, evaluations, memory = coarse_fit(problem, structure, prefit.jacobian, coarse_points=coarse_points,
                                                  max_iter=max_iter, tolerance=tolerance, prior=prior, iterate=iterate,
                                                  **options)
        done(f"coarse fit on {min(coarse_points, problem.num_points)} points: {evaluations} evaluations")
        if variational:
            fitted, banded = variational_recipe_model(problem, structure, jacobian, state, num_inducing=num_inducing,
                                                      hamiltonian_kernel=hamiltonian_kernel,
                                                      hamiltonian_mean=hamiltonian_mean)
            U_rows = problem.U if problem.U is not None else problem.X.new_zeros(problem.num_points, 0)
            rows = TensorDataset(problem.X, problem.DX, U_rows, torch.zeros_like(problem.X))
            fit = _collapsed_from_two_starts(fitted, structure, rows, banded, prefit_state, prefit_values,
                                             disagreement, max_iter=max_iter, tolerance=tolerance)
            warn_at_bounds(fitted.structure)
            bound = _total_bound(fitted, problem, banded)
            if dx is None:  # (measured derivatives carry no smoothing bias)
                info["bias_inflation"] = cover_smoothing_bias(fitted, problem, banded, time_kernel, window)
        else:
            fitted = recipe_model(problem, structure, jacobian, **options)
            objective = attach_basis_prior(fitted, prior)
            fitted.load_state_dict(state, strict=False)
            fit = fit_exact(fitted, max_iter=max_iter, start="given", objective=objective,
                            memory=None if tolerance_nats is None else memory,
                            tolerance=final_tolerance(tolerance, tolerance_nats, fitted.train_targets.numel()))
        if prior is not None:
            condition_on_basis(fitted, prior)
            del fitted.basis_prior  # the fitted variances live on in the weights' posterior covariance
            info["basis_variances"] = prior.variances().detach().tolist()
        info.update(evaluations=evaluations + fit.evaluations, loss=fit.loss, t_prefit=prefit.seconds)
        done(f"{'collapsed-bound' if variational else 'marginal-likelihood'} fit on all {problem.num_points} points: "
             f"{fit.evaluations} evaluations, loss {fit.loss:.6g}")
        messages += entry_disagreements(structure, prefit_values, disagreement)  # (fit_exact warned about bounds)
    messages = [str(w.message) for w in caught] + messages
    for message in dict.fromkeys(messages):
        warnings.warn(message, UserWarning, stacklevel=2)
    return Identification(fitted, structure, problem.standardisation, estimate, list(dict.fromkeys(messages)),
                          time.perf_counter() - began, info, objective=bound if variational else None)


def _collapsed_from_two_starts(model: VariationalPHSModel, structure: PHSStructure, rows: TensorDataset,
                               noise: BandedNoise,
                               prefit_state: dict[str, Tensor], prefit_values: dict[str, Tensor], factor: float,
                               **options: Any) -> Any:
    """The variational model's collapsed fit (:func:`fit_collapsed` with the banded ``noise``) from the coarse fit's
    entries; when an entry then differs from the pre-fit's by more than ``factor`` (the coarse fit, on few rows of
    long trajectories, can leave an entry at a bound where its gradient vanishes), also from the pre-fit's entries
    (``prefit_state`` of ``structure``, the model's entries in place), keeping the start with the higher bound (as
    ``fit_exact``'s starts do)."""
    initial = copy.deepcopy(model.state_dict())
    fit = fit_collapsed(model, rows, banded_noise=noise, **options)
    if not entry_disagreements(structure, prefit_values, factor):
        return fit
    first = (fit, copy.deepcopy(model.state_dict()))
    model.load_state_dict(initial)
    try:  # (the start mechanism of every fit; it skips a start that breaks down numerically)
        fit = best_of_starts(model, [lambda m: structure.load_state_dict(prefit_state)],
                             lambda m: fit_collapsed(m, rows, banded_noise=noise, **options))
    except FloatingPointError:  # (raised when its one start broke down)
        fit = None
    if fit is None or not fit.loss < first[0].loss:
        model.load_state_dict(first[1])
        return first[0]
    return fit


#: rows at which :func:`cover_smoothing_bias` compares the drift's posterior with the bias's shift (evenly spaced)
_BIAS_ROWS = 20_000


def cover_smoothing_bias(model: VariationalPHSModel, problem: RecipeProblem, noise: BandedNoise,
                          time_kernel: TimeKernel, window: int) -> float:
    r"""Widen q(v) of the fitted ``model`` so that its drift posterior covers the time-GP's smoothing bias where
    the states carry it; returns the mean widening :math:`\kappa \ge 1` of the drift's variance at the rows.

    The time-GP's posterior mean is a linear smoother S of the noisy states, so its derivatives carry the bias
    :math:`b = D S x - \dot x` besides the error its posterior covariance (the error model) describes. The bias is
    a function of the trajectory's local shape, so it recurs each time a long trajectory passes the same states,
    while the banded error model takes errors more than w lags apart as independent: the drift's posterior
    contracts like :math:`1/\sqrt N` and the bias stays (``experiments/variational_long_errors.py``). The bias is
    estimated by the plug-in of twicing (Tukey 1977), the estimator with the same hyperparameters applied to its
    own smoothed states, :math:`\hat b_1 = D S (S - I) x`, whose mean :math:`D S (S - I) x_\mathrm{true}` differs
    from b by :math:`D (S - I)^2 x_\mathrm{true}`; twicing the plug-in itself,
    :math:`\hat b = 2 \hat b_1 - \hat b_2` with :math:`\hat b_2 = D S (S - I) S x` (the estimator applied once
    more), has the mean :math:`D (S - I)(I - (I - S)^2) x_\mathrm{true}`, short by a term of third order in
    :math:`I - S` (standardised like the derivatives, ``(N, n)``). q(v) ``N(m, C)`` (whitened, ``(M,)``,
    ``(M, M)``) at its optimum for the targets :math:`y - \hat b` has the mean :math:`m + \Delta m`; the drift's
    posterior mean is linear in m, so :math:`\Delta m` shifts it by the bias's image
    :math:`\delta(x) = A(x)\, \Delta m` ``(n,)`` at every state x. The bias's sign and size are
    uncertain as far as the data go (the plug-in is one estimate of it), so q(v) keeps its mean and takes the
    shift as one more direction of its uncertainty, a rank-one term,

    .. math::
        C \to C + \Delta m\, \Delta m^\top, \qquad
        \mathrm{var}\, f(x) \to v(x) + \delta(x)^2 \quad (\text{each component}),

    so that the drift's posterior variance at each state is its mean squared error there, variance plus squared
    bias: larger along the states and components where the bias is (as a heteroscedastic error model would have
    it, Goldberg, Williams & Bishop 1998), not one factor for all. H's samples move along the bias's shift with a
    standard normal weight. The returned :math:`\kappa = 1 + \sum_{t,i} \delta_{t,i}^2 / \sum_{t,i} v_{t,i}`
    (at most :data:`_BIAS_ROWS` rows, evenly spaced) summarises it. Second-order (position-only) estimates keep
    q(v) as fitted (``kappa = 1``)."""
    estimate = problem.estimate
    if estimate.order != 1 or not all(estimate.hyperparameters):
        return 1.0
    times = estimate.split(estimate.t)
    smoothed = [estimate]  # the estimator applied to the data, to its smoothed states, to theirs
    for _ in range(2):
        again, _ = estimate_derivatives_matern(times, smoothed[-1].split(smoothed[-1].x_smooth), kind=time_kernel,
                                               window=window, band=noise.band.shape[1] - 1,
                                               hyperparameters=estimate.hyperparameters)
        smoothed.append(again)
    X = problem.X.to(model.inducing_points)
    DX, U = problem.DX.to(X), None if problem.U is None else problem.U.to(X)
    first, second = (smoothed[k + 1].dx.to(X) - smoothed[k].dx.to(X) for k in range(2))
    bias = problem.standardisation.derivatives(2 * first - second)
    rows = torch.linspace(0, X.shape[0] - 1, min(X.shape[0], _BIAS_ROWS), device=X.device).round().long()
    q = model.variational_strategy.variational_distribution
    mean, covariance = q.mean.detach().clone(), q.covariance_matrix.detach().clone()
    training = model.training
    with torch.no_grad():
        model.eval()
        drift, variance = model._model_derivative(X[rows], None, True)
        y = model.regression_targets(X, DX, U)
        set_optimal_variational_distribution(model, X, y - bias, banded_noise=noise)
        shift = model.variational_strategy.variational_distribution.mean.detach() - mean  # (M,)
        model.set_variational_distribution(mean, covariance + shift[:, None] * shift[None, :])
        model.eval()
        widened = model._model_derivative(X[rows], None, True)[1]
        kappa = float(widened.sum() / variance.sum().clamp_min(1e-300))
    model.train(training)
    return kappa


def _total_bound(model: VariationalPHSModel, problem: RecipeProblem, noise: BandedNoise) -> Callable[[], Tensor]:
    """The variational model's total negative collapsed bound on the problem's rows (its Laplace objective)."""
    X, DX = problem.X, problem.DX

    def objective() -> Tensor:
        return -collapsed_bound(model, X, model.regression_targets(X, DX, problem.U), banded_noise=noise) * X.numel()

    return objective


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
