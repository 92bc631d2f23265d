r"""The collapsed (Titsias) bound of the sparse GP-PHS model, and full-data L-BFGS on it.

For a Gaussian likelihood the optimal :math:`q(v)` is known in closed form, and the ELBO at that
q is the collapsed bound (Titsias, 2009). With :math:`A = L^{-1} K_{uf}` (``(M, P)``, P = N n
outputs), :math:`\Sigma` the per-output noise (known derivative variances + learned noise) and
:math:`B = I + A \Sigma^{-1} A^\top`:

.. math::
    \mathcal{L} = \log N(y \mid 0, A^\top A + \Sigma)
      - \tfrac12 \sum_p \Sigma_p^{-1} \big(k_{pp} - \|a_p\|^2\big),
    \qquad S^\star = B^{-1}, \quad m^\star = B^{-1} A \Sigma^{-1} y,

computed by Woodbury in O(P M^2) time, accumulated over chunks of data. Deterministic, so L-BFGS
applies: this is the fast route when the data fit in memory (tens of thousands of points), and a
warm start for minibatch training on more. gpytorch's ``InducingPointKernel`` (SGPR) cannot be used:
it assumes inducing values of the observed function itself, not of H. With a
:class:`~phs_torch.noise.RegressionNoise` (learned per-row variances, AR(p) equation error) the
statistics are those of the whitened rows (:mod:`phs_torch.training.whitened`) and the noise is
learned with the rest. With a :class:`~phs_torch.noise.BandedNoise` (the banded errors-in-variables noise of
long trajectories, plus the likelihood's learned homoscedastic part) the rows are whitened point by point by its
block innovations filter (:func:`~phs_torch.training.whitened.banded_statistics`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import torch
from linear_operator.utils.errors import NanError, NotPSDError
from torch import Tensor
from torch.utils.data import TensorDataset

from ..data import PHSData
from ..likelihoods import learned_noise_covar
from ..models import VariationalPHSModel
from ..noise import BandedNoise, RegressionNoise
from ..validation import check_int, check_positive
from .optimizers import best_of_starts, lbfgs, split_variational_parameters
from .datasets import dataset_tensors
from .results import BestPoint, FitResult, warn_if_unmoved, warn_unexcited_gains
from .whitened import banded_statistics, whitened_statistics

__all__ = ["collapsed_bound", "collapsed_warm_start", "fit_collapsed", "set_optimal_variational_distribution",
           "trajectory_ids"]

#: data points per chunk when accumulating the bound (bounds the graph to chunk x M per chunk)
CHUNK = 4096


def _statistics(model: VariationalPHSModel, x: Tensor, y: Tensor, noise: Tensor, chunk: int) -> dict[str, Tensor]:
    """Sufficient statistics of the bound, summed over chunks of the data."""
    kernel = model.covar_module
    strategy = model.variational_strategy
    Z = strategy.inducing_points
    M = Z.shape[0]
    L = strategy.inducing_factor(Z)
    learned = learned_noise_covar(model.likelihood).noise.reshape(-1)[0]
    stats: dict[str, Tensor] = {"L": L}
    AiA = torch.zeros(M, M, dtype=Z.dtype, device=Z.device)
    Aiy = torch.zeros(M, dtype=Z.dtype, device=Z.device)
    yiy = logdet = trace = torch.zeros((), dtype=Z.dtype, device=Z.device)
    for xc, yc, nc in zip(torch.split(x, chunk), torch.split(y, chunk), torch.split(noise, chunk)):
        A = torch.linalg.solve_triangular(L, kernel.hamiltonian_cross_covariance(Z, xc), upper=False)  # (M, B n)
        sigma = nc.reshape(-1) + learned
        yv = yc.reshape(-1)
        As = A / sigma
        AiA = AiA + As @ A.T
        Aiy = Aiy + As @ yv
        yiy = yiy + (yv * yv / sigma).sum()
        logdet = logdet + sigma.log().sum()
        # K_ff's diagonal with the strategy's jitter, as gpytorch's predictive adds it
        kff = kernel.forward(xc, xc, diag=True) + strategy.jitter_val
        trace = trace + ((kff - A.pow(2).sum(0)) / sigma).sum()
    stats.update(AiA=AiA, Aiy=Aiy, yiy=yiy, logdet=logdet, trace=trace)
    return stats


def _bound(s: dict[str, Tensor], y: Tensor) -> Tensor:
    """The collapsed bound per output from :func:`_statistics`."""
    M, P = s["L"].shape[0], y.numel()
    B = torch.eye(M, dtype=y.dtype, device=y.device) + s["AiA"]
    LB = torch.linalg.cholesky(B)
    c = torch.linalg.solve_triangular(LB, s["Aiy"].unsqueeze(-1), upper=False).squeeze(-1)
    log_marginal = -0.5 * (s["yiy"] - c @ c + s["logdet"] + 2.0 * LB.diagonal().log().sum() + P * math.log(2 * math.pi))
    return (log_marginal - 0.5 * s["trace"]) / P


@torch.no_grad()
def _set_optimal_q(model: VariationalPHSModel, s: dict[str, Tensor]) -> None:
    """Set q(v) to the optimum for the statistics ``s`` of :func:`_statistics`."""
    M = s["L"].shape[0]
    B = torch.eye(M, dtype=s["AiA"].dtype, device=s["AiA"].device) + s["AiA"]
    S = torch.cholesky_inverse(torch.linalg.cholesky(B))
    S = 0.5 * (S + S.T)
    model.set_variational_distribution(S @ s["Aiy"], S)


def _noise_statistics(model: VariationalPHSModel, x: Tensor, y: Tensor, noise: Tensor | None, chunk: int,
                      regression_noise: RegressionNoise | None, trajectory: Tensor | None,
                      banded_noise: BandedNoise | None = None) -> dict[str, Tensor]:
    """The bound's statistics with the likelihood's noise, with a regression noise (whitened rows), or with a
    banded noise plus the likelihood's learned part (whitened points; the known ``noise`` is in the band)."""
    if banded_noise is not None:
        if regression_noise is not None:
            raise ValueError("`banded_noise` and `regression_noise` cannot be combined (each is the whole noise model)")
        if banded_noise.band.shape[0] != x.shape[0] or banded_noise.band.shape[-1] != model.n:
            raise ValueError(f"`banded_noise` is for {banded_noise.band.shape[0]} rows of {banded_noise.band.shape[-1]} "
                             f"outputs; the data have {x.shape[0]} rows of {model.n}")
        white = learned_noise_covar(model.likelihood).noise.reshape(-1)[0]
        return banded_statistics(model, x, y, banded_noise.band, banded_noise.position, 1.0, white, chunk)
    noise = torch.zeros_like(y) if noise is None else noise
    if regression_noise is None:
        return _statistics(model, x, y, noise, chunk)
    if regression_noise.n != model.n:
        raise ValueError(f"`regression_noise` has n = {regression_noise.n} rows; the model has n = {model.n}")
    ids = torch.zeros(x.shape[0], dtype=torch.long, device=x.device) if trajectory is None else trajectory
    return whitened_statistics(model, x, y, noise, regression_noise, ids, chunk)


