r"""From trajectories to GP-PHS training data.

Trajectories ``(t, x, u)`` become the regression data of a GP-PHS model: states, state
derivatives (estimated by time-GPs, or measured), their variances and the inputs at the same times.
The states fed to the PHS GP are the time-GP's smoothed states by default: the noisy observations
as exact inputs are an errors-in-variables bias (the damping comes out too large), the smoothed
ones reduce it.

The derivative variances become the observation noise of the PHS regression, inflated by default
by the integrated autocorrelation time tau of the time-GP's smoothing error
(:func:`~phs_torch.derivatives.smoothing_autocorrelation_time`): the estimates' errors are
correlated over about one time-GP lengthscale, so N of them carry the information of about N / tau
independent ones, while the regression treats them as independent.

Second-order data (``order=2``): only positions q ``(N, k)`` are measured; the state is
``x = (q, q')`` and its derivative ``(q', q'')``, both from the time-GP of q
(:mod:`phs_torch.derivatives.orders`). The first k rows of every target, ``dq/dt``, are the
velocity states themselves: given the states they carry no error of their own, so their regression
noise is zero (the models' learned noise remains). ``standardize=True`` maps everything to the units of
:class:`~phs_torch.derivatives.units.SecondOrderUnits` (kept in :attr:`PHSData.units`), which keep
``dq/dtau = p`` and so the known interconnection ``J = [[0, I], [-I, 0]]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor
from torch.utils.data import TensorDataset

from .derivatives import (
    BandedJoint,
    DerivativeEstimate,
    TimeGPJoint,
    TimeKernel,
    estimate_derivatives,
    estimate_with_error_model,
    measured_derivatives,
    smoothing_autocorrelation_time,
)
from .derivatives.inputs import check_order, first_device, validated_trajectories
from .derivatives.units import SecondOrderUnits
from .dynamics import sample_inputs
from .validation import as_trajectory_list

__all__ = ["PHSData", "as_dataset", "is_noise_scale", "prepare_data", "standardized"]

StateChoice = Literal["smoothed", "observed"]
NoiseScale = float | Literal["auto"]


@dataclass(frozen=True)
class PHSData:
    """Training data of a GP-PHS model (all trajectories concatenated, N rows).

    Attributes:
        x: ``(N, n)`` states the PHS GP sees (smoothed or observed).
        dx: ``(N, n)`` state derivatives (the model subtracts ``G(x) u``).
        dx_var: ``(N, n)`` their variances (0 for exact measured derivatives).
        u: ``(N, m)`` inputs, or None.
        estimate: the full :class:`~phs_torch.derivatives.DerivativeEstimate`.
        noise_scale: ``(N, n)`` factors on ``dx_var`` for the regression noise (see the module doc).
        units: the standardised units of second-order data (``prepare_data(..., standardize=True)``), in
            which x, dx, dx_var and u are given; None: the data's own units.
        joint: the time-GP's joint error model of smoothed states and derivatives
            (:func:`~phs_torch.derivatives.estimate_with_error_model`, ``prepare_data(..., error_model=...)``),
            which the one recipe's errors-in-variables noise is built from; None without one.
    """

    x: Tensor
    dx: Tensor
    dx_var: Tensor
    u: Tensor | None
    estimate: DerivativeEstimate
    noise_scale: Tensor | None = None
    units: SecondOrderUnits | None = None
    joint: TimeGPJoint | BandedJoint | None = None

    @property
    def num_points(self) -> int:
        return self.x.shape[0]

    @property
    def regression_noise(self) -> Tensor:
        """The observation-noise variances of the PHS regression, ``dx_var * noise_scale``: ``(N, n)``."""
        return self.dx_var if self.noise_scale is None else self.dx_var * self.noise_scale

    def subset(self, index: Tensor | slice) -> "PHSData":
        """Rows ``index`` of x, dx, dx_var, u and noise_scale (the estimate is kept whole)."""
        return PHSData(
            self.x[index], self.dx[index], self.dx_var[index], None if self.u is None else self.u[index],
            self.estimate, None if self.noise_scale is None else self.noise_scale[index], self.units, self.joint,
        )


def _input_rows(u: Any, times: list[Tensor]) -> Tensor | None:
    """Inputs ``(N, m)`` at the (validated) times of every trajectory, concatenated; None without input."""
    if u is None:
        return None
    if callable(u) and not isinstance(u, Tensor):
        return sample_inputs(u, torch.cat(times))
    parts = as_trajectory_list(u, "u")
    if len(parts) != len(times):
        raise ValueError(f"`u` must list {len(times)} trajectories like `x`; got {len(parts)}")
    many = len(parts) > 1
    return torch.cat([sample_inputs(p, tk, f"u[{k}]" if many else "u") for k, (p, tk) in enumerate(zip(parts, times))])


def is_noise_scale(value: Any) -> bool:
    """Whether ``value`` is a valid ``noise_scale``: ``"auto"`` or a positive number (not a bool)."""
    if value == "auto":
        return True
    return not isinstance(value, bool) and isinstance(value, (int, float)) and value > 0


def prepare_data(
    t: Any,
    x: Any,
    *,
    u: Any = None,
    dx: Any = None,
    dx_var: Any = None,
    states: StateChoice = "smoothed",
    estimator: Callable[..., DerivativeEstimate] = estimate_derivatives,
    return_covariance: bool = False,
    noise_scale: NoiseScale = "auto",
    order: int = 1,
    standardize: bool = False,
    error_model: TimeKernel | None = None,
    error_window: int | None = None,
    error_band: int | None = None,
) -> PHSData:
    """Turn one or several trajectories into GP-PHS training data.

    Args:
        t: times ``(N,)`` or a list of ``(N_k,)`` (strictly increasing, regular or irregular).
        x: states ``(N, n)`` or a list of ``(N_k, n)``.
        u: inputs: a callable ``u(t)``, samples ``(N, m)``, or a list of per-trajectory samples;
            None for no input.
        dx: measured derivatives (same layout as ``x``); None to estimate them with time-GPs.
        dx_var: variances of measured derivatives (scalar or like ``dx``).
        states: ``"smoothed"`` (time-GP posterior mean, default) or ``"observed"``.
        estimator: the derivative estimator (default :func:`estimate_derivatives`).
        return_covariance: ask the estimator for the full derivative covariance too.
        noise_scale: factor on the derivative variances for the regression noise: ``"auto"``
            (default) the integrated autocorrelation time of each trajectory's smoothing error (the
            largest over components; 1 for measured derivatives), or a positive number.
        order: 1 (``x`` are the states) or 2 (``x`` are positions q ``(N, k)``: the state is
            ``(q, q')``, see the module doc; the estimator is called with ``order=2``).
        standardize: for ``order=2``, map states, derivatives, variances and inputs to the standardised
            units :attr:`PHSData.units` (see the module doc).
        error_model: None, or the time kernel (``"matern52"``, ``"matern72"``, ``"se"``) of the one recipe's
            estimate with its joint error model (:func:`~phs_torch.derivatives.estimate_with_error_model`, kept
            in :attr:`PHSData.joint`; first order; ``estimator`` is then not used).
        error_window: with ``error_model``, the banded error model of large data: time-GP windows of this many
            points (a :class:`~phs_torch.derivatives.BandedJoint` in :attr:`PHSData.joint`, for the variational
            model); None: the dense one. ``error_band``: its band (lags; None: the estimator's rule).
    """
    if states not in ("smoothed", "observed"):
        raise ValueError(f"`states` must be 'smoothed' or 'observed'; got {states!r}")
    if not is_noise_scale(noise_scale):
        raise ValueError(f"`noise_scale` must be 'auto' or a positive number; got {noise_scale!r}")
    order = check_order(order)
    if order == 2 and dx is not None:
        raise ValueError("`dx` (measured derivatives) needs order=1; order=2 estimates (q', q'') from the positions")
    if standardize and order != 2:
        raise ValueError("`standardize` needs order=2 (it keeps the structure of second-order states only)")
    # inputs are checked against the validated times before any estimation work
    ts, _ = validated_trajectories(t, x, torch.float64, first_device(t, x))
    u_rows = _input_rows(u, ts)
    if error_model is not None and order != 1:
        raise ValueError("`error_model` needs order=1 (the joint error model is of first-order estimates)")
    joint = None
    if error_model is not None:
        est, joint = estimate_with_error_model(t, x, time_kernel=error_model, dx=dx, dx_var=dx_var, window=error_window,
                                               band=error_band)
    elif dx is None:
        # only estimators that can return the covariance (or the second order) need to accept the keyword
        options: dict[str, Any] = {"return_covariance": True} if return_covariance else {}
        if order == 2:
            options["order"] = 2
        est = estimator(t, x, **options)
        if est.order != order:
            raise ValueError(f"the estimator returned an estimate of order {est.order}; order={order} was asked for")
    else:
        est = measured_derivatives(t, x, dx, dx_var)
    xs = est.x_smooth if states == "smoothed" else est.x
    if noise_scale == "auto":
        if dx is None:
            tau = smoothing_autocorrelation_time(est).max(-1).values  # (K,): per trajectory
            scale = tau[est.trajectory].unsqueeze(-1).expand_as(est.dx_var).clone()
        else:
            scale = torch.ones_like(est.dx_var)
    else:
        scale = torch.full_like(est.dx_var, float(noise_scale))
    if order == 2:  # dq/dt are the velocity states themselves (see the module doc)
        scale[:, : est.dx.shape[1] // 2] = 0.0
    data = PHSData(x=xs, dx=est.dx, dx_var=est.dx_var, u=u_rows, estimate=est, noise_scale=scale, joint=joint)
    return standardized(data) if standardize else data


def standardized(data: PHSData, units: SecondOrderUnits | None = None) -> PHSData:
    """Second-order ``data`` in standardised units (:class:`~phs_torch.derivatives.units.SecondOrderUnits`;
    default: those of the data themselves), with :attr:`PHSData.units` set. The estimate stays in data units."""
    if data.estimate.order != 2:
        raise ValueError("`data` must be second-order (prepare_data(..., order=2)) to be standardised")
    if data.units is not None:
        raise ValueError("`data` is standardised already")
    k = data.x.shape[1] // 2
    if units is None:
        units = SecondOrderUnits.from_data(data.x[:, :k], data.x[:, k:], data.u)
    factor = units.derivative_scale().to(data.dx)
    return PHSData(
        x=units.states(data.x[:, :k], data.x[:, k:]),
        dx=data.dx * factor,
        dx_var=data.dx_var * factor.square(),
        u=None if data.u is None else units.inputs(data.u),
        estimate=data.estimate,
        noise_scale=data.noise_scale,
        units=units,
    )


def as_dataset(data: PHSData) -> TensorDataset:
    r"""Minibatch view of the data: a ``TensorDataset`` of rows ``(x (n,), dx (n,), u (m,), noise (n,))``
    (``u`` of width 0 without input; :attr:`PHSData.regression_noise` as noise). The training loops form
    the targets :math:`y = \dot x - G(x) u` per batch (:meth:`~phs_torch.structure.PHSStructure.drift_targets`),
    so that learnable entries of G are fitted with the rest."""
    if not isinstance(data, PHSData):
        raise TypeError(f"`data` must be a PHSData (from phs_torch.prepare_data); got {type(data).__name__}")
    u = data.u if data.u is not None else data.x.new_zeros(data.num_points, 0)
    return TensorDataset(data.x, data.dx, u, data.regression_noise)
