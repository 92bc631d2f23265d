r"""Rollouts with torchdiffeq: integrate :math:`\dot x = f(t, x)` from a batch of initial states.

The state may carry any leading batch shape, e.g. ``(B, n)`` initial states or ``(S, B, n)`` for S
sampled Hamiltonians, and the result is ``(T, *x0.shape)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor
from torchdiffeq import odeint
from torchdiffeq._impl.odeint import SOLVERS  # torchdiffeq's own registry of solver names

from ..validation import as_tensor, check_finite, check_positive, check_times
from .signals import RecordedInput, TimeScaledSignal

__all__ = ["model_time_options", "rollout", "time_grid"]


def time_grid(t_end: float, dt: float, t_start: float = 0.0) -> Tensor:
    """``t_start, t_start + dt, ..., t_end`` (float64; t_end included when it is on the grid)."""
    if not dt > 0:
        raise ValueError(f"`dt` must be positive; got {dt}")
    if not t_end > t_start:
        raise ValueError(f"`t_end` must be larger than t_start = {t_start}; got {t_end}")
    steps = int(math.floor((t_end - t_start) / dt + 1e-9))
    return t_start + torch.arange(steps + 1, dtype=torch.float64) * dt


def model_time_options(options: dict[str, Any] | None, T: Tensor | float) -> dict[str, Any] | None:
    """torchdiffeq ``options`` given in the data's time for a rollout in the model time ``t / T``: a fixed
    solver's ``step_size`` (and a ``grid_points`` array) scaled by 1/T, the rest as given."""
    if not isinstance(options, dict):
        return options
    out = dict(options)
    scale = float(T)
    if isinstance(out.get("step_size"), (int, float)) and not isinstance(out.get("step_size"), bool):
        out["step_size"] = out["step_size"] / scale
    if isinstance(out.get("grid_points"), Tensor):
        out["grid_points"] = out["grid_points"] / scale
    return out


def rollout(
    vector_field: Callable[[Tensor, Tensor], Tensor],
    x0: Any,
    t: Any,
    *,
    method: str = "dopri5",
    rtol: float = 1e-7,
    atol: float = 1e-9,
    options: dict[str, Any] | None = None,
    n: int | None = None,
) -> Tensor:
    """Integrate ``vector_field`` from ``x0 (..., n)`` on the time grid ``t (T,)``: ``(T, ..., n)``.

    One torchdiffeq call for the whole batch (the adaptive step is shared). ``t`` must be strictly
    increasing and finite; ``x0`` finite; ``rtol``, ``atol`` positive; ``method`` one of torchdiffeq's
    solvers. With ``n`` given, the last axis of ``x0`` is checked. A step size that underflows (a
    diverging trajectory, a non-finite vector field) raises ``FloatingPointError``.
    """
    if method not in SOLVERS:
        raise ValueError(f"`method` must be one of torchdiffeq's solvers {sorted(SOLVERS)}; got {method!r}")
    check_positive(rtol, "rtol")
    check_positive(atol, "atol")
    if options is not None and not isinstance(options, dict):
        raise TypeError(f"`options` must be a dict of torchdiffeq solver options or None; got {type(options).__name__}")
    if options is not None and options.get("step_size") is not None:  # (torchdiffeq: "unsupported range" for 0)
        check_positive(options["step_size"], "options['step_size']")
    x0 = as_tensor(x0, "x0")
    if x0.dim() == 0:
        raise ValueError("`x0` must have shape (..., n); got a scalar")
    if n is not None and x0.shape[-1] != n:
        raise ValueError(f"`x0` must have shape (..., {n}); got shape {tuple(x0.shape)}")
    check_finite(x0, "x0")
    t = check_times(t, "t", min_points=1, dtype=x0.dtype, device=x0.device)
    signal = getattr(vector_field, "input_signal", None)
    if isinstance(signal, (RecordedInput, TimeScaledSignal)):
        signal.check_covers(t)
    if t.numel() == 1:
        return x0.unsqueeze(0).clone()
    try:
        return odeint(vector_field, x0, t, method=method, rtol=rtol, atol=atol, options=options)
    except AssertionError as err:  # torchdiffeq's adaptive solvers assert on a vanishing step size
        if "underflow" not in str(err):
            raise
        raise FloatingPointError(
            f"the ODE solver's step size underflowed ({err}): the trajectory diverges or the vector field is "
            "non-finite or very stiff there; check the model, x0 and the input, or try a fixed-step method "
            "(method='rk4', options={'step_size': ...})"
        ) from None
