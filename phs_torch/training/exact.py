r"""Type-II maximum likelihood for exact GP-PHS models.

The GP hyperparameters (signal variance, lengthscales, noise) and the learnable entries of J and R
maximise the exact log marginal likelihood

.. math::
    \log p(y \mid X, \theta) = -\tfrac12 y^\top K_y^{-1} y - \tfrac12 \log|K_y| - \tfrac{Nn}{2}\log 2\pi,

with L-BFGS (strong-Wolfe line search) by default, on Cholesky factors (never CG). The loss and
the closure are reusable as one optimisation step (e.g. inside a Lightning module).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Literal

import gpytorch
import torch
from linear_operator.utils.errors import NanError, NotPSDError
from torch import Tensor

from ..models import ExactPHSModel
from ..settings import exact_computations
from ..validation import check_int, check_positive
from .bounds import warn_at_bounds
from ..marginal import negative_log_marginal
from .optimizers import LBFGSMemory, best_of_starts, lbfgs, lbfgs_memory, warm_start_lbfgs
from .prefit import prefit_start
from .results import BestPoint, FitResult, warn_if_unmoved, warn_unexcited_gains

__all__ = ["exact_mll_loss", "fit_exact", "marginal_closure"]


def exact_mll_loss(model: ExactPHSModel, mll: gpytorch.mlls.ExactMarginalLogLikelihood | None = None, *,
                   fused: bool = True) -> Tensor:
    """Negative exact marginal log likelihood per observation (``N n`` of them), training mode.

    ``fused`` (default): from one Cholesky factorisation with the closed-form gradient
    (:mod:`phs_torch.marginal`; differentiable once). Otherwise, or with an ``mll`` given or
    priors registered on the model, gpytorch's ``ExactMarginalLogLikelihood`` (differentiable twice).
    """
    if fused and mll is None and not any(True for _ in model.named_priors()):
        y = model.train_targets
        return negative_log_marginal(model.training_covariance(), y) / y.numel() + 0.5 * math.log(2 * math.pi)
    mll = mll or gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
    with exact_computations():
        output = model(*model.train_inputs)
        return -mll(output, model.train_targets)


def marginal_closure(model: ExactPHSModel, zero_grad: Callable[[], None], backward: Callable[[Tensor], None],
                     loss_of: Callable[[ExactPHSModel], Tensor] = exact_mll_loss,
                     record: Callable[[Tensor], None] | None = None) -> Callable[[], Tensor]:
    """The optimizer closure of an exact fit (one for :func:`fit_exact` and the Lightning module): zero the
    gradients, evaluate ``loss_of(model)`` (non-finite losses and kernel matrices that lose positive
    definiteness become a ``FloatingPointError`` that says so, not a gpytorch stack trace), ``backward`` it,
    ``record`` it, return it."""

    def closure() -> Tensor:
        zero_grad()
        try:
            loss = loss_of(model)
        except (NanError, FloatingPointError) as err:  # NaN hyperparameters or kernel entries
            raise FloatingPointError("the marginal likelihood became non-finite (NaN kernel matrix); check the data scale") from err
        except NotPSDError as err:  # K_y lost positive definiteness (e.g. a noise driven to its floor)
            raise FloatingPointError("the training covariance K_y is not positive definite even with jitter") from err
        if not torch.isfinite(loss):
            raise FloatingPointError("the marginal likelihood became non-finite; check the data scale")
        backward(loss)
        if record is not None:
            record(loss)
        return loss

    return closure


def fit_exact(
    model: ExactPHSModel,
    *,
    optimizer: Literal["lbfgs", "adam"] = "lbfgs",
    max_iter: int = 200,
    lr: float | None = None,
    tolerance: float = 1e-9,
    starts: Sequence[Callable[[ExactPHSModel], None]] | None = None,
    progress: Callable[[int, float], None] | None = None,
    check_bounds: bool = True,
    start: Literal["given", "prefit"] = "prefit",
    objective: Callable[[ExactPHSModel], Tensor] | None = None,
    memory: LBFGSMemory | None = None,
) -> FitResult:
    """Fit the hyperparameters and the learnable J/R entries of ``model`` by the exact MLL.

    Args:
        optimizer: ``"lbfgs"`` (default; one ``step`` of up to ``max_iter`` iterations with a
            strong-Wolfe line search) or ``"adam"`` (``max_iter`` steps).
        lr: learning rate (default 1.0 for L-BFGS, 0.05 for Adam).
        tolerance: L-BFGS stops when the loss changes less than this between iterations.
        starts: several initialisations (multi-start): each callable sets initial values on the
            model as it was when ``fit_exact`` was called; every start is optimised and the one with
            the lowest final loss is kept. Default: one start from the current values.
        progress: called after every evaluation of the loss with ``(evaluation number, loss)``
            (a progress bar, log lines).
        check_bounds: warn about every learnable J/R/G entry that ended at a bound of its constraint
            (e.g. a damping at 0: :func:`~phs_torch.training.bounds.boundary_messages`).
        start: ``"prefit"`` (default): first set the learnable entries to the polynomial-H pre-fit of the
            model's own training data (:func:`~phs_torch.training.prefit.prefit_start`, milliseconds; it
            also warns about entries the data do not identify); ``"given"``: the structure's current
            values. Chosen on the generalisation suite: from the given starts a damping collapsed to its
            bound in 11 of 40 fits, from the pre-fit in none; on the magnet both reach the same optimum.
        objective: the loss to minimise, ``objective(model) -> ()`` in training mode (default
            :func:`exact_mll_loss`; e.g. :func:`~phs_torch.training.basis.basis_marginal_loss` with a basis).
        memory: L-BFGS curvature pairs to start the inverse-Hessian approximation from
            (:func:`~phs_torch.training.optimizers.warm_start_lbfgs`; e.g. the ``memory`` of a fit of the same
            model on fewer rows, whose loss per observation has about the same curvature); None: the first step
            is along the negative gradient (also when the pairs predict no decrease at the start, which stops a
            warm-started L-BFGS at its first evaluation).

    Returns:
        :class:`FitResult` of the best start (with the L-BFGS ``memory`` at its end). The model is left in eval
        mode.
    """
    if not isinstance(model, ExactPHSModel):
        raise TypeError(f"`model` must be an ExactPHSModel; got {type(model).__name__}")
    if optimizer not in ("lbfgs", "adam"):
        raise ValueError(f"`optimizer` must be 'lbfgs' or 'adam'; got {optimizer!r}")
    max_iter = check_int(max_iter, "max_iter")
    tolerance = check_positive(tolerance, "tolerance", allow_zero=True)
    if lr is not None:
        check_positive(lr, "lr")
    if memory is not None and (optimizer != "lbfgs" or not isinstance(memory, LBFGSMemory)):
        raise ValueError("`memory` must be an LBFGSMemory (a FitResult's memory) and takes optimizer='lbfgs'; got "
                         f"{type(memory).__name__} with optimizer={optimizer!r}")
    if start not in ("given", "prefit"):
        raise ValueError(f"`start` must be 'given' or 'prefit'; got {start!r}")
    warn_unexcited_gains(model.structure, model.train_u)
    if start == "prefit":
        prefit_start(model)
    if starts:
        result = best_of_starts(model, starts, lambda m: fit_exact(m, optimizer=optimizer, max_iter=max_iter, lr=lr,
                                                                   tolerance=tolerance, progress=progress,
                                                                   check_bounds=False, start="given", objective=objective,
                                                                   memory=memory))
        if check_bounds:
            warn_at_bounds(model.structure)
        return result
    loss_of = exact_mll_loss if objective is None else objective
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    best = BestPoint(params)
    losses = best.losses
    start = time.perf_counter()

    def record(loss: Tensor) -> None:
        best.record(loss)
        if progress is not None:
            progress(len(losses), losses[-1])

    closure = marginal_closure(model, lambda: opt.zero_grad(), lambda loss: loss.backward(), loss_of, record)

    try:
        if optimizer == "lbfgs":
            opt: torch.optim.Optimizer = lbfgs(params, max_iter=max_iter, tolerance=tolerance, lr=1.0 if lr is None else lr)
            if memory is not None:
                warm_start_lbfgs(opt, memory)
            opt.step(closure)
            if memory is not None and len(losses) == 1:  # the pairs predicted no decrease at the start: from -g
                opt = lbfgs(params, max_iter=max_iter, tolerance=tolerance, lr=1.0 if lr is None else lr)
                opt.step(closure)
        else:
            opt = torch.optim.Adam(params, lr=0.05 if lr is None else lr)
            for _ in range(max_iter):
                opt.step(closure)
    except FloatingPointError as err:
        if not losses:  # the start itself is not finite: nothing to keep
            raise
        # a step (e.g. a line-search trial) left the finite region: keep the best point evaluated so far
        best.restore(f"fit_exact: a step at evaluation {len(losses) + 1} made the marginal likelihood non-finite ({err})")
    warn_if_unmoved(losses, "fit_exact")
    if check_bounds:
        warn_at_bounds(model.structure)
    with torch.no_grad():
        final = float(loss_of(model.train()))
    model.eval()
    return FitResult(loss=final, losses=losses, evaluations=len(losses), seconds=time.perf_counter() - start,
                     memory=lbfgs_memory(opt) if optimizer == "lbfgs" else None)
