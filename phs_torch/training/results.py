"""What the fit functions return."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from .optimizers import LBFGSMemory

__all__ = ["BestPoint", "FitResult", "VariationalFitResult", "unexcited_gain_messages", "warn_if_unmoved",
           "warn_unexcited_gains"]


def unexcited_gain_messages(structure: torch.nn.Module, u: Tensor | None) -> list[str]:
    r"""One message for each learnable entry :math:`G_{ij}` of a constant input matrix whose input :math:`u_j` is
    0 in every sample of ``u (N, m)``: the targets :math:`\dot x - G u` do not depend on it, so the data cannot
    identify it and a fit leaves it at its start value. ``structure``: a PHSStructure or a wrapper of one
    (``.original``)."""
    G = getattr(getattr(structure, "original", structure), "G", None)
    entries = getattr(G, "entries", None)
    if entries is None or u is None or u.dim() != 2 or u.shape[1] != G.m:
        return []
    silent = (u == 0).all(0).tolist()  # (m,)
    mask = entries.learnable_mask.reshape(G.n, G.m)
    values = G.matrix().detach()
    return [f"learnable input gain G[{i + 1},{j + 1}] = {float(values[i, j]):.4g}: its input (column {j} of u) is 0 in every "
            "sample, so "
            "the data cannot identify it and the fit leaves it at its start value (record data with that input "
            "excited, or fix the entry)"
            for i in range(G.n) for j in range(G.m) if silent[j] and bool(mask[i, j])]


def warn_unexcited_gains(structure: torch.nn.Module, u: Tensor | None, stacklevel: int = 3) -> list[str]:
    """Issue a UserWarning for each of :func:`unexcited_gain_messages` (where a fit starts); returns them."""
    messages = unexcited_gain_messages(structure, u)
    for message in messages:
        warnings.warn(message, UserWarning, stacklevel=stacklevel)
    return messages


def warn_if_unmoved(losses: list[float], name: str) -> None:
    """Warn when an L-BFGS run stopped at its first evaluation: the model was not fitted (the gradient
    vanished at the start, e.g. data on a scale where every hyperparameter is flat)."""
    if len(losses) == 1:
        warnings.warn(
            f"{name}: the optimiser stopped after its first evaluation (loss {losses[0]:.6g}); the model is at "
            "its initial values, not fitted. Check the data scale and the initial hyperparameters",
            RuntimeWarning,
            stacklevel=3,
        )


class BestPoint:
    """The losses an optimiser has evaluated and its parameters at the lowest, to fall back to after a failed step
    (a line-search trial that left the finite or positive-definite region).

    Args:
        params: the parameters the optimiser moves.
    """

    def __init__(self, params: list[torch.nn.Parameter]) -> None:
        self.params = list(params)
        self.losses: list[float] = []
        self._best: list[Tensor] = []

    def record(self, loss: Tensor) -> None:
        """One evaluated loss; the parameters are kept when it is the lowest so far."""
        self.losses.append(float(loss.detach()))
        if self.losses[-1] <= min(self.losses):
            self._best = [p.detach().clone() for p in self.params]

    def restore(self, message: str) -> None:
        """Set the parameters back to those of the lowest loss and warn with ``message`` (what failed) plus where the
        fit stopped and the loss it kept."""
        with torch.no_grad():
            for p, value in zip(self.params, self._best):
                p.copy_(value)
        warnings.warn(f"{message}; stopped there and kept the best point evaluated so far (loss {min(self.losses):.6g})",
                      RuntimeWarning, stacklevel=3)


@dataclass
class FitResult:
    """Outcome of a full-batch fit (:func:`~phs_torch.fit_exact`, :func:`~phs_torch.fit_collapsed`):
    final loss (negative objective per observation), its history, evaluations, wall time, and an L-BFGS fit's
    curvature pairs at its end (:class:`~phs_torch.training.optimizers.LBFGSMemory`, to warm-start another fit
    on the same parameters; None otherwise)."""

    loss: float
    losses: list[float] = field(default_factory=list)
    evaluations: int = 0
    seconds: float = 0.0
    memory: LBFGSMemory | None = None


@dataclass
class VariationalFitResult:
    """Epoch-mean losses (negative ELBO per output), epochs run, wall time and time per epoch."""

    losses: list[float] = field(default_factory=list)
    epochs: int = 0
    seconds: float = 0.0
    seconds_per_epoch: float = 0.0
    converged: bool = False

    @property
    def loss(self) -> float:
        return self.losses[-1] if self.losses else float("nan")
