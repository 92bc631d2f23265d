r"""The joint error model of long trajectories: the time-GP's posterior covariances within a band of lags.

The errors-in-variables noise of the GP-PHS regression (:mod:`phs_torch.noise.errors_in_variables`) is built
from the joint posterior covariances of the smoothed states and the derivatives,
:math:`C_{xx}, C_{dx}, C_{dd}` (:class:`~phs_torch.derivatives.TimeGPJoint`), which are dense
:math:`N_k \times N_k` per trajectory and component. Their entries decay over a few time-GP lengthscales, so for
long trajectories only the lags :math:`0 \le d \le w` are kept (:class:`BandedJoint`), each from the exact
posterior given a window of the data around the later point (as the windowed estimator,
:mod:`phs_torch.derivatives.windowed`): window k keeps the rows between the midpoints of its overlaps with its
neighbours, so that with an overlap of at least 2w every kept row has its w predecessors inside its window. The
windowed estimator overlaps them by twice the posterior's reach plus the band (:func:`posterior_reach`: dense,
precise data make the posterior's equivalent kernel far narrower than the prior's lengthscale), and windows on the
same time grid (uniform sampling) share one set of posterior operators, so each costs a matrix product. The
cost is :math:`O(N W^2)` time and :math:`O(N w)` memory per component instead of :math:`O(N_k^3)` and
:math:`O(N_k^2)`; the regression's noise is then the banded covariance of
:func:`~phs_torch.noise.errors_in_variables_band`, whitened by a block innovations (Vecchia) filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .joint import TimeGPJoint, joint_posterior, posterior_operators, stationary_terms
from .layout import window_layout

__all__ = ["DEFAULT_BAND", "BandedJoint", "banded_joint_posterior", "lags_of", "posterior_reach"]

#: the band kept when a dense joint error model is cut to one (lags; the windowed estimator chooses its own from
#: the time-GP's lengthscales, :func:`~phs_torch.derivatives.matern.band_width`)
DEFAULT_BAND = 16

_REACH_TOL = 1e-6  # posterior weights below this fraction of their largest are beyond the reach
_SAME_GRID = 1e-10  # windows whose time grids differ by less (relative to the window's span) share the operators
_SHARED_CHUNK = 512  # windows per batched product on a shared grid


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


def _grid_key(grid: Tensor) -> tuple[float, bytes]:
    """A window grid's key for the operator cache: its span and its times relative to it to ``_SAME_GRID``."""
    span = float(grid[-1] - grid[0])
    return span, torch.round((grid - grid[0]) / (span * _SAME_GRID)).to(torch.int64).cpu().numpy().tobytes()


def _rounded(*values: Tensor) -> tuple[tuple[float, ...], ...]:
    """Hyperparameters as a cache key, to 12 significant digits."""
    return tuple(tuple(float(f"{v:.12g}") for v in value.tolist()) for value in values)


def posterior_reach(kind: str, ell: Tensor, sf2: Tensor, s2: Tensor, step: float, cap: int,
                    cache: dict | None = None) -> int:
    r"""The reach of a time-GP's posterior in sample steps: the largest offset ``d`` at which the weight of a
    datum in the posterior means of :math:`x(t)` and :math:`\dot x(t)`, :math:`(K + s^2 I)^{-1} k(t)` and
    :math:`(K + s^2 I)^{-1} k'(t)` on a uniform grid of spacing ``step`` around t, is at least ``1e-6`` of the
    largest weight; the most of the components (hyperparameters ``(n,)``), at most ``cap``.

    The posterior's equivalent kernel (Silverman 1984; Rasmussen & Williams 2006, Sec. 2.6) is much narrower than
    the prior's lengthscale when the data are dense and precise, so windows need to overlap by the reach only.
    The grid around t is doubled until the reach lies within its inner half (the truncation then no longer
    moves it); ``cache``: a dict that keeps the reach for later calls with the same hyperparameters."""
    key = ("reach", kind, float(f"{step:.12g}"), cap, *_rounded(ell, s2 / sf2))
    if cache is not None and key in cache:
        return cache[key]
    reach = _reach(kind, ell, s2 / sf2, step, cap)
    if cache is not None:
        cache[key] = reach
    return reach


def _reach(kind: str, ell: Tensor, ratio: Tensor, step: float, cap: int) -> int:
    """:func:`posterior_reach` for unit signal variance and noise variance ``ratio (n,)``."""
    half = 32
    while True:
        half = min(half, cap)
        grid = torch.arange(-half, half + 1, dtype=ell.dtype, device=ell.device) * step
        tau = (grid[:, None] - grid[None, :]).unsqueeze(0)
        K, D, _ = stationary_terms(kind, tau, ell[:, None, None], torch.ones_like(ell)[:, None, None])
        L, info = torch.linalg.cholesky_ex(K + ratio[:, None, None] * torch.eye(grid.numel(), dtype=ell.dtype,
                                                                                   device=ell.device))
        weights = torch.cholesky_solve(torch.stack([K[:, :, half], D[:, half, :]], dim=-1), L).abs()  # (n, P, 2)
        relative = (weights / weights.amax(dim=1, keepdim=True)).amax(dim=(0, 2))  # (P,)
        if bool(info.any()) or not bool(torch.isfinite(relative).all()):
            return cap  # (a numerically singular prior, e.g. no noise: the reach is not resolved, keep the cap)
        offsets = (torch.arange(grid.numel(), device=ell.device) - half).abs()
        reach = int(offsets[relative >= _REACH_TOL].max())
        if reach <= half // 2 or half >= cap:
            return min(reach, cap)
        half *= 2


