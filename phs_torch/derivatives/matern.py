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
(the Matern's own noise estimate absorbs the harmonics as noise). The posterior is exact on all
points: :math:`O(N_k^3)` per trajectory.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from .estimate import DerivativeEstimate, assemble_estimate
from .inputs import validated_trajectories
from .joint import TimeGPJoint, joint_posterior, stationary_terms

__all__ = ["estimate_derivatives_matern"]

_STARTS = (3.0, 10.0, 30.0)  # starting lengthscales, in sample steps
_MAX_FIT_POINTS = 150


class _Hyper(torch.nn.Module):
    """Per-component log lengthscale, log signal variance, log noise variance and mean ``(n,)``."""

    def __init__(self, n: int, ell: float, dtype: torch.dtype, device: torch.device) -> None:
        super().__init__()
        full = lambda v: torch.nn.Parameter(torch.full((n,), v, dtype=dtype, device=device))
        self.log_ell, self.log_sf2, self.log_s2, self.mean = full(math.log(ell)), full(0.0), full(math.log(0.01)), full(0.0)

    def values(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.log_ell.exp(), self.log_sf2.exp(), self.log_s2.exp() + 1e-6, self.mean


def _component_nll(kind: str, p: _Hyper, s: Tensor, y: Tensor) -> Tensor:
    """Negative log marginal likelihood of each component ``(n,)`` (inf where K is not PD)."""
    ell, sf2, s2, c = p.values()
    K, _, _ = stationary_terms(kind, s[:, None] - s[None, :], ell[:, None, None], sf2[:, None, None])
    L, info = torch.linalg.cholesky_ex(K + s2[:, None, None] * torch.eye(s.numel(), dtype=s.dtype, device=s.device))
    r = (y - c[:, None]).unsqueeze(-1)
    out = 0.5 * (r * torch.cholesky_solve(r, L)).sum((-1, -2)) + L.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return torch.where(info == 0, torch.nan_to_num(out, nan=math.inf), torch.full_like(out, math.inf))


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


def estimate_derivatives_matern(t: Any, x: Any, *, max_iter: int = 100, dtype: torch.dtype = torch.float64,
                                kind: str = "matern52") -> tuple[DerivativeEstimate, TimeGPJoint]:
    """Derivative estimates of the trajectories ``t`` (list of ``(N_k,)``) / ``x`` (list of ``(N_k, n)``) by a
    Matern time-GP (see the module doc; ``kind``: ``"matern52"`` or the smoother ``"matern72"``): the
    :class:`DerivativeEstimate` (marginal variances and the per-component ``dx_cov``) and its
    :class:`~phs_torch.derivatives.joint.TimeGPJoint`, in the data's units."""
    if kind not in ("matern52", "matern72"):
        raise ValueError(f"`kind` must be 'matern52' or 'matern72'; got {kind!r}")
    ts, xs = validated_trajectories(t, x, dtype, None)
    smoothed, hypers, covs = [], [], []
    joint = TimeGPJoint([], [], [])
    for tk, xk in zip(ts, xs):
        T = tk[-1] - tk[0]
        mu, sd = xk.mean(0), xk.std(0)
        sd = torch.where(sd > 0, sd, torch.ones_like(sd))
        s, y = (tk - tk[0]) / T, ((xk - mu) / sd).mT.contiguous()
        step = -(-s.numel() // _MAX_FIT_POINTS)
        p = _fit_matern(s[::step], y[:, ::step], max_iter, kind)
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
