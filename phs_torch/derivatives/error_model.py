r"""The first step of the one recipe: derivative estimates with their joint error model.

:func:`estimate_with_error_model` returns the :class:`~phs_torch.derivatives.DerivativeEstimate` of a time-GP
per trajectory and its :class:`~phs_torch.derivatives.TimeGPJoint`, the joint posterior covariance of the
smoothed states and the derivatives (what the errors-in-variables noise of the regression is built from,
:mod:`phs_torch.noise.errors_in_variables`). The time kernel is a Matern-5/2 by default
(:func:`~phs_torch.derivatives.estimate_derivatives_matern`; ``"matern72"`` is the smoother alternative and
``"se"`` the SE time-GP of :func:`~phs_torch.derivatives.estimate_derivatives`), chosen on the
generalisation suite (``experiments/generalisation.py``). Measured derivatives have no time-GP and so no joint
error model: their variances (diagonal) are the error model.
"""

from __future__ import annotations

from typing import Any, Literal

from .estimate import DerivativeEstimate
from .exact import estimate_derivatives
from .banded import BandedJoint
from .joint import TimeGPJoint, se_joint
from .matern import estimate_derivatives_matern
from .measured import measured_derivatives

__all__ = ["TIME_KERNELS", "TimeKernel", "estimate_with_error_model"]

TimeKernel = Literal["matern52", "matern72", "se"]
TIME_KERNELS: tuple[str, ...] = ("matern52", "matern72", "se")


def estimate_with_error_model(t: Any, x: Any, *, time_kernel: TimeKernel = "matern52", dx: Any = None,
                              dx_var: Any = None, window: int | None = None,
                              band: int | None = None) -> tuple[DerivativeEstimate, TimeGPJoint | BandedJoint | None]:
    """``(estimate, joint)`` of the trajectories ``t`` (``(N,)`` or a list of ``(N_k,)``) and ``x`` (``(N, n)`` or a
    list of ``(N_k, n)``), in the data's units (see the module doc); with measured ``dx`` (and their variances
    ``dx_var``: None for exact, a scalar, or like ``x``) the estimate holds them and ``joint`` is None. With
    ``window`` (Matern kernels) the joint is the :class:`~phs_torch.derivatives.BandedJoint` of lags up to ``band``,
    long trajectories in windows (:func:`~phs_torch.derivatives.estimate_derivatives_matern`): the error model of
    large data, linear in N."""
    if time_kernel not in TIME_KERNELS:
        raise ValueError(f"`time_kernel` must be one of {TIME_KERNELS}; got {time_kernel!r}")
    if dx is not None:
        return measured_derivatives(t, x, dx, dx_var), None
    if window is not None:
        if time_kernel == "se":
            raise ValueError("`window`: the banded error model needs a Matern time kernel ('matern52' or 'matern72'); "
                             "got time_kernel='se'")
        return estimate_derivatives_matern(t, x, kind=time_kernel, window=window, band=band)
    if time_kernel == "se":
        estimate = estimate_derivatives(t, x)
        return estimate, se_joint(estimate)
    return estimate_derivatives_matern(t, x, kind=time_kernel)
