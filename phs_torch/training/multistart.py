"""Multi-start optimisation: fit from several initialisations and keep the best.

Type-II maximum likelihood for GP-PHS models has local optima; the best-known one is r = 0, where
the dissipation is explained away as noise. Starting from several
values of the J/R entries and the signal variance, and keeping the lowest final loss, is the usual
remedy. Neither gpytorch nor torch.optim offers this; it is a few lines around any fit function.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import Protocol, TypeVar

import torch
from linear_operator.utils.errors import NotPSDError
from torch import Tensor, nn

__all__ = ["best_of_starts"]


class _Result(Protocol):
    loss: float  # the final loss; lower is better


ModelT = TypeVar("ModelT", bound=nn.Module)
ResultT = TypeVar("ResultT", bound=_Result)


def best_of_starts(model: ModelT, starts: Sequence[Callable[[ModelT], None]],
                   fit: Callable[[ModelT], ResultT]) -> ResultT:
    """Run ``fit(model)`` from each start and leave ``model`` at the best one (lowest ``.loss``).

    Every start begins from the model as it was when this was called; ``start(model)`` then sets its
    values. A start whose fit breaks down numerically (``FloatingPointError``, ``NotPSDError``,
    ``torch.linalg.LinAlgError``, or a non-finite final loss) is skipped. Returns the best start's
    result; the model is left in eval mode. If every start breaks down, the model is restored to its
    initial values and ``FloatingPointError`` is raised.
    """
    initial = copy.deepcopy(model.state_dict())
    best: tuple[ResultT, dict[str, Tensor]] | None = None
    for start in starts:
        model.load_state_dict(initial)
        start(model)
        try:
            result = fit(model)
        except (FloatingPointError, NotPSDError, torch.linalg.LinAlgError):
            continue
        if not math.isfinite(result.loss):
            continue
        if best is None or result.loss < best[0].loss:
            best = (result, copy.deepcopy(model.state_dict()))
    if best is None:
        model.load_state_dict(initial)
        raise FloatingPointError("every start of the fit broke down numerically")
    model.load_state_dict(best[1])
    model.eval()
    return best[0]
