r"""Minibatch ELBO training of the sparse variational GP-PHS model.

One step on a minibatch of B states: :math:`-\mathrm{ELBO}/(N n)` (see
:mod:`phs_torch.models.variational`) with per-output noise variances (the derivative estimator's,
plus the likelihood's learned homoscedastic part). NGD on q(v) and Adam on the rest
(:mod:`phs_torch.training.optimizers`); the loop stops at ``epochs`` or optionally earlier when the
epoch-mean loss improves by less than ``tolerance`` for ``patience`` epochs. The Adam learning rate
follows a cosine schedule over all steps by default: with a constant rate the noise-driven random walk
of the minibatch gradients leaves r and the noise unconverged.

With the one recipe's banded errors-in-variables noise (:class:`~phs_torch.noise.BandedNoise`) a minibatch is a
contiguous block of rows, whitened point by point (:func:`~phs_torch.training.whitened.banded_rows`): with
:math:`q(v) = N(m, S)` (whitened inducing values, :math:`f \approx A^\top v`) the expected log-likelihood of
point t is

.. math::
    -\tfrac12\Big[n \log 2\pi + \log|D_t| + \|\tilde y_t - \tilde a_t^\top m\|^2
    + \mathrm{tr}(\tilde a_t^\top S\, \tilde a_t) + \mathrm{tr}\,\tilde K_t - \|\tilde a_t\|^2\Big],

summed over the block, scaled by N / B and less the KL divergence (:func:`banded_elbo_loss`); at the optimal q it
equals the collapsed bound.
"""

from __future__ import annotations

import math
import time
from typing import Literal

import gpytorch
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from ..likelihoods import KnownNoiseGaussianLikelihood, learned_noise_covar
from ..models import VariationalPHSModel
from ..noise import BandedNoise
from ..validation import check_int, check_positive
from .collapsed import collapsed_warm_start
from .datasets import as_training_dataset, dataset_tensors
from .optimizers import VARIATIONAL_DEFAULTS, variational_optimizers
from .results import VariationalFitResult
from .whitened import banded_rows

__all__ = ["banded_elbo_loss", "fit_variational", "variational_elbo_loss"]


def variational_elbo_loss(
    model: VariationalPHSModel,
    mll: gpytorch.mlls.VariationalELBO,
    x: Tensor,
    y: Tensor,
    noise: Tensor | None = None,
) -> Tensor:
    """Negative ELBO per output on a minibatch: states ``x (B, n)``, targets ``y (B, n)``, known
    noise variances ``noise (B, n)`` (used when the likelihood is a ``KnownNoiseGaussianLikelihood``)."""
    output = model(x)
    kwargs = {}
    if isinstance(model.likelihood, KnownNoiseGaussianLikelihood) and noise is not None:
        kwargs["known_noise"] = noise.reshape(-1)
    return -mll(output, y.reshape(-1), **kwargs)


def banded_elbo_loss(model: VariationalPHSModel, x: Tensor, y: Tensor, noise: BandedNoise, rows: Tensor,
                     num_data: int | None = None) -> Tensor:
    """Negative ELBO per output with the banded noise (see the module doc) estimated on the minibatch ``rows (B,)``
    (contiguous rows are cheapest: they share their predecessors) of the rows ``x, y (R, n)`` of ``noise``
    (``num_data``: the N rows of the whole data, default R); the noise's learned homoscedastic part is the
    likelihood's."""
    strategy = model.variational_strategy
    strategy._clear_cache()  # (as gpytorch's strategy does per training call: its memoised terms hold a graph)
    Z = strategy.inducing_points
    L = strategy.inducing_factor(Z)
    white = learned_noise_covar(model.likelihood).noise.reshape(-1)[0]
    r = banded_rows(model, L, x, y, noise.band, noise.position, 1.0, white, rows)
    q = strategy.variational_distribution
    m, S = q.mean, q.covariance_matrix  # (M,), (M, M): whitened inducing values
    A = r.A  # (M, B, n)
    residual = r.y - torch.einsum("mbi,m->bi", A, m)
    spread = (A * torch.einsum("kl,lbi->kbi", S, A)).sum(0)  # (B, n): a^T S a per output
    B, n = r.y.shape
    expected = -0.5 * (n * math.log(2 * math.pi) * B + r.logdet.sum() + residual.square().sum() + spread.sum()
                       + r.prior.sum() - A.square().sum())
    N = x.shape[0] if num_data is None else num_data
    return -(expected * (N / B) - strategy.kl_divergence()) / (N * n)


