"""Progress bars for what Lightning's own bar cannot show: the loss evaluations inside one L-BFGS step,
and the simulated time of a long rollout.

Both are ``tqdm`` bars in the style of Lightning's ``TQDMProgressBar`` (its ``Tqdm`` class, on
stdout); a disabled bar costs nothing. Written here because Lightning counts batches, and an exact fit
is one batch and one optimizer step of many evaluations; torchdiffeq has no progress hook at all, so
the rollout bar reads the time at which the solver evaluates the vector field (or the input signal).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from lightning.pytorch.callbacks.progress.tqdm_progress import Tqdm
from torch import Tensor, nn

__all__ = ["EvaluationBar", "TimeBar"]


class EvaluationBar:
    """A bar over an optimizer step: ``update(loss)`` after each loss evaluation.

    Args:
        total: the bar's end: the most evaluations the step may take (L-BFGS: ``max_eval``), or with
            ``iterations`` the most iterations (``max_iter``); when the step ends earlier, :meth:`close`
            shows the count reached as complete.
        desc: the bar's title.
        enabled: False gives a bar that draws nothing (``trainer.enable_progress_bar: false``).
        iterations: the optimizer's iterations so far in this step (L-BFGS evaluates the loss more often
            than it iterates: its line search); the bar then counts them, and shows the evaluations beside.
    """

    def __init__(self, total: int, desc: str = "L-BFGS", enabled: bool = True,
                 iterations: Callable[[], int] | None = None) -> None:
        self.evaluations = 0
        self.last_loss: float | None = None
        self._iterations = iterations
        self._bar = Tqdm(total=total, desc=desc, unit="it" if iterations else "eval", disable=not enabled, leave=True,
                         dynamic_ncols=True, file=sys.stdout, smoothing=0)

    def update(self, loss: float) -> None:
        self.evaluations += 1
        self.last_loss = float(loss)
        postfix = {"loss": f"{self.last_loss:.6g}"}
        if self._iterations is None:
            self._bar.set_postfix(postfix, refresh=False)
            self._bar.update(1)
            return
        self._bar.set_postfix({**postfix, "evaluations": self.evaluations}, refresh=False)
        self._bar.update(max(0, min(int(self._iterations()), self._bar.total) - self._bar.n))

    def close(self) -> None:
        self._bar.total = max(self._bar.n, 1)
        self._bar.refresh()
        self._bar.close()


class TimeBar:
    """A bar over simulated time ``[t_start, t_end]`` that advances to the latest time reported.

    Args:
        t_start, t_end: the span of the rollout.
        desc: the bar's title.
        enabled: False gives a bar that draws nothing.
    """

    def __init__(self, t_start: float, t_end: float, desc: str = "rollout", enabled: bool = True) -> None:
        self.t_start, self.t_end = float(t_start), float(t_end)
        self._reached = self.t_start
        self._bar = Tqdm(total=self.t_end - self.t_start, desc=desc, disable=not enabled, leave=True, dynamic_ncols=True,
                         file=sys.stdout, smoothing=0,
                         bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.4g}/{total:.4g} of model time "
                                    "[{elapsed}<{remaining}]")

    def report(self, t: Any) -> None:
        """The solver evaluated the system at time ``t`` (a scalar tensor or number; adaptive solvers
        step past the last output time, which counts as the end)."""
        now = min(float(t.max()) if isinstance(t, Tensor) else float(t), self.t_end)
        if now > self._reached:
            self._bar.update(now - self._reached)
            self._reached = now

    def field(self, vector_field: nn.Module) -> nn.Module:
        """``vector_field`` (torchdiffeq's ``forward(t, x)``) reporting every evaluation time here."""
        return _ReportingField(vector_field, self)

    def signal(self, u: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
        """The input signal ``u(t)`` reporting every evaluation time here (values unchanged)."""

        def reporting(t: Tensor) -> Tensor:
            self.report(t)
            return u(t)

        return reporting

    def close(self) -> None:
        self._bar.close()


class _ReportingField(nn.Module):
    def __init__(self, vector_field: nn.Module, bar: TimeBar) -> None:
        super().__init__()
        self.vector_field = vector_field
        self.bar = bar

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        self.bar.report(t)
        return self.vector_field(t, x)
