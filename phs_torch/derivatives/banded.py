r"""The joint error model of long trajectories: the time-GP's posterior covariances within a band of lags.

The errors-in-variables noise of the GP-PHS regression (:mod:`phs_torch.noise.errors_in_variables`) is built
from the joint posterior covariances of the smoothed states and the derivatives,
:math:`C_{xx}, C_{dx}, C_{dd}` (:class:`~phs_torch.derivatives.TimeGPJoint`), which are dense
:math:`N_k \times N_k` per trajectory and component. Their entries decay over a few time-GP lengthscales, so for
long trajectories only the lags :math:`0 \le d \le w` are kept (:class:`BandedJoint`), each from the exact
posterior given a window of the data around the later point (as the windowed estimator,
:mod:`phs_torch.derivatives.windowed`): window k keeps the rows between the midpoints of its overlaps with its
neighbours, so that with an overlap of at least 2w every kept row has its w predecessors inside its window. The
cost is :math:`O(N W^2)` time and :math:`O(N w)` memory per component instead of :math:`O(N_k^3)` and
:math:`O(N_k^2)`; the regression's noise is then the banded covariance of
:func:`~phs_torch.noise.errors_in_variables_band`, whitened by a block innovations (Vecchia) filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .joint import TimeGPJoint, joint_posterior
from .layout import window_layout

__all__ = ["DEFAULT_BAND", "BandedJoint", "banded_joint_posterior", "lags_of"]

#: the band kept when a dense joint error model is cut to one (lags; the windowed estimator chooses its own from
#: the time-GP's lengthscales, :func:`~phs_torch.derivatives.matern.band_width`)
DEFAULT_BAND = 16


def lags_of(C: Tensor, width: int) -> Tensor:
    """``(..., N, width + 1)``: entry ``[t, d] = C[t, t - d]`` of ``C (..., N, N)`` (0 where ``t < d``)."""
    N = C.shape[-1]
    out = C.new_zeros(*C.shape[:-1], width + 1)
    for d in range(min(width, N - 1) + 1):
        out[..., d:, d] = torch.diagonal(C, offset=-d, dim1=-2, dim2=-1)
    return out


@dataclass
class BandedJoint:
    r"""Per trajectory k the joint posterior covariances at lags ``d = 0..w`` between a point t and its
    predecessor t - d, each ``(n, N_k, w + 1)`` (one row per component; zero where ``t < d``), in the data's
    units: ``xx[j, t, d] = cov(x_j(t), x_j(t-d))``, ``dx[j, t, d] = cov(dx_j(t), x_j(t-d))``,
    ``xd[j, t, d] = cov(x_j(t), dx_j(t-d))`` and ``dd[j, t, d] = cov(dx_j(t), dx_j(t-d))``."""

    xx: list[Tensor]
    dx: list[Tensor]
    xd: list[Tensor]
    dd: list[Tensor]

    @property
    def width(self) -> int:
        """w, the largest lag kept."""
        return self.xx[0].shape[-1] - 1

    @classmethod
    def from_dense(cls, joint: TimeGPJoint, width: int) -> BandedJoint:
        """The lags ``0..width`` of a dense :class:`~phs_torch.derivatives.TimeGPJoint` (the others dropped)."""
        return cls([lags_of(c, width) for c in joint.Cxx], [lags_of(c, width) for c in joint.Cdx],
                   [lags_of(c.mT, width) for c in joint.Cdx], [lags_of(c, width) for c in joint.Cdd])

    def scaled(self, state: Tensor, rate: Tensor) -> BandedJoint:
        """The covariances of ``x / state`` and ``dx / rate`` (per component ``(n,)`` scales)."""
        a = (1.0 / state)[:, None, None]
        b = (1.0 / rate)[:, None, None]
        return BandedJoint([c * a * a for c in self.xx], [c * a * b for c in self.dx], [c * a * b for c in self.xd],
                           [c * b * b for c in self.dd])

    def cat(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """All trajectories concatenated along the points: four ``(n, N, w + 1)`` tensors."""
        return tuple(torch.cat(c, dim=1) for c in (self.xx, self.dx, self.xd, self.dd))  # type: ignore[return-value]


def banded_joint_posterior(kind: str, s: Tensor, y: Tensor, ell: Tensor, sf2: Tensor, s2: Tensor, c: Tensor, *,
                           width: int, window: int, overlap: int | None = None,
                           chunk: int = 16) -> tuple[Tensor, Tensor, list[Tensor]]:
    r"""Posterior means ``x, dx (n, N)`` and the band ``[xx, dx, xd, dd]`` (each ``(n, N, width + 1)``) of one
    trajectory's time-GP (per-component hyperparameters ``(n,)`` as for
    :func:`~phs_torch.derivatives.joint_posterior`) at times ``s (N,)`` for data ``y (n, N)``, from the exact
    posteriors of windows of ``window`` points overlapping by ``overlap`` (at least and by default ``2 width``; see
    the module doc), ``chunk`` windows per batched Cholesky."""
    n, N = y.shape
    if N <= window:  # one window: the exact posterior
        post = joint_posterior(kind, s, y, ell, sf2, s2, c)
        return post["x"], post["dx"], [lags_of(post["Cxx"], width), lags_of(post["Cdx"], width),
                                       lags_of(post["Cdx"].mT, width), lags_of(post["Cdd"], width)]
    overlap = max(2 * width, overlap or 0)
    if overlap >= window:
        raise ValueError(f"`window` ({window}) must exceed the overlap ({overlap}, at least twice the band {width})")
    starts, bounds, W = window_layout(N, window, overlap)
    owner = torch.repeat_interleave(torch.arange(starts.shape[0]), bounds[1:] - bounds[:-1])
    local = torch.arange(N) - starts[owner]  # each row's index in the window that keeps it
    x_mean, dx_mean = y.new_empty(n, N), y.new_empty(n, N)
    band = [y.new_zeros(n, N, width + 1) for _ in range(4)]
    offsets = torch.arange(W)
    lag = torch.arange(width + 1)
    for m0 in range(0, starts.shape[0], chunk):
        m1 = min(starts.shape[0], m0 + chunk)
        idx = (starts[m0:m1, None] + offsets).to(s.device)  # (B, W)
        sw = s[idx]
        post = joint_posterior(kind, sw - sw[:, :1], y[:, idx].transpose(0, 1), ell, sf2, s2, c)  # (B, n, W, W)
        r0, r1 = int(bounds[m0]), int(bounds[m1])
        w, j = (owner[r0:r1] - m0).to(s.device), local[r0:r1].to(s.device)
        x_mean[:, r0:r1] = post["x"][w, :, j].mT
        dx_mean[:, r0:r1] = post["dx"][w, :, j].mT
        back = (j[:, None] - lag.to(s.device)).clamp_min(0)  # (R, w + 1): the predecessors' window rows
        valid = (j[:, None] >= lag.to(s.device)).to(y.dtype)
        for out, C, transpose in zip(band, ("Cxx", "Cdx", "Cdx", "Cdd"), (False, False, True, False)):
            M = post[C].mT if transpose else post[C]
            out[:, r0:r1] = (M[w[:, None], :, j[:, None], back] * valid[..., None]).permute(2, 0, 1)
    return x_mean, dx_mean, band