def collapsed_bound(model: VariationalPHSModel, x: Tensor, y: Tensor, noise: Tensor | None = None,
                    chunk: int = CHUNK, *, regression_noise: RegressionNoise | None = None,
                    trajectory: Tensor | None = None, banded_noise: BandedNoise | None = None) -> Tensor:
    """The collapsed ELBO per output for states ``x (N, n)``, targets ``y (N, n)``, known noise
    variances ``noise (N, n)`` (default 0): differentiable in all hyperparameters and Z. With a
    ``regression_noise`` (and the rows' ``trajectory`` ids, default one trajectory) its learned rows and AR
    equation error replace the likelihood's noise (:mod:`phs_torch.training.whitened`); with a ``banded_noise``
    the noise is its covariance plus the likelihood's learned homoscedastic part."""
    return _bound(_noise_statistics(model, x, y, noise, chunk, regression_noise, trajectory, banded_noise), y)


@torch.no_grad()
def set_optimal_variational_distribution(model: VariationalPHSModel, x: Tensor, y: Tensor,
                                         noise: Tensor | None = None, chunk: int = CHUNK, *,
                                         regression_noise: RegressionNoise | None = None,
                                         trajectory: Tensor | None = None,
                                         banded_noise: BandedNoise | None = None) -> None:
    """Set q(v) to the optimum :math:`N(B^{-1} A \\Sigma^{-1} y, B^{-1})` for the current hyperparameters
    (and regression or banded noise, as in :func:`collapsed_bound`)."""
    _set_optimal_q(model, _noise_statistics(model, x, y, noise, chunk, regression_noise, trajectory, banded_noise))