def fit_variational(
    model: VariationalPHSModel,
    dataset: Dataset,
    *,
    epochs: int = 50,
    batch_size: int = 1024,
    lr: float = VARIATIONAL_DEFAULTS.lr,
    natural_lr: float | None = None,
    schedule: Literal["cosine", "constant"] = VARIATIONAL_DEFAULTS.schedule,  # type: ignore[assignment]
    tolerance: float | None = None,
    patience: int = 10,
    seed: int = 0,
    warm_start_points: int | None = VARIATIONAL_DEFAULTS.warm_start_points,
    verbose: bool = False,
    banded_noise: BandedNoise | None = None,
) -> VariationalFitResult:
    """Train all parameters (kernel, J/R entries, inducing points, q(v), noise) with Adam on minibatches.

    Args:
        dataset: a :class:`~phs_torch.data.PHSData` or its :func:`~phs_torch.data.as_dataset` (rows
            ``(x, dx, u, noise)``).
        epochs: maximum number of passes over the data.
        lr: Adam learning rate (all parameters, or all but q(v) with natural gradients).
        natural_lr: natural-gradient step for q(v) when the model uses ``variational_distribution="natural"``
            (default 1.0 for full batches, where one step gives the optimal q for the current
            hyperparameters, else ``VARIATIONAL_DEFAULTS.natural_lr``).
        schedule: ``"cosine"`` annealing of the Adam rate to 0 over all steps, or ``"constant"``.
        tolerance, patience: if ``tolerance`` is given, stop when the epoch-mean loss improved by less
            than it (absolute, per output) over the last ``patience`` epochs.
        warm_start_points: first fit hyperparameters, J/R and Z by L-BFGS on the collapsed bound of a
            random subset of this many points (:func:`~phs_torch.training.fit_collapsed`) and set q(v)
            to its optimum for the whole data set; the minibatch epochs then refine. None: no warm
            start (minibatch ELBO training alone converges slowly from a poor start).
        banded_noise: the one recipe's banded noise of the rows (:class:`~phs_torch.noise.BandedNoise`; the dataset's
            noise column is then not used): minibatches are contiguous blocks of ``batch_size`` rows in a random
            order, their loss :func:`banded_elbo_loss`; no warm start (start from the collapsed fit of a subset).
    """
    if not isinstance(model, VariationalPHSModel):
        raise TypeError(f"`model` must be a VariationalPHSModel; got {type(model).__name__}")
    dataset = as_training_dataset(dataset)
    dataset_tensors(dataset, model.n)  # shapes checked before any work
    epochs, batch_size = check_int(epochs, "epochs"), check_int(batch_size, "batch_size")
    patience, seed = check_int(patience, "patience"), check_int(seed, "seed", 0)
    check_positive(lr, "lr")
    if natural_lr is not None:
        check_positive(natural_lr, "natural_lr")
    if tolerance is not None:
        check_positive(tolerance, "tolerance", allow_zero=True)
    if warm_start_points is not None:
        check_int(warm_start_points, "warm_start_points")
    if schedule not in ("cosine", "constant"):
        raise ValueError(f"`schedule` must be 'cosine' or 'constant'; got {schedule!r}")
    if banded_noise is not None:
        return _fit_banded(model, dataset, banded_noise, epochs=epochs, batch_size=batch_size, lr=lr,
                           natural_lr=natural_lr, schedule=schedule, seed=seed, verbose=verbose)
    num_points = len(dataset)
    num_outputs = num_points * model.n
    mll = gpytorch.mlls.VariationalELBO(model.likelihood, model, num_data=num_outputs)
    if warm_start_points is not None:
        collapsed_warm_start(model, dataset, warm_start_points, seed=seed, name="warm_start_points")
    full_batch = batch_size >= num_points
    step = natural_lr if natural_lr is not None else (1.0 if full_batch else VARIATIONAL_DEFAULTS.natural_lr)
    optimizers = variational_optimizers(model, num_outputs, lr, step)
    adam = optimizers[-1]
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=not full_batch,
                        generator=torch.Generator().manual_seed(seed))
    total_steps = epochs * len(loader)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(adam, total_steps) if schedule == "cosine" else None
    result = VariationalFitResult()
    model.train()  # the likelihood is a submodule
    start = time.perf_counter()
    for epoch in range(epochs):
        total, count = 0.0, 0
        for x, dx, u, noise in loader:
            for opt in optimizers:
                opt.zero_grad()
            loss = variational_elbo_loss(model, mll, x, model.regression_targets(x, dx, u), noise)
            loss.backward()
            for opt in optimizers:
                opt.step()
            if scheduler is not None:
                scheduler.step()
            total += float(loss.detach()) * x.shape[0]
            count += x.shape[0]
        result.losses.append(total / count)
        result.epochs = epoch + 1
        if verbose:
            print(f"epoch {epoch + 1:4d}  loss {result.losses[-1]:.5f}  {time.perf_counter() - start:7.1f}s", flush=True)
        if (tolerance is not None and len(result.losses) > patience
                and result.losses[-patience - 1] - min(result.losses[-patience:]) < tolerance):
            result.converged = True
            break
    result.seconds = time.perf_counter() - start
    result.seconds_per_epoch = result.seconds / result.epochs
    model.eval()
    return result