def banded_joint_posterior(kind: str, s: Tensor, y: Tensor, ell: Tensor, sf2: Tensor, s2: Tensor, c: Tensor, *,
                           width: int, window: int, overlap: int | None = None, chunk: int = 16,
                           cache: dict | None = None) -> tuple[Tensor, Tensor, list[Tensor]]:
    r"""Posterior means ``x, dx (n, N)`` and the band ``[xx, dx, xd, dd]`` (each ``(n, N, width + 1)``) of one
    trajectory's time-GP (per-component hyperparameters ``(n,)`` as for
    :func:`~phs_torch.derivatives.joint_posterior`) at times ``s (N,)`` for data ``y (n, N)``, from the exact
    posteriors of windows of ``window`` points overlapping by ``overlap`` (at least and by default ``2 width``; see
    the module doc), ``chunk`` windows per batched Cholesky; ``cache``: a dict that keeps the operators of a
    window grid and hyperparameters for later calls (trajectories sampled alike)."""
    n, N = y.shape
    overlap = max(2 * width, overlap or 0)
    if N > window and overlap >= window:  # (a trajectory of at most ``window`` points is one window: exact)
        raise ValueError(f"`window` ({window}) must exceed the overlap ({overlap}, at least twice the band {width})")
    starts, bounds, W = window_layout(N, window, overlap)
    owner = torch.repeat_interleave(torch.arange(starts.shape[0]), bounds[1:] - bounds[:-1]).to(s.device)
    local = torch.arange(N, device=s.device) - starts.to(s.device)[owner]  # each row's index in its window
    x_mean, dx_mean = y.new_empty(n, N), y.new_empty(n, N)
    band = [y.new_zeros(n, N, width + 1) for _ in range(4)]
    lag = torch.arange(width + 1, device=s.device)
    windows = starts.to(s.device)[:, None] + torch.arange(W, device=s.device)  # (M, W) the rows of each window
    grids = s[windows] - s[windows[:, :1]]
    # the posterior covariances depend on the window's time grid only: windows on the first window's grid (all of
    # them when the sampling is uniform) share its operators, so they cost one matrix product each
    reference = grids[0]
    shared = (grids - reference).abs().amax(1) <= _SAME_GRID * float(reference[-1] - reference[0])
    ops = None
    if bool(shared.any()):
        # the operators of unit signal variance: the means' are invariant to it, the covariances scale with it
        ratio = s2 / sf2
        key = ("operators", kind, W, _grid_key(reference), *_rounded(ell, ratio))
        unit = cache.get(key) if cache is not None else None
        if unit is None:
            unit = posterior_operators(kind, reference, ell, torch.ones_like(sf2), ratio)
            unit = {"KW": unit["K"] @ unit["W"], "DW": unit["D"] @ unit["W"], "Cxx": unit["Cxx"],
                    "Cdx": unit["Cdx"], "Cdd": unit["Cdd"]}
            if cache is not None:
                cache[key] = unit
        scale = sf2[:, None, None]
        ops = {"KW": unit["KW"], "DW": unit["DW"], **{k: scale * unit[k] for k in ("Cxx", "Cdx", "Cdd")}}
        KW, DW = ops["KW"], ops["DW"]
    M, m0 = starts.shape[0], 0
    while m0 < M:
        fast = ops is not None and bool(shared[m0:m0 + _SHARED_CHUNK].all())
        m1 = min(M, m0 + (_SHARED_CHUNK if fast else chunk))
        r0, r1 = int(bounds[m0]), int(bounds[m1])
        w, j = owner[r0:r1] - m0, local[r0:r1]
        resid = y[:, windows[m0:m1]] - c[:, None, None]  # (n, B, W)
        if fast:
            x_mean[:, r0:r1] = (c[:, None, None] + torch.einsum("nij,nbj->nbi", KW, resid))[:, w, j]
            dx_mean[:, r0:r1] = torch.einsum("nij,nbj->nbi", DW, resid)[:, w, j]
            covs = [ops["Cxx"], ops["Cdx"], ops["Cdx"].mT, ops["Cdd"]]
        else:
            post = joint_posterior(kind, grids[m0:m1], resid.transpose(0, 1), ell, sf2, s2, torch.zeros_like(c))
            x_mean[:, r0:r1] = c[:, None] + post["x"][w, :, j].mT
            dx_mean[:, r0:r1] = post["dx"][w, :, j].mT
            covs = [post["Cxx"], post["Cdx"], post["Cdx"].mT, post["Cdd"]]  # (B, n, W, W)
        back = (j[:, None] - lag).clamp_min(0)  # (R, w + 1): the predecessors' window rows
        valid = (j[:, None] >= lag).to(y.dtype)
        for out, C in zip(band, covs):
            entries = C[:, j[:, None], back] if fast else C[w[:, None], :, j[:, None], back].permute(2, 0, 1)
            out[:, r0:r1] = entries * valid
        m0 = m1
    return x_mean, dx_mean, band
