r"""Input signals u(t) of port-Hamiltonian systems: recorded signals (samples at times, interpolated),
callables and constants; normalisation and sampling at given times."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import torch
from torch import Tensor, nn

from ..validation import as_tensor, check_finite, check_times
from .spline import SPLINE_BOUNDARIES, SplineBoundary, spline_slopes

__all__ = ["INTERPOLATIONS", "InputSignal", "RecordedInput", "TimeScaledSignal", "as_input_signal", "model_time_signal",
           "sample_inputs"]

Interpolation = Literal["zoh", "linear", "cubic"]
INTERPOLATIONS: tuple[str, ...] = ("zoh", "linear", "cubic")


class RecordedInput(nn.Module):
    r"""A recorded input signal: samples ``u (T, m)`` at times ``t (T,)``, interpolated in between.

    Args:
        t: strictly increasing sample times ``(T,)`` (T >= 2).
        u: the samples ``(T, m)`` (``(T,)`` for m = 1), finite.
        interpolation: ``"cubic"`` (default: the :math:`C^2` interpolating cubic spline,
            :mod:`phs_torch.dynamics.spline`; the choice for band-limited signals, which a measured
            excitation usually is), ``"linear"`` (continuous, exact for piecewise-linear signals) or
            ``"zoh"`` (zero-order hold: u(t) = u(t_k) on [t_k, t_{k+1}), as a digital-to-analogue
            converter holds it). The default is measured: on the Silverbox benchmark (a multisine up to
            a third of the Nyquist frequency) a simulated cubic model was far more accurate with the
            spline than with linear interpolation or zero-order hold (``experiments/silverbox_interpolation.py``, docs/silverbox.md).
        boundary: the spline's end conditions, ``"not-a-knot"`` (default; reproduces cubics) or
            ``"natural"`` (zero second derivative at both ends).

    ``u(t)`` for a scalar time (or any shape of times) returns ``(..., m)``; beyond the recorded span
    the end values are held (an adaptive solver's last step may overshoot the last output time: it
    interpolates back), while a rollout whose output times leave the span is refused before it starts
    (:meth:`check_covers`).
    """

    def __init__(self, t: Any, u: Any, interpolation: Interpolation = "cubic",
                 boundary: SplineBoundary = "not-a-knot") -> None:
        super().__init__()
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"`interpolation` must be one of {INTERPOLATIONS}; got {interpolation!r}")
        if boundary not in SPLINE_BOUNDARIES:
            raise ValueError(f"`boundary` must be one of {SPLINE_BOUNDARIES}; got {boundary!r}")
        times = check_times(t, "t (of the input)", min_points=2)
        values = as_tensor(u, "u", dtype=times.dtype, device=times.device)
        if values.dim() == 1:
            values = values.unsqueeze(-1)
        if values.dim() != 2 or values.shape[0] != times.shape[0]:
            raise ValueError(f"`u` must have shape (T, m) with T = {times.shape[0]} like `t`; got shape {tuple(values.shape)}")
        check_finite(values, "u")
        self.interpolation: Interpolation = interpolation
        self.register_buffer("times", times.clone())
        self.register_buffer("values", values.clone())
        # the spline's knot slopes (its pieces are evaluated in cubic Hermite form)
        slopes = spline_slopes(times, values, boundary) if interpolation == "cubic" else None
        self.register_buffer("slopes", slopes)

    @property
    def m(self) -> int:
        return self.values.shape[-1]

    def check_covers(self, t: Tensor, name: str = "t") -> None:
        """Refuse output times ``t`` outside the recorded span."""
        lo, hi = float(self.times[0]), float(self.times[-1])
        t_min, t_max = float(t.min()), float(t.max())
        tol = 1e-9 * max(1.0, abs(lo), abs(hi))
        if t_min < lo - tol or t_max > hi + tol:
            raise ValueError(
                f"`{name}` spans [{t_min:g}, {t_max:g}], outside the recorded input's span [{lo:g}, {hi:g}]"
            )

    def forward(self, t: Tensor) -> Tensor:
        t = torch.as_tensor(t, dtype=self.times.dtype, device=self.times.device)
        lo, hi = self.times[0], self.times[-1]
        T = self.times.shape[0]
        k = (torch.searchsorted(self.times, t.clamp(lo, hi), right=True) - 1).clamp(0, T - 2)
        t0, t1 = self.times[k], self.times[k + 1]
        u0, u1 = self.values[k], self.values[k + 1]
        if self.interpolation == "zoh":
            return torch.where((t >= t1).unsqueeze(-1), u1, u0)
        h = (t1 - t0).unsqueeze(-1)
        s = ((t - t0).unsqueeze(-1) / h).clamp(0, 1)
        if self.interpolation == "linear":
            return u0 + s * (u1 - u0)
        s2, s3 = s * s, s * s * s  # cubic Hermite basis with the spline's knot slopes
        return ((2 * s3 - 3 * s2 + 1) * u0 + (s3 - 2 * s2 + s) * h * self.slopes[k]
                + (-2 * s3 + 3 * s2) * u1 + (s3 - s2) * h * self.slopes[k + 1])


#: u(t): a :class:`RecordedInput`, a ``(t (T,), u (T, m))`` pair (recorded, cubic-spline interpolation), a
#: callable of the (scalar tensor) time returning ``(m,)`` (or ``(..., m)`` matching the state batch,
#: or a scalar when m = 1), a constant ``(m,)`` input, or None for no input.
InputSignal = RecordedInput | tuple[Any, Any] | Callable[[Tensor], Any] | Tensor | None


def as_input_signal(u: InputSignal, m: int) -> Callable[[Tensor], Tensor] | None:
    """Normalise an input specification to ``t -> (..., m)`` tensors (None: no input)."""
    if u is None:
        return None
    if m == 0:
        raise ValueError("an input `u` was given but the structure has no input matrix G")
    if isinstance(u, tuple) and len(u) == 2:
        u = RecordedInput(*u)
    if isinstance(u, RecordedInput):
        if u.m != m:
            raise ValueError(f"the recorded input `u` has {u.m} channel(s); the structure has m = {m} inputs")
        return u
    if callable(u) and not isinstance(u, Tensor):
        return _FiniteSignal(u)
    value = as_tensor(u, "u").reshape(-1)
    check_finite(value, "u")
    if value.numel() != m:
        raise ValueError(f"a constant input `u` must have {m} entries (m); got {value.numel()}")
    return lambda t: value


class TimeScaledSignal:
    """``s -> u(T s)``: a signal of the data's time read in a model's time :math:`s = t / T` (a model that
    integrates in standardised time). A recorded signal's span is checked in the data's time."""

    def __init__(self, signal: Callable[[Tensor], Tensor], T: Tensor | float) -> None:
        self.signal, self.T = signal, T

    def __call__(self, s: Tensor) -> Tensor:
        s = torch.as_tensor(s)
        return self.signal(s * torch.as_tensor(self.T).to(s))

    def check_covers(self, s: Tensor, name: str = "t") -> None:
        """Refuse model times ``s`` whose data times leave a recorded signal's span (nothing to check otherwise)."""
        if isinstance(self.signal, RecordedInput):
            self.signal.check_covers(s * torch.as_tensor(self.T).to(s), name)