def trajectory_ids(dataset: object, trajectory: Tensor | None, N: int, device: torch.device) -> Tensor:
    """The rows' trajectory ids: given, those of a :class:`~phs_torch.data.PHSData`, or one trajectory."""
    if trajectory is None and isinstance(dataset, PHSData) and dataset.estimate.trajectory.shape[0] == N:
        trajectory = dataset.estimate.trajectory
    if trajectory is None:
        return torch.zeros(N, dtype=torch.long, device=device)
    trajectory = torch.as_tensor(trajectory, dtype=torch.long, device=device)
    if trajectory.shape != (N,):
        raise ValueError(f"`trajectory` must have shape ({N},) (one id per row); got {tuple(trajectory.shape)}")
    return trajectory


def fit_collapsed(model: VariationalPHSModel, dataset: TensorDataset | PHSData, *, max_iter: int = 200,
                  tolerance: float = 1e-9, chunk: int = CHUNK,
                  starts: Sequence[Callable[[VariationalPHSModel], None]] | None = None,
                  regression_noise: RegressionNoise | None = None, trajectory: Tensor | None = None,
                  banded_noise: BandedNoise | None = None) -> FitResult:
    """Maximise the collapsed bound over kernel hyperparameters, J/R entries, noise and Z with
    L-BFGS (full data, deterministic), then set q(v) to its optimum.

    Args:
        dataset: rows ``(x, dx, u, noise)`` as from :func:`phs_torch.data.as_dataset`, or the
            :class:`~phs_torch.data.PHSData` itself.
        starts: several initialisations (multi-start, as in :func:`~phs_torch.fit_exact`): each
            callable sets initial values on the model as it was at the call; the start with the
            highest final bound is kept. Default: one start from the current values.
        regression_noise: a :class:`~phs_torch.noise.RegressionNoise` (learned per-row variances,
            AR(p) equation error) instead of the likelihood's homoscedastic noise: the bound of the
            whitened rows, its parameters fitted with the rest (the dataset's noise column is its
            known part). Needs the rows in time order within each trajectory.
        trajectory: ``(N,)`` trajectory id of each row (for ``regression_noise``); default those of a
            ``PHSData``, else one trajectory.
        banded_noise: a :class:`~phs_torch.noise.BandedNoise` (the banded errors-in-variables noise of the rows,
            e.g. from the one recipe) plus the likelihood's learned homoscedastic part, instead of the known
            variances plus that part.

    Returns:
        :class:`FitResult` with ``loss`` the negative final bound per output; the model is left in
        eval mode.
    """
    if not isinstance(model, VariationalPHSModel):
        raise TypeError(f"`model` must be a VariationalPHSModel; got {type(model).__name__}")
    max_iter = check_int(max_iter, "max_iter")
    tolerance = check_positive(tolerance, "tolerance", allow_zero=True)
    chunk = check_int(chunk, "chunk")
    if regression_noise is not None and not isinstance(regression_noise, RegressionNoise):
        raise TypeError(f"`regression_noise` must be a RegressionNoise; got {type(regression_noise).__name__}")
    if banded_noise is not None and not isinstance(banded_noise, BandedNoise):
        raise TypeError(f"`banded_noise` must be a BandedNoise; got {type(banded_noise).__name__}")
    if starts and (regression_noise is not None or banded_noise is not None):
        raise ValueError("`starts` and `regression_noise` cannot be combined (a start would not reset the noise); "
                         "call fit_collapsed once per start")
    if starts:
        return best_of_starts(model, starts, lambda m: fit_collapsed(m, dataset, max_iter=max_iter,
                                                                     tolerance=tolerance, chunk=chunk))
    x, dx, u, noise = dataset_tensors(dataset, model.n)
    warn_unexcited_gains(model.structure, u)
    _, params = split_variational_parameters(model)
    ids = None
    if regression_noise is not None:  # its learned part replaces the likelihood's noise
        regression_noise.to(x)
        ids = trajectory_ids(dataset, trajectory, x.shape[0], x.device)
        likelihood = {id(p) for p in model.likelihood.parameters()}
        params = [p for p in params if id(p) not in likelihood] + [p for p in regression_noise.parameters()
                                                                      if p.requires_grad]
    opt = lbfgs(params, max_iter=max_iter, tolerance=tolerance)
    best = BestPoint(params)
    losses = best.losses
    model.train()
    start = time.perf_counter()

    def closure() -> Tensor:
        opt.zero_grad()
        loss = -collapsed_bound(model, x, model.regression_targets(x, dx, u), noise, chunk,
                                regression_noise=regression_noise, trajectory=ids, banded_noise=banded_noise)
        if not torch.isfinite(loss):
            raise FloatingPointError("the collapsed bound became non-finite; check the data scale")
        loss.backward()
        best.record(loss)
        return loss

    try:
        opt.step(closure)
    except (FloatingPointError, NotPSDError, NanError) as err:
        if not losses:  # the start itself fails: nothing to keep
            raise
        # a line-search trial left the region where K_uu (or the noise) is positive definite: keep the best point
        best.restore(f"fit_collapsed: a step at evaluation {len(losses) + 1} failed ({type(err).__name__}: {err})")
    warn_if_unmoved(losses, "fit_collapsed")
    with torch.no_grad():  # one pass over the data gives both q(v) and the final bound (it does not depend on q)
        y = model.regression_targets(x, dx, u)
        stats = _noise_statistics(model, x, y, noise, chunk, regression_noise, ids, banded_noise)
        _set_optimal_q(model, stats)
        final = -float(_bound(stats, y))
    model.eval()
    return FitResult(loss=final, losses=losses, evaluations=len(losses), seconds=time.perf_counter() - start)