def _fit_banded(model: VariationalPHSModel, dataset: Dataset, noise: BandedNoise, *, epochs: int, batch_size: int,
                lr: float, natural_lr: float | None, schedule: str, seed: int, verbose: bool) -> VariationalFitResult:
    """:func:`fit_variational` with the banded noise: contiguous blocks of rows as minibatches."""
    if not isinstance(noise, BandedNoise):
        raise TypeError(f"`banded_noise` must be a BandedNoise; got {type(noise).__name__}")
    x, dx, u, _ = dataset_tensors(dataset, model.n)
    N = x.shape[0]
    if noise.band.shape[0] != N:
        raise ValueError(f"`banded_noise` is for {noise.band.shape[0]} rows; the dataset has {N}")
    noise.to(x.device)
    w = noise.width
    starts = torch.arange(0, N, batch_size)
    full_batch = starts.numel() == 1
    step = natural_lr if natural_lr is not None else (1.0 if full_batch else VARIATIONAL_DEFAULTS.natural_lr)
    optimizers = variational_optimizers(model, N * model.n, lr, step)
    total_steps = epochs * starts.numel()
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizers[-1], total_steps) if schedule == "cosine" else None
    gen = torch.Generator().manual_seed(seed)
    result = VariationalFitResult()
    model.train()
    began = time.perf_counter()
    for epoch in range(epochs):
        total = 0.0
        for a in starts[torch.randperm(starts.numel(), generator=gen)].tolist():
            b, lo = min(N, a + batch_size), max(0, a - w)  # the block and its rows' predecessors
            block = BandedNoise(noise.band[lo:b], torch.minimum(noise.position[lo:b],
                                                                  torch.arange(b - lo, device=x.device)))
            rows = torch.arange(a - lo, b - lo, device=x.device)
            for opt in optimizers:
                opt.zero_grad()
            xb = x[lo:b]
            loss = banded_elbo_loss(model, xb, model.regression_targets(xb, dx[lo:b], u[lo:b]), block, rows, N)
            loss.backward()
            for opt in optimizers:
                opt.step()
            if scheduler is not None:
                scheduler.step()
            total += float(loss.detach()) * rows.numel()
        result.losses.append(total / N)
        result.epochs = epoch + 1
        if verbose:
            print(f"epoch {epoch + 1:4d}  loss {result.losses[-1]:.5f}  {time.perf_counter() - began:7.1f}s", flush=True)
    result.seconds = time.perf_counter() - began
    result.seconds_per_epoch = result.seconds / max(result.epochs, 1)
    model.eval()
    return result
