"""The L-BFGS settings every full-batch fit of this package uses (exact MLL, collapsed bound, the
exact Lightning module): strong-Wolfe line search, ``max_eval = ceil(1.25 max_iter)``, a gradient
tolerance of 1e-9 and a history of 50 pairs."""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch

__all__ = ["lbfgs"]


def lbfgs(params: Iterable[torch.Tensor], *, max_iter: int, tolerance: float, lr: float = 1.0,
          history_size: int = 50) -> torch.optim.LBFGS:
    """``torch.optim.LBFGS`` over ``params``; one ``step(closure)`` runs up to ``max_iter``
    iterations and stops when the loss changes by less than ``tolerance``."""
    return torch.optim.LBFGS(
        list(params),
        lr=lr,
        max_iter=max_iter,
        max_eval=int(math.ceil(1.25 * max_iter)),
        tolerance_grad=1e-9,
        tolerance_change=tolerance,
        history_size=history_size,
        line_search_fn="strong_wolfe",
    )
