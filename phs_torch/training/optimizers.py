r"""The optimisers of every fit of this package.

* **L-BFGS** (:func:`lbfgs`), the settings of every full-batch fit (exact MLL, collapsed bound, the Lightning
  modules): strong-Wolfe line search, ``max_eval = ceil(1.25 max_iter)``, a gradient tolerance of 1e-9 and a
  history of 50 pairs.
* **Warm starts of L-BFGS** (:class:`LBFGSMemory`, :func:`lbfgs_memory`, :func:`warm_start_lbfgs`): the curvature
  pairs of one run start the inverse-Hessian approximation of the next, on the same parameters (the one recipe's
  fit on all rows starts from its first fit's pairs); torch.optim.LBFGS keeps its pairs in its state, and these
  functions read and set them there.
* **Multi-start** (:func:`best_of_starts`): type-II maximum likelihood for GP-PHS models has local optima (the
  best known is r = 0, where the dissipation is explained away as noise); fitting from several values of the J/R
  entries and the signal variance and keeping the lowest final loss is the usual remedy, which neither gpytorch
  nor torch.optim offers (a few lines around any fit function).
* **The sparse variational model's** (:func:`variational_optimizers`), shared by
  :func:`~phs_torch.fit_variational` and the variational LightningModule: natural-gradient steps
  (``gpytorch.optim.NGD``) on the variational distribution q(v) when it is parametrised naturally, Adam on
  everything else, and one set of defaults.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol, TypeVar

import gpytorch
import torch
from linear_operator.utils.errors import NotPSDError
from torch import Tensor, nn

from ..models import VariationalPHSModel

__all__ = ["VARIATIONAL_DEFAULTS", "LBFGSMemory", "VariationalDefaults", "best_of_starts", "lbfgs", "lbfgs_memory",
           "warm_start_lbfgs", "split_variational_parameters",
           "variational_optimizers"]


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


@dataclass(frozen=True)
class LBFGSMemory:
    r"""The curvature pairs of an L-BFGS run: the steps :math:`s_i = x_{i+1} - x_i` and gradient changes
    :math:`y_i = g_{i+1} - g_i` ``(P,)`` each (flat, in the order of the optimiser's parameters; oldest first) and
    the scale :math:`\gamma = s^\top y / y^\top y` of the initial inverse Hessian :math:`H^0 = \gamma I` of the
    last pair (Nocedal & Wright 2006, Numerical Optimization, Sec. 7.2, eq. 7.20)."""

    steps: tuple[Tensor, ...]
    gradient_changes: tuple[Tensor, ...]
    scale: float

    def __len__(self) -> int:
        return len(self.steps)


def lbfgs_memory(optimizer: torch.optim.LBFGS) -> LBFGSMemory | None:
    """The curvature pairs ``optimizer`` holds after its steps (None before any pair was stored)."""
    if not isinstance(optimizer, torch.optim.LBFGS):
        raise TypeError(f"`optimizer` must be a torch.optim.LBFGS; got {type(optimizer).__name__}")
    state = optimizer.state[optimizer.param_groups[0]["params"][0]]
    steps, changes = state.get("old_stps"), state.get("old_dirs")
    if not steps:
        return None
    return LBFGSMemory(tuple(s.detach().clone() for s in steps), tuple(y.detach().clone() for y in changes),
                       float(state["H_diag"]))


def warm_start_lbfgs(optimizer: torch.optim.LBFGS, memory: LBFGSMemory) -> None:
    r"""Start the fresh ``optimizer``'s inverse-Hessian approximation from ``memory`` (of a run on parameters of the
    same sizes, in the same order): its first direction is then :math:`-H g` by the two-loop recursion over the
    pairs (Nocedal & Wright 2006, Algorithm 7.4) instead of :math:`-g`, with the unit step; its own pairs are added
    to them as it goes (the oldest dropped beyond its history size).

    torch.optim.LBFGS stores its pairs, the scale, the last direction ``d`` and step ``t`` and the last gradient
    in its state; a zero last step makes its first update store no pair (:math:`s^\top y = 0`)."""
    if not isinstance(optimizer, torch.optim.LBFGS):
        raise TypeError(f"`optimizer` must be a torch.optim.LBFGS; got {type(optimizer).__name__}")
    group = optimizer.param_groups[0]
    state = optimizer.state[group["params"][0]]
    if state.get("n_iter", 0):
        raise ValueError("`optimizer` has taken steps already; warm-start a fresh one")
    like = torch.cat([p.detach().reshape(-1) for p in group["params"]])
    if any(s.shape != like.shape or y.shape != like.shape for s, y in zip(memory.steps, memory.gradient_changes)):
        raise ValueError(f"`memory`: its pairs must have the optimizer's {like.numel()} parameters; got "
                         f"{sorted({s.numel() for s in memory.steps})}")
    keep = memory.steps[-group["history_size"]:], memory.gradient_changes[-group["history_size"]:]
    zero = torch.zeros_like(like)
    state.update(n_iter=1, d=zero, t=1.0, prev_flat_grad=zero.clone(), prev_loss=None, H_diag=memory.scale,
                 old_stps=[s.to(like).clone() for s in keep[0]], old_dirs=[y.to(like).clone() for y in keep[1]],
                 ro=[1.0 / float(y.to(like).dot(s.to(like))) for s, y in zip(*keep)])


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


@dataclass(frozen=True)
class VariationalDefaults:
    """Defaults of minibatch ELBO training (both training loops use these).

    Attributes:
        lr: the Adam learning rate.
        natural_lr: the NGD step on minibatches (on a full batch 1.0, the exact update of q for the
            current hyperparameters).
        schedule: ``"cosine"`` annealing of the Adam rate to 0 over all steps, or ``"constant"``.
        warm_start_points: the collapsed-bound warm start on a random subset of this many points
            (:func:`~phs_torch.training.collapsed_warm_start`; None: none). Small steps then refine: from
            the warm start larger Adam steps random-walk away from the optimum, and without it small
            steps converge too slowly.
    """

    lr: float = 0.003
    natural_lr: float = 0.02
    schedule: str = "cosine"
    warm_start_points: int | None = 2000


VARIATIONAL_DEFAULTS = VariationalDefaults()


def split_variational_parameters(model: VariationalPHSModel) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """``(parameters of q(v), every other trainable parameter)`` (kernel, J/R entries, Z, noise)."""
    natural = model.variational_distribution_parameters()
    ids = {id(p) for p in natural}
    rest = [p for p in model.parameters() if p.requires_grad and id(p) not in ids]
    return natural, rest


def variational_optimizers(model: VariationalPHSModel, num_outputs: int, lr: float,
                           natural_lr: float) -> list[torch.optim.Optimizer]:
    """``[NGD on q(v), Adam on the rest]`` for a natural q, else ``[Adam on everything]``;
    ``num_outputs`` is the ELBO's ``num_data`` (N n)."""
    if not model.uses_natural_gradients:
        return [torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)]
    natural, rest = split_variational_parameters(model)
    return [gpytorch.optim.NGD(natural, num_data=num_outputs, lr=natural_lr), torch.optim.Adam(rest, lr=lr)]
