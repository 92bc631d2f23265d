r"""Trajectory bands: roll out S sampled port-Hamiltonian models from B initial states at once.

One ``torchdiffeq.odeint`` call integrates the state ``(S, B, n)`` (the adaptive step is shared by the
batch); the result holds the sample trajectories ``(T, S, B, n)``, their mean, central quantile bands
at chosen levels and each sample's energy :math:`H_s(x_s(t))` ``(T, S, B)`` along its own trajectory.

The bands are only as honest as the model's noise model: the derivative estimates' errors are
correlated over about one time-GP lengthscale, which :func:`~phs_torch.data.prepare_data` accounts
for by default (see :mod:`phs_torch.data`)::

    data = prepare_data(t, x, u=u)
    model = ExactPHSModel.from_data(data, structure)
    fit_exact(model)
    bands = sample_rollout(sample_hamiltonians(model, 64), x0, t_eval)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor

from ..dynamics import InputSignal, RecordedInput, model_time_options, model_time_signal, rollout
from ..sampling import GradientMethod, SampledPHS, SampleVectorField
from ..validation import as_tensor, check_finite, check_times

__all__ = ["DEFAULT_LEVELS", "TrajectoryBands", "quantiles", "sample_rollout"]

DEFAULT_LEVELS: tuple[float, ...] = (0.5, 0.8, 0.9, 0.95)


def quantiles(values: Tensor, q: Tensor, dim: int = 0) -> Tensor:
    r"""Quantiles ``q (Q,)`` of S samples ``values`` along ``dim``: ``(Q, *shape without dim)``.

    The q-quantile is read at the (1-based) order-statistic position :math:`q (S + 1)`, interpolated
    linearly and clamped to the sample range (Hyndman & Fan 1996, definition 6; numpy's
    ``method="weibull"``). For exchangeable draws a further draw falls below the k-th order statistic with
    probability k / (S + 1), so the band between the :math:`(1 \mp \text{level})/2` quantiles contains a new
    draw from the same distribution with probability ``level`` for any S. ``torch.quantile``'s positions
    :math:`1 + q (S - 1)` (definition 7) make that band too narrow for small S: 92.1 % instead of 95 % with
    S = 64 (87.2 / 77.5 / 48.5 % at 90 / 80 / 50 %). A level needs :math:`S \ge 2 / (1 - \text{level}) - 1`
    samples (39 for 95 %); with fewer its band is the sample range, which covers (S - 1) / (S + 1).
    """
    v = values.movedim(dim, 0).sort(0).values
    S = v.shape[0]
    pos = (q.to(v.dtype) * (S + 1) - 1).clamp(0, S - 1)  # 0-based
    lo = pos.floor().long().clamp(0, S - 1)
    hi = (lo + 1).clamp(max=S - 1)
    frac = (pos - lo.to(v.dtype)).reshape(-1, *([1] * (v.dim() - 1)))
    return v[lo] + frac * (v[hi] - v[lo])


def _check_levels(levels: Sequence[float]) -> tuple[float, ...]:
    out = tuple(float(level) for level in levels)
    if not out or any(not 0.0 < level < 1.0 for level in out):
        raise ValueError(f"`levels` must be nominal coverages in (0, 1); got {levels!r}")
    return out


@dataclass
class TrajectoryBands:
    r"""Sampled trajectories and their central quantile bands.

    Attributes:
        t: ``(T,)`` output times.
        trajectories: ``(T, S, B, n)`` sample trajectories.
        energy: ``(T, S, B)`` each sample's Hamiltonian along its own trajectory, :math:`H_s(x_s(t))`
            (None when the rollout was asked for none).
        levels: nominal coverages of the bands, e.g. ``(0.5, 0.8, 0.9, 0.95)``.
        mean: ``(T, B, n)`` mean over samples.
        lower, upper: ``(L, T, B, n)`` the :math:`(1 \mp \text{level})/2` quantiles over samples.
    """

    t: Tensor
    trajectories: Tensor
    energy: Tensor | None
    levels: tuple[float, ...]
    mean: Tensor
    lower: Tensor
    upper: Tensor

    @classmethod
    def from_trajectories(
        cls, t: Tensor, trajectories: Tensor, energy: Tensor | None, levels: Sequence[float] = DEFAULT_LEVELS
    ) -> TrajectoryBands:
        """Bands at ``levels`` from ``trajectories (T, S, B, n)`` and ``energy (T, S, B)``."""
        levels = _check_levels(levels)
        lv = torch.tensor(levels, dtype=trajectories.dtype, device=trajectories.device)
        q = quantiles(trajectories, torch.cat([(1 - lv) / 2, (1 + lv) / 2]), dim=1)
        L = len(levels)
        return cls(t, trajectories, energy, levels, trajectories.mean(1), q[:L], q[L:])

    @property
    def num_samples(self) -> int:
        return self.trajectories.shape[1]

    def _index(self, level: float) -> int:
        for i, lv in enumerate(self.levels):
            if abs(lv - level) < 1e-12:
                return i
        raise ValueError(f"`level` {level} is not one of the computed levels {self.levels}")

    def band(self, level: float) -> tuple[Tensor, Tensor]:
        """``(lower, upper)``, each ``(T, B, n)``, of the band at nominal coverage ``level``."""
        i = self._index(level)
        return self.lower[i], self.upper[i]

    def _window(self, t_max: float | None) -> Tensor:
        return torch.ones_like(self.t, dtype=torch.bool) if t_max is None else self.t <= t_max + 1e-9

    def coverage(self, truth: Any, level: float | None = None, t_max: float | None = None) -> dict[float, float] | float:
        """Fraction of the (time, initial state, component) points where ``truth`` lies in the band.

        Args:
            truth: ``(T, B, n)`` (or ``(T, n)`` for B = 1) reference trajectories on the same times.
            level: one level (returns a float) or None for all (a dict level -> coverage).
            t_max: only times ``t <= t_max``.
        """
        truth = as_tensor(truth, "truth", dtype=self.mean.dtype, device=self.mean.device)
        if truth.dim() == self.mean.dim() - 1:
            truth = truth.unsqueeze(-2)
        if truth.shape != self.mean.shape:
            raise ValueError(f"`truth` must have shape {tuple(self.mean.shape)} (T, B, n); got {tuple(truth.shape)}")
        w = self._window(t_max)
        inside = (truth[w] >= self.lower[:, w]) & (truth[w] <= self.upper[:, w])  # (L, T', B, n)
        cov = inside.flatten(1).to(truth.dtype).mean(1)
        if level is not None:
            return float(cov[self._index(level)])
        return {lv: float(c) for lv, c in zip(self.levels, cov)}

    def width(self, level: float, t_max: float | None = None) -> float:
        """Mean band width ``upper - lower`` over times ``t <= t_max``, initial states and components."""
        lo, hi = self.band(level)
        w = self._window(t_max)
        return float((hi[w] - lo[w]).mean())


def sample_rollout(
    samples: SampledPHS,
    x0: Any,
    t: Any,
    u: InputSignal = None,
    *,
    levels: Sequence[float] = DEFAULT_LEVELS,
    gradient: GradientMethod = "closed_form",
    energy: Literal["integrate", "evaluate"] | None = "integrate",
    method: str = "dopri5",
    rtol: float = 1e-6,
    atol: float = 1e-8,
    options: dict[str, Any] | None = None,
    process_noise: Any = None,
) -> TrajectoryBands:
    r"""Roll out every sample path from every initial state in one batched torchdiffeq call.

    Args:
        samples: S Hamiltonian samples (:func:`~phs_torch.sampling.sample_hamiltonians`).
        x0: initial states ``(B, n)`` or ``(n,)`` (B = 1), shared by all samples.
        t: output times ``(T,)``, strictly increasing.
        u: input signal ``u(t)`` (see :data:`~phs_torch.rollout.InputSignal`), None for none.
        levels: nominal coverages of the central quantile bands.
        gradient: ``"closed_form"`` (default, fast) or ``"autograd"`` gradients of :math:`H_s`.
        energy: how :math:`H_s(x_s(t))` is obtained. ``"integrate"`` (default): the power balance
            :math:`\dot E_s = \nabla H_s^\top f_s` is integrated with the states from
            :math:`E_s(0) = H_s(x_0)` (nearly free: the vector field has :math:`\nabla H_s` already;
            exact up to the solver tolerance). ``"evaluate"``: :math:`H_s` evaluated at every output
            state (exact; about three times the cost of the rollout on a dense output grid). None: no energy.
        method, rtol, atol, options: passed to ``torchdiffeq.odeint`` (the defaults keep the
            integration error ~1e-5, far below the band widths and the model error ~1e-2).
        process_noise: None, or a forcing of the state derivative per sample, ``(T, S, n)`` (or
            ``(T, S, B, n)``) at the output times, held over each output interval (zero-order hold):
            e.g. draws of a learned equation error (:meth:`~phs_torch.noise.RegressionNoise.sample`), so
            that the bands carry the model's process noise as well as its uncertainty about H. Use a
            fixed-step solver aligned with the output grid (``method="rk4", options={"step_size": dt / k,
            "perturb": True}``): the forcing jumps at every output time.

    Returns:
        :class:`TrajectoryBands` with trajectories ``(T, S, B, n)``.
    """
    if not isinstance(samples, SampledPHS):
        raise TypeError(f"`samples` must be HamiltonianSamples (or another SampledPHS, e.g. a composite's); got "
                        f"{type(samples).__name__}")
    levels = _check_levels(levels)
    ref = samples.reference
    n, S = samples.n, samples.num_samples
    x0 = check_finite(as_tensor(x0, "x0", dtype=ref.dtype, device=ref.device), "x0")
    if x0.dim() == 1:
        x0 = x0.unsqueeze(0)
    if x0.dim() != 2 or x0.shape[-1] != n:
        raise ValueError(f"`x0` must have shape (B, {n}) or ({n},); got shape {tuple(x0.shape)}")
    t = check_times(t, "t", min_points=1, dtype=ref.dtype, device=ref.device)
    if energy not in ("integrate", "evaluate", None):
        raise ValueError(f"`energy` must be 'integrate', 'evaluate' or None; got {energy!r}")
    forcing = None if process_noise is None else _process_noise(process_noise, t, S, x0.shape[0], n)  # (T, S, B, n)
    tf = samples.transform
    if tf is not None:  # integrate in the model's units and time (the tolerances mean the same in any units)
        samples, data_x0, x0, data_t, t = samples.in_model_units(), x0, tf.states(x0), t, tf.time(t)
        u = model_time_signal(u, samples.structure.m, tf.T)
        options = model_time_options(options, tf.T)
        forcing = None if forcing is None else tf.derivatives(forcing)
    field: SampleVectorField | _ForcedField = samples.vector_field(u, gradient)
    if forcing is not None:  # held over each output interval
        field = _ForcedField(field, RecordedInput(t, forcing.reshape(t.shape[0], -1), "zoh"))
    start = x0.expand(S, *x0.shape).clone()  # (S, B, n)
    kw = dict(method=method, rtol=rtol, atol=atol, options=options)
    with torch.no_grad():
        if energy == "integrate":
            start = torch.cat([start, samples.evaluate(start).unsqueeze(-1)], -1)  # (S, B, n + 1)
            out = rollout(_EnergyField(field), start, t, **kw)
            traj, H = out[..., :n], out[..., n]
        else:
            traj = rollout(field, start, t, **kw)
            H = samples.evaluate(traj.movedim(1, 0)).movedim(0, 1) if energy == "evaluate" else None
    if tf is not None:
        t, traj, H = data_t, tf.data_states(traj), None if H is None else tf.data_energy(H)
        traj[0] = data_x0  # the initial states as given (not through the units' round trip)
    return TrajectoryBands.from_trajectories(t, traj, H, levels)


def _process_noise(value: Any, t: Tensor, S: int, B: int, n: int) -> Tensor:
    """The forcing ``(T, S, n)`` / ``(T, S, B, n)`` on the output times, checked, as ``(T, S, B, n)``."""
    e = check_finite(as_tensor(value, "process_noise", dtype=t.dtype, device=t.device), "process_noise")
    if e.dim() == 3:
        e = e.unsqueeze(2).expand(-1, -1, B, -1)
    if e.shape != (t.shape[0], S, B, n):
        raise ValueError(f"`process_noise` must have shape (T, S, n) = ({t.shape[0]}, {S}, {n}) or (T, S, B, n); got "
                         f"{tuple(torch.as_tensor(value).shape)}")
    if t.shape[0] < 2:
        raise ValueError("`process_noise` needs at least two output times (it is held over the output intervals)")
    return e


class _ForcedField(torch.nn.Module):
    """A sample vector field plus a per-sample forcing e(t) (``(S, B, n)``, zero-order hold)."""

    def __init__(self, field: SampleVectorField, forcing: RecordedInput) -> None:
        super().__init__()
        self.field, self.forcing = field, forcing

    @property
    def input_signal(self) -> Any:
        return self.field.input_signal

    def with_gradient(self, t: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
        dx, grad = self.field.with_gradient(t, x)
        return dx + self.forcing(t).view(x.shape), grad

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        return self.with_gradient(t, x)[0]


class _EnergyField(torch.nn.Module):
    r"""The augmented field :math:`(f_s(x), \nabla H_s(x)^\top f_s(x))` for states ``(S, B, n + 1)``."""

    def __init__(self, field: SampleVectorField | _ForcedField) -> None:
        super().__init__()
        self.field = field

    @property
    def input_signal(self) -> Any:
        return self.field.input_signal

    def forward(self, t: Tensor, z: Tensor) -> Tensor:
        dx, grad = self.field.with_gradient(t, z[..., :-1])
        return torch.cat([dx, (grad * dx).sum(-1, keepdim=True)], -1)
