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

__all__ = ["DEFAULT_WARN_DISTANCE", "DEFAULT_WARN_ENERGY", "band_structure_posterior", "sample_identified",
           "warn_extrapolated_band"]

#: the relative energy (1 = the highest training state's) above which a band is flagged as extrapolated
DEFAULT_WARN_ENERGY = 1.1
#: the distance to the nearest training state (in the training states' stds) beyond which a band is flagged as
#: extrapolated (chosen on the generalisation suite, ``experiments/generalisation.py``; docs/extrapolation.md)
DEFAULT_WARN_DISTANCE = 1.0


def band_structure_posterior(model: Any, choice: str | None = "auto",
                             compute: Callable[[], StructurePosterior] | None = None) -> StructurePosterior | None:
    """The J/R posterior of a band: ``"auto"`` the Laplace approximation for an exact model (or any with
    ``compute``) with a constant structure (``compute()``, default :func:`~phs_torch.training.laplace_structure` of the model), falling back to
    the point estimate where its Hessian is not positive definite; None the point estimate; ``"laplace"`` insists
    (its errors are raised)."""
    auto = choice == "auto"
    if auto:  # (a variational model's Laplace approximation needs its fit's bound: ``compute``)
        choice = "laplace" if (isinstance(model, ExactPHSModel) or compute is not None) and model.structure.is_constant else None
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
                      warn_energy: float | None = DEFAULT_WARN_ENERGY,
                      warn_distance: float | None = DEFAULT_WARN_DISTANCE) -> Tensor:
    """``num_samples`` posterior trajectories ``(T, S, [B,] n)`` from ``x0 ((B,) n)`` at times ``t (T,)`` under
    ``u`` (a signal of the data's time), in the data's units.

    ``structure_posterior``: ``"auto"`` (default) samples J/R from their Laplace approximation when the
    structure is constant (falling back to the point estimate where its Hessian is not positive
    definite), None always uses the point estimate, ``"laplace"`` insists (:func:`band_structure_posterior`).

    ``warn_energy``, ``warn_distance``: warn when the per-time median of the samples reaches a relative energy above
    ``warn_energy`` (1 = the highest energy of the training states) or a distance to the nearest training state above
    ``warn_distance`` training-state stds (None: not that check; :func:`warn_extrapolated_band`)."""
    model = ident.model
    # (the Identification's cached approximation: one Hessian per fit)
    posterior = band_structure_posterior(model, structure_posterior, ident.structure_posterior)
    paths = sample_hamiltonians(model, num_samples, seed=seed, num_features=num_features,
                                structure_posterior=posterior)
    x0, t = torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(t, dtype=torch.float64)
    bands = sample_rollout(paths, x0, t, u, energy=None, method=method, rtol=rtol, atol=atol)  # (the model's units transform)
    samples = bands.trajectories[:, :, 0] if x0.dim() == 1 else bands.trajectories  # (T, S, [B,] n)
    warn_extrapolated_band(model, samples, t, warn_energy, warn_distance, stacklevel=3)
    return samples


def warn_extrapolated_band(model: Any, samples: Tensor, t: Tensor, energy: float | None = DEFAULT_WARN_ENERGY,
                           distance: float | None = DEFAULT_WARN_DISTANCE, *, stacklevel: int = 2) -> dict[str, float]:
    """Warn when the per-time median of ``samples (T, S, [B,] n)`` leaves the region of the training data: it reaches
    a relative energy (:meth:`~phs_torch.models.PHSPredictive.relative_energy`) above ``energy``, or a distance to the
    nearest training state (:meth:`~phs_torch.models.PHSPredictive.training_distance`) above ``distance`` (in the
    training states' stds: below or beside the training states as well as above them); None skips a check.
    Returns the peaks ``{"energy": .., "distance": ..}`` of the checks made (empty for diverging samples, which
    have no median to place). The defaults were chosen on the generalisation suite (``experiments/generalisation.py``):
    bands inside the training region stay within them, and bands outside it, whose coverage is not calibrated,
    leave them."""
    median = samples.nanmedian(1).values  # (T, [B,] n)
    if not bool(torch.isfinite(median).all()):
        return {}
    peaks: dict[str, float] = {}
    checks = (("energy", energy, model.relative_energy, "energies above the training data's (relative energy {:.2f}, "
               "1 = the highest training state"),
              ("distance", distance, model.training_distance, "states away from every training state (distance {:.2f} "
               "training-state stds from the nearest"))
    for name, level, measure, text in checks:
        if level is None:
            continue
        values = measure(median).reshape(len(t), -1)  # (T, B)
        peaks[name] = float(values.max())
        if peaks[name] > level:
            first = int(torch.nonzero((values > level).any(-1))[0])
            warnings.warn(f"the sampled trajectories reach {text.format(peaks[name])}; first above {level:g} at "
                          f"t = {float(t[first]):.4g}): there H is extrapolated by the GP prior and the band's coverage "
                          "is not calibrated", UserWarning, stacklevel=stacklevel + 1)
    return peaks
