"""Sampled trajectories of an :class:`~phs_torch.training.Identification`, in the data's units.

The posterior Hamiltonians of the standardised model are drawn (with J/R from their Laplace
approximation for a constant structure: their uncertainty matters for the bands on systems with few
excited directions), rolled out in standardised time and converted back; the per-state affine map
keeps every quantile of the band.
"""

from __future__ import annotations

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
                      rtol: float = 1e-5, atol: float = 1e-7) -> Tensor:
    """``num_samples`` posterior trajectories ``(T, S, [B,] n)`` from ``x0 ((B,) n)`` at times ``t (T,)`` under
    ``u`` (a signal of the data's time), in the data's units.

    ``structure_posterior``: ``"auto"`` (default) samples J/R from their Laplace approximation when the
    structure is constant (falling back to the point estimate where its Hessian is not positive
    definite), None always uses the point estimate, ``"laplace"`` insists."""
    model, st = ident.model, ident.standardisation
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
    x0 = torch.as_tensor(x0, dtype=torch.float64)
    bands = sample_rollout(paths, st.states(x0), torch.as_tensor(t, dtype=torch.float64) / st.T, ident.model_input(u),
                           energy=None, rtol=rtol, atol=atol)
    samples = bands.trajectories
    return st.data_states(samples[:, :, 0] if x0.dim() == 1 else samples)