def collapsed_warm_start(model: VariationalPHSModel, dataset: TensorDataset, num_points: int, *, seed: int = 0,
                         max_iter: int = 100, starts: Sequence[Callable[[VariationalPHSModel], None]] | None = None,
                         name: str = "num_points") -> FitResult:
    """Start for minibatch ELBO training: :func:`fit_collapsed` on a random subset of
    ``min(num_points, N)`` rows of ``dataset`` (rows ``(x, dx, u, noise)``; drawn by a ``torch.Generator``
    seeded with ``seed``, so every DDP rank draws the same subset; ``starts`` as in :func:`fit_collapsed`),
    then q(v) at its optimum for all N rows. ``name`` is the argument named in errors.

    Minibatch ELBO steps alone converge slowly from a poor start (the signal variance may have to move
    by orders of magnitude from its data-based initial value).
    """
    check_int(num_points, name)
    x, dx, u, noise = dataset_tensors(dataset, model.n)
    was_training = model.training
    idx = torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(seed))[:num_points].to(x.device)
    result = fit_collapsed(model, TensorDataset(x[idx], dx[idx], u[idx], noise[idx]), max_iter=max_iter, starts=starts)
    with torch.no_grad():
        set_optimal_variational_distribution(model, x, model.regression_targets(x, dx, u), noise)
    model.train(was_training)  # fit_collapsed leaves it in eval mode; a caller's Trainer may not reset it
    return result
