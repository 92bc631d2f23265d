"""What the fit functions return."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["FitResult", "VariationalFitResult", "restore_best_point", "warn_if_unmoved"]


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


def restore_best_point(params: list[torch.nn.Parameter], best: list[Tensor], losses: list[float], message: str) -> None:
    """After a failed optimiser step: set ``params`` back to ``best`` (their values at the lowest of ``losses``)
    and warn with ``message`` (what failed) plus where the fit stopped and the loss it kept."""
    with torch.no_grad():
        for p, value in zip(params, best):
            p.copy_(value)
    warnings.warn(f"{message}; stopped there and kept the best point evaluated so far (loss {min(losses):.6g})",
                  RuntimeWarning, stacklevel=3)


@dataclass
class FitResult:
    """Outcome of a full-batch fit (:func:`~phs_torch.fit_exact`, :func:`~phs_torch.fit_collapsed`):
    final loss (negative objective per observation), its history, evaluations, wall time."""

    loss: float
    losses: list[float] = field(default_factory=list)
    evaluations: int = 0
    seconds: float = 0.0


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