def model_time_signal(u: InputSignal, m: int, T: Tensor | float) -> TimeScaledSignal | None:
    """The input ``u`` of the data's time (any :data:`InputSignal`) as a signal of the model time ``t / T``."""
    signal = as_input_signal(u, m)
    return None if signal is None else TimeScaledSignal(signal, T)


class _FiniteSignal:
    """A user's input callable whose every value is checked: a NaN/inf input raises at once (inside a
    rollout it would otherwise end in the solver's step-size underflow)."""

    def __init__(self, fn: Callable[[Tensor], Any]) -> None:
        self.fn = fn

    def __call__(self, t: Tensor) -> Tensor:
        out = self.fn(t)
        out = out if isinstance(out, Tensor) else torch.as_tensor(out, dtype=torch.as_tensor(t).dtype)
        if not bool(torch.isfinite(out).all()):
            raise ValueError(f"the input signal `u` returned a non-finite value at t = {float(torch.as_tensor(t).max()):g}")
        return out


def sample_inputs(u: Any, t: Tensor, name: str = "u") -> Tensor | None:
    """Inputs at the times ``t (N,)``: from a callable ``u(t)`` (scalar or ``(m,)`` per time) or from
    samples ``(N, m)`` / ``(N,)``; returns ``(N, m)`` or None."""
    if u is None:
        return None
    if callable(u) and not isinstance(u, Tensor):
        rows = [as_tensor(u(ti), f"{name}(t)", dtype=t.dtype).reshape(-1) for ti in t]
        out = torch.stack(rows).to(t.device)
    else:
        out = as_tensor(u, name, dtype=t.dtype, device=t.device)
        if out.dim() == 1:
            out = out.unsqueeze(-1)
    if out.dim() != 2 or out.shape[0] != t.shape[0]:
        raise ValueError(f"`{name}` must give one input row per time ({t.shape[0]}, m); got shape {tuple(out.shape)}")
    return check_finite(out, name)
