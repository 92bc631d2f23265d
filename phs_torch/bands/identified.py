"""Sampled trajectories of a fitted system, in the data's units: the one recipe's bands.

The posterior Hamiltonians of the model are drawn (with J/R from their Laplace approximation for a constant
structure: their uncertainty matters for the bands on systems with few excited directions) and rolled out in
the data's units (the samples keep the model's units transform). Where the band's median reaches energies
above those of the training data (:meth:`~phs_torch.models.PHSPredictive.relative_energy`), H is extrapolated by
the GP prior and the band's coverage is not calibrated: a warning says so. :func:`sample_identified` takes an
:class:`~phs_torch.training.Identification`; the command line's rollouts use the same two steps
(:func:`band_structure_posterior`, :func:`warn_extrapolated_band`) on a checkpoint's model.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from ..dynamics import InputSignal
from ..models import ExactPHSModel
from ..sampling import sample_hamiltonians
from ..training import Identification, StructurePosterior, laplace_structure
from .rollout import sample_rollout

__all__ = ["DEFAULT_WARN_ENERGY", "band_structure_posterior", "sample_identified", "warn_extrapolated_band"]

#: the relative energy (1 = the highest training state's) above which a band is flagged as extrapolated
DEFAULT_WARN_ENERGY = 1.1


def band_structure_posterior(model: Any, choice: str | None = "auto",
                             compute: Callable[[], StructurePosterior] | None = None) -> StructurePosterior | None:
    """The J/R posterior of a band: ``"auto"`` the Laplace approximation for an exact model with a constant
    structure (``compute()``, default :func:`~phs_torch.training.laplace_structure` of the model), falling back to
    the point estimate where its Hessian is not positive definite; None the point estimate; ``"laplace"`` insists
    (its errors are raised)."""
    auto = choice == "auto"
    if auto:
        choice = "laplace" if isinstance(model, ExactPHSModel) and model.structure.is_constant else None
    if choice is None:
        return None
    if choice != "laplace":
        raise ValueError(f"`structure_posterior` must be 'auto', None or 'laplace'; got {choice!r}")
    try:
        return compute() if compute is not None else laplace_structure(model)
    except ValueError:
        if not auto:
            raise
        return None  # "auto": the point estimate where the Hessian is not positive definite


def sample_identified(ident: Identification, x0: Any, t: Any, u: InputSignal = None, *, num_samples: int = 64,
                      seed: int | None = 0, num_features: int = 2048, structure_posterior: str | None = "auto",
                      method: str = "dopri5", rtol: float = 1e-5, atol: float = 1e-7,
                      warn_energy: float | None = DEFAULT_WARN_ENERGY) -> Tensor:
    """``num_samples`` posterior trajectories ``(T, S, [B,] n)`` from ``x0 ((B,) n)`` at times ``t (T,)`` under
    ``u`` (a signal of the data's time), in the data's units.

    ``structure_posterior``: ``"auto"`` (default) samples J/R from their Laplace approximation when the
    structure is constant (falling back to the point estimate where its Hessian is not positive
    definite), None always uses the point estimate, ``"laplace"`` insists (:func:`band_structure_posterior`).

    ``warn_energy``: warn when the per-time median of the samples reaches a relative energy above this
    (1 = the highest energy of the training states; None: never; :func:`warn_extrapolated_band`)."""
    model = ident.model
    # (the Identification's cached approximation: one Hessian per fit)
    posterior = band_structure_posterior(model, structure_posterior, ident.structure_posterior)
    paths = sample_hamiltonians(model, num_samples, seed=seed, num_features=num_features,
                                structure_posterior=posterior)
    x0, t = torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(t, dtype=torch.float64)
    bands = sample_rollout(paths, x0, t, u, energy=None, method=method, rtol=rtol, atol=atol)  # (the model's units transform)
    samples = bands.trajectories[:, :, 0] if x0.dim() == 1 else bands.trajectories  # (T, S, [B,] n)
    if warn_energy is not None:
        warn_extrapolated_band(model, samples, t, float(warn_energy), stacklevel=3)
    return samples


def warn_extrapolated_band(model: Any, samples: Tensor, t: Tensor, level: float = DEFAULT_WARN_ENERGY, *,
                           stacklevel: int = 2) -> float | None:
    """Warn when the per-time median of ``samples (T, S, [B,] n)`` reaches a relative energy
    (:meth:`~phs_torch.models.PHSPredictive.relative_energy`) above ``level``; returns the peak relative energy
    (None for diverging samples, which have no median to place). On the generalisation suite
    (``experiments/generalisation.py``) the tests inside the training region stay at or below the default level
    and most of those outside it, whose bands are not calibrated, rise above it."""
    median = samples.nanmedian(1).values  # (T, [B,] n)
    if not bool(torch.isfinite(median).all()):
        return None
    energy = model.relative_energy(median)  # (T, [B])
    peak = float(energy.max())
    if peak > level:
        first = int(torch.nonzero((energy > level).reshape(len(t), -1).any(-1))[0])
        warnings.warn(f"the sampled trajectories reach energies above the training data's (relative energy {peak:.2f}, "
                      f"1 = the highest training state; first above {level:g} at t = {float(t[first]):.4g}): there H is "
                      "extrapolated by the GP prior and the band's coverage is not calibrated", UserWarning,
                      stacklevel=stacklevel + 1)
    return peak
