"""Sampled trajectories of an :class:`~phs_torch.training.Identification`, in the data's units.

The posterior Hamiltonians of the model are drawn (with J/R from their Laplace approximation for a constant
structure: their uncertainty matters for the bands on systems with few excited directions) and rolled out in
the data's units (the samples keep the model's units transform). Where the band's median reaches energies above those of the training
data (:meth:`~phs_torch.training.Identification.relative_energy`), H is extrapolated by the GP prior and
the band's coverage is not calibrated: a warning says so.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
from torch import Tensor

from ..dynamics import InputSignal
from ..sampling import sample_hamiltonians
from ..training import Identification
from .rollout import sample_rollout

__all__ = ["sample_identified"]


def sample_identified(ident: Identification, x0: Any, t: Any, u: InputSignal = None, *, num_samples: int = 64,
                      seed: int | None = 0, num_features: int = 2048, structure_posterior: str | None = "auto",
                      method: str = "dopri5", rtol: float = 1e-5, atol: float = 1e-7,
                      warn_energy: float | None = 1.1) -> Tensor:
    """``num_samples`` posterior trajectories ``(T, S, [B,] n)`` from ``x0 ((B,) n)`` at times ``t (T,)`` under
    ``u`` (a signal of the data's time), in the data's units.

    ``structure_posterior``: ``"auto"`` (default) samples J/R from their Laplace approximation when the
    structure is constant (falling back to the point estimate where its Hessian is not positive
    definite), None always uses the point estimate, ``"laplace"`` insists.

    ``warn_energy``: warn when the per-time median of the samples reaches a relative energy above this
    (1 = the highest energy of the training states; None: never). On the generalisation suite the tests
    inside the training region stay at or below 1.01, and those outside it, whose 95 % bands covered
    50-99 %, reach 1.3-3.6 on seven of the eight systems (README)."""
    model = ident.model
    auto = structure_posterior == "auto"
    if auto:
        structure_posterior = "laplace" if model.structure.is_constant else None
    posterior = structure_posterior
    if structure_posterior == "laplace":  # the Identification's cached approximation (one Hessian per fit)
        try:
            posterior = ident.structure_posterior()
        except ValueError:
            if not auto:
                raise
            posterior = None  # "auto": the point estimate where the Hessian is not positive definite
    paths = sample_hamiltonians(model, num_samples, seed=seed, num_features=num_features,
                                structure_posterior=posterior)
    x0, t = torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(t, dtype=torch.float64)
    bands = sample_rollout(paths, x0, t, u, energy=None, method=method, rtol=rtol, atol=atol)  # (the model's units transform)
    samples = bands.trajectories[:, :, 0] if x0.dim() == 1 else bands.trajectories  # (T, S, [B,] n)
    if warn_energy is not None:
        _warn_above_training_energy(ident, samples, t, float(warn_energy))
    return samples


def _warn_above_training_energy(ident: Identification, samples: Tensor, t: Tensor, level: float) -> None:
    median = samples.nanmedian(1).values  # (T, [B,] n)
    if not bool(torch.isfinite(median).all()):
        return  # diverging samples: no median to place
    energy = ident.relative_energy(median)  # (T, [B])
    peak = float(energy.max())
    if peak > level:
        first = int(torch.nonzero((energy > level).reshape(len(t), -1).any(-1))[0])
        warnings.warn(f"the sampled trajectories reach energies above the training data's (relative energy {peak:.2f}, "
                      f"1 = the highest training state; first above {level:g} at t = {float(t[first]):.4g}): there H is "
                      "extrapolated by the GP prior and the band's coverage is not calibrated", UserWarning, stacklevel=3)
