r"""Time-GP derivative estimates with a Matern-5/2 or -7/2 kernel and their joint error model.

Same model as :func:`~phs_torch.derivatives.estimate_derivatives` (per trajectory and component
:math:`x_j(t) = c_j + f_j(t) + \varepsilon`, hyperparameters by the exact marginal likelihood on
standardised data, several starting lengthscales), but the posterior uses the Matern-5/2 kernel
(:func:`~phs_torch.derivatives.joint.stationary_terms`). Why: trajectories of nonlinear systems carry
harmonics that an SE prior with the fitted lengthscale deems super-exponentially unlikely, so the SE
posterior is far too sure of its derivatives (their whitened errors had mean squares of 20-20000
instead of 1 on systems other than the magnet); the Matern spectrum has polynomial tails. Trajectories of
ODEs are smoother than Matern draws, so the Matern posterior overstates their errors instead: the mean
squared derivative error over the posterior variance has medians 0.46-0.53 (Matern-5/2) and 0.49-0.66
(Matern-7/2) on the eight systems of :mod:`phs_torch.systems.suite` (``experiments/time_gp_errors.py``);
:func:`~phs_torch.training.identify` uses the Matern-5/2 kernel by default (``time_kernel="matern72"`` for the other).

Recipe (measured on the generalisation suite, ``experiments/generalisation.py``, docs/generalisation.md): fit an SE time-GP on at most 150 points per
trajectory from three lengthscale starts (3, 10, 30 sample steps; the best per component), then the
Matern-5/2 lengthscale, signal variance and mean from the SE values with the SE noise variance held
(the Matern's own noise estimate absorbs the harmonics as noise); a component whose fitted noise variance
exceeds three times the difference estimate of all its points (:func:`difference_noise`) is not resolved by the
thinned points and is fitted again on a finer step of a central segment. The posterior is exact on all
points: :math:`O(N_k^3)` per trajectory.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from .banded import BandedJoint, banded_joint_posterior, posterior_reach
from .estimate import DerivativeEstimate, assemble_estimate
from .inputs import validated_trajectories
from ..marginal import negative_log_marginal
from .joint import TimeGPJoint, joint_posterior, stationary_kernel
from .layout import central_segment, segments

__all__ = ["estimate_derivatives_matern"]

_STARTS = (3.0, 10.0, 30.0)  # starting lengthscales, in sample steps
_MAX_FIT_POINTS = 150
_UNRESOLVED = 3.0  # a fitted noise variance above this multiple of the difference estimate: refit at a finer step
_SEGMENT_STEP = 3  # windowed estimates: hyperparameters on segments of 3 x 150 points, every third one
_SEGMENTS = 3
_BAND_LENGTHSCALES = 3.0  # the band of the error model: 3 time-GP lengthscales (in sample steps), clamped
_MIN_BAND, _MAX_BAND = 4, 16


class _Hyper(torch.nn.Module):
    """Per-component log lengthscale, log signal variance, log noise variance and mean ``(n,)``."""

    def __init__(self, n: int, ell: float, dtype: torch.dtype, device: torch.device) -> None:
        super().__init__()
        full = lambda v: torch.nn.Parameter(torch.full((n,), v, dtype=dtype, device=device))
        self.log_ell, self.log_sf2, self.log_s2, self.mean = full(math.log(ell)), full(0.0), full(math.log(0.01)), full(0.0)

    def values(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.log_ell.exp(), self.log_sf2.exp(), self.log_s2.exp() + 1e-6, self.mean


def _component_nll(kind: str, p: _Hyper, s: Tensor, y: Tensor) -> Tensor:
    """Negative log marginal likelihood of each component ``(n,)`` (inf where K is not PD), with its closed-form
    gradient (:func:`~phs_torch.marginal.negative_log_marginal`)."""
    ell, sf2, s2, c = p.values()
    K = stationary_kernel(kind, s[:, None] - s[None, :], ell[:, None, None], sf2[:, None, None])
    K = K + s2[:, None, None] * torch.eye(s.numel(), dtype=s.dtype, device=s.device)
    return negative_log_marginal(K, y - c[:, None], jitter=False)


def _optimise(kind: str, p: _Hyper, s: Tensor, y: Tensor, max_iter: int) -> None:
    params = [q for q in p.parameters() if q.requires_grad]
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=max_iter, tolerance_change=1e-9, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = _component_nll(kind, p, s, y).sum() / s.numel()
        if torch.isfinite(loss):
            loss.backward()
        return loss

    saved = {k: v.detach().clone() for k, v in p.state_dict().items()}
    try:
        opt.step(closure)
    except (torch.linalg.LinAlgError, RuntimeError):
        p.load_state_dict(saved)


def _fit_se(s: Tensor, y: Tensor, max_iter: int) -> _Hyper:
    """SE hyperparameters from every start, the best start per component (by its own likelihood)."""
    n = y.shape[0]
    dt = float((s[1:] - s[:-1]).median())
    fits = []
    for start in _STARTS:
        p = _Hyper(n, start * dt, s.dtype, s.device)
        _optimise("se", p, s, y, max_iter)
        with torch.no_grad():
            fits.append((_component_nll("se", p, s, y), {k: v.detach().clone() for k, v in p.state_dict().items()}))
    choice = torch.stack([f[0] for f in fits]).argmin(0)
    best = _Hyper(n, 1.0, s.dtype, s.device)
    best.load_state_dict({k: torch.stack([fits[int(choice[j])][1][k][j] for j in range(n)]) for k in fits[0][1]})
    return best


def _fit_matern(s: Tensor, y: Tensor, max_iter: int, kind: str = "matern52") -> _Hyper:
    """The Matern hyperparameters from the SE fit, with the SE noise variance held."""
    p = _fit_se(s, y, max_iter)
    p.log_s2.requires_grad_(False)
    _optimise(kind, p, s, y, max_iter)
    return p


def difference_noise(y: Tensor, order: int = 3) -> Tensor:
    r"""The noise variance of each component of ``y (n, N)`` (samples of a smooth signal plus white noise) from
    its order-k differences, :math:`\mathrm{var}(\Delta^k y) / \binom{2k}{k}` (Rice 1984; Hall, Kay &
    Titterington 1990): the signal adds to it, so on dense samples it bounds the noise from above."""
    d = y
    for _ in range(min(order, y.shape[-1] - 2)):
        d = d[..., 1:] - d[..., :-1]
    return d.var(-1) / math.comb(2 * order, order)


def _fit_resolved(s: Tensor, y: Tensor, max_iter: int, kind: str) -> _Hyper:
    """:func:`_fit_matern` on at most ``_MAX_FIT_POINTS`` points, every k-th of the trajectory. A component whose
    fitted noise variance exceeds ``_UNRESOLVED`` times :func:`difference_noise` of all its points varies faster
    than the k-th points resolve (the fit calls the signal between them noise): it is fitted again on every
    (k/2)-th point of a central segment, until it is resolved or k = 1."""
    N = s.numel()
    step = -(-N // _MAX_FIT_POINTS)
    p = _fit_matern(s[::step], y[:, ::step], max_iter, kind)
    ceiling = _UNRESOLVED * difference_noise(y)
    while step > 1:
        unresolved = p.values()[2].detach() > ceiling
        if not bool(unresolved.any()):
            break
        step = max(1, step // 2)
        a, b = central_segment(N, _MAX_FIT_POINTS * step)
        finer = _fit_matern(s[a:b:step], y[:, a:b:step], max_iter, kind)
        with torch.no_grad():
            for mine, theirs in zip(p.parameters(), finer.parameters()):
                mine.copy_(torch.where(unresolved, theirs, mine))
    return p


def _fit_segments(s: Tensor, y: Tensor, max_iter: int, kind: str) -> _Hyper:
    """Hyperparameters of a long trajectory: a fit (:func:`_fit_matern`) on each of up to three contiguous
    segments of 450 points (every third point); per component the segment with the largest signal variance wins,
    as in :func:`~phs_torch.derivatives.estimate_derivatives_windowed` (a quiet stretch would over-smooth the rest)."""
    fits = []
    for a, b in segments(s.numel(), _SEGMENT_STEP * _MAX_FIT_POINTS, _SEGMENTS):
        p = _fit_resolved(s[a:b], y[:, a:b], max_iter, kind)  # (every third point of 450)
        fits.append({k: v.detach().clone() for k, v in p.state_dict().items()})
    best = torch.stack([f["log_sf2"] for f in fits]).argmax(0)
    out = _Hyper(y.shape[0], 1.0, s.dtype, s.device)
    out.load_state_dict({k: torch.stack([fits[int(best[j])][k][j] for j in range(y.shape[0])]) for k in fits[0]})
    return out


def band_width(ell: Tensor, s: Tensor) -> int:
    """The error model's band w for lengthscales ``ell (n,)`` at times ``s (N,)``: 3 lengthscales of the
    longest component in median sample steps, clamped to [4, 16] (wider bands changed no learned entry on
    the generalisation suite's systems, ``experiments/generalisation.py``, at a cost growing like its cube)."""
    steps = float(ell.max() / (s[1:] - s[:-1]).median()) if s.numel() > 1 else 1.0
    return int(min(max(math.ceil(_BAND_LENGTHSCALES * steps), _MIN_BAND), _MAX_BAND))


def estimate_derivatives_matern(t: Any, x: Any, *, max_iter: int = 100, dtype: torch.dtype = torch.float64,
                                kind: str = "matern52", window: int | None = None, band: int | None = None,
                                hyperparameters: list[dict[str, Tensor]] | None = None,
                                ) -> tuple[DerivativeEstimate, TimeGPJoint | BandedJoint]:
    """Derivative estimates of the trajectories ``t`` (list of ``(N_k,)``) / ``x`` (list of ``(N_k, n)``) by a
    Matern time-GP (see the module doc; ``kind``: ``"matern52"`` or the smoother ``"matern72"``): the
    :class:`DerivativeEstimate` (marginal variances and, without ``window``, the per-component ``dx_cov``) and its
    joint error model, in the data's units: the dense :class:`~phs_torch.derivatives.joint.TimeGPJoint`, or with
    ``window`` the :class:`~phs_torch.derivatives.banded.BandedJoint` of lags up to ``band`` (default
    :func:`band_width` of the first trajectory), trajectories longer than ``window`` points computed in windows
    (:func:`~phs_torch.derivatives.banded.banded_joint_posterior`, hyperparameters from :func:`_fit_segments`) in
    O(N window^2) time and O(N band) memory; ``hyperparameters`` (with ``window``): per trajectory the data-unit
    dict of an earlier estimate (its ``hyperparameters``) instead of fitting them."""
    if kind not in ("matern52", "matern72"):
        raise ValueError(f"`kind` must be 'matern52' or 'matern72'; got {kind!r}")
    if window is not None and (isinstance(window, bool) or not isinstance(window, int) or window < 16):
        raise ValueError(f"`window` must be None or an int >= 16; got {window!r}")
    if band is not None and (isinstance(band, bool) or not isinstance(band, int) or band < 1):
        raise ValueError(f"`band` must be None or a positive int; got {band!r}")
    ts, xs = validated_trajectories(t, x, dtype, None)
    if hyperparameters is not None and (window is None or len(hyperparameters) != len(ts)):
        raise ValueError(f"`hyperparameters` needs `window` and one dict per trajectory ({len(ts)})")
    if window is not None:
        return _windowed(ts, xs, max_iter, kind, window, band, hyperparameters)
    smoothed, hypers, covs = [], [], []
    joint = TimeGPJoint([], [], [])
    for tk, xk in zip(ts, xs):
        T = tk[-1] - tk[0]
        mu, sd = xk.mean(0), xk.std(0)
        sd = torch.where(sd > 0, sd, torch.ones_like(sd))
        s, y = (tk - tk[0]) / T, ((xk - mu) / sd).mT.contiguous()
        p = _fit_resolved(s, y, max_iter, kind)
        with torch.no_grad():
            ell, sf2, s2, c = p.values()
            post = joint_posterior(kind, s, y, ell, sf2, s2, c)
        rate = sd / T
        cxx = sd.square()[:, None, None] * post["Cxx"]
        cdx = (sd * rate)[:, None, None] * post["Cdx"]
        cdd = rate.square()[:, None, None] * post["Cdd"]
        diag = lambda C: C.diagonal(dim1=-2, dim2=-1).mT.clamp_min(0)
        smoothed.append(((mu[:, None] + sd[:, None] * post["x"]).mT, diag(cxx), (rate[:, None] * post["dx"]).mT, diag(cdd)))
        covs.append(cdd)
        joint.Cxx.append(cxx), joint.Cdx.append(cdx), joint.Cdd.append(cdd)
        hypers.append({"lengthscale": T * ell, "outputscale": sd.square() * sf2, "noise": sd.square() * s2,
                       "mean": mu + sd * c})
    return assemble_estimate(ts, xs, smoothed, hypers, covs), joint


def _windowed(ts: list[Tensor], xs: list[Tensor], max_iter: int, kind: str, window: int, band: int | None,
              given: list[dict[str, Tensor]] | None = None) -> tuple[DerivativeEstimate, BandedJoint]:
    """:func:`estimate_derivatives_matern` with ``window``: the banded error model of every trajectory."""
    smoothed, hypers = [], []
    joint = BandedJoint([], [], [], [])
    operators: dict = {}  # the windows' operators and reach, shared by trajectories sampled alike
    for k, (tk, xk) in enumerate(zip(ts, xs)):
        N = tk.shape[0]
        a, b = segments(N, _SEGMENT_STEP * _MAX_FIT_POINTS, 1)[0]
        T = tk[b - 1] - tk[a]  # the time unit: the span of the central segment (the whole when it is short)
        mu, sd = xk.mean(0), xk.std(0)
        sd = torch.where(sd > 0, sd, torch.ones_like(sd))
        s, y = (tk - tk[0]) / T, ((xk - mu) / sd).mT.contiguous()
        if given is not None:  # data units -> this trajectory's standardised units
            h = {key: torch.as_tensor(v, dtype=xk.dtype, device=xk.device) for key, v in given[k].items()}
            ell, sf2 = h["lengthscale"] / T, h["outputscale"] / sd.square()
            s2, c = h["noise"] / sd.square(), (h["mean"] - mu) / sd
        else:
            if N <= window:
                p = _fit_resolved(s, y, max_iter, kind)
            else:
                p = _fit_segments(s, y, max_iter, kind)
            ell, sf2, s2, c = (v.detach() for v in p.values())
        with torch.no_grad():
            width = band if band is not None else band_width(ell, s)
            if band is None and joint.xx:
                width = joint.width  # one band for all trajectories (the first one's)
            # windows overlapping by the posterior's reach plus the band on either side of the kept rows (the
            # windowed entries then equal the exact posterior's closely, which the band's whitening needs), at
            # most 3 lengthscales, at least twice the band
            step = float((s[1:] - s[:-1]).median()) if N > 1 else 1.0
            cap = math.ceil(_BAND_LENGTHSCALES * float(ell.max()) / step)
            reach = posterior_reach(kind, ell, sf2, s2, step, cap, operators) if N > window else cap
            overlap = max(2 * width, 2 * min(reach + width, cap))
            mean, dmean, (xx, dx, xd, dd) = banded_joint_posterior(kind, s, y, ell, sf2, s2, c, width=width,
                                                                   window=max(window, 2 * overlap), overlap=overlap,
                                                                   cache=operators)
        rate = sd / T
        smoothed.append(((mu[:, None] + sd[:, None] * mean).mT, (sd.square()[:, None] * xx[..., 0]).mT.clamp_min(0),
                         (rate[:, None] * dmean).mT, (rate.square()[:, None] * dd[..., 0]).mT.clamp_min(0)))
        v = lambda a, b: (a * b)[:, None, None]
        joint.xx.append(v(sd, sd) * xx), joint.dx.append(v(rate, sd) * dx)
        joint.xd.append(v(sd, rate) * xd), joint.dd.append(v(rate, rate) * dd)
        hypers.append({"lengthscale": T * ell, "outputscale": sd.square() * sf2, "noise": sd.square() * s2,
                       "mean": mu + sd * c})
    return assemble_estimate(ts, xs, smoothed, hypers, None), joint
