r"""The joint posterior of the smoothed states and the derivatives of a time-GP, per trajectory.

The time-GP of trajectory k and component j (:mod:`phs_torch.derivatives`) has a joint Gaussian
posterior over the noise-free state :math:`x_j(t)` and its derivative :math:`\dot x_j(t)` at the sample
times. With the prior :math:`K = k(t, t)`, :math:`D[p, q] = \mathrm{cov}(\dot f(t_p), f(t_q)) = k'(t_p - t_q)`,
:math:`K''[p, q] = \mathrm{cov}(\dot f(t_p), \dot f(t_q)) = -k''(t_p - t_q)` and
:math:`W = (K + s^2 I)^{-1}`:

.. math::
    C_{xx} = K - K W K = s^2 I - s^4 W, \qquad C_{dx} = D - D W K = s^2 D W, \qquad
    C_{dd} = K'' - D W D^\top .

Within one trajectory the errors are correlated over about one lengthscale, and the state error is
correlated with the derivative error; the regression noise of the GP-PHS is built from these blocks
(:mod:`phs_torch.noise.errors_in_variables`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .estimate import DerivativeEstimate

__all__ = ["TimeGPJoint", "joint_posterior", "posterior_operators", "se_joint", "stationary_kernel", "stationary_terms"]


@dataclass
class TimeGPJoint:
    """Per trajectory k the posterior covariances ``Cxx``, ``Cdx`` (``cov(dx(t_p), x(t_q))``) and ``Cdd``,
    each ``(n, N_k, N_k)`` (one matrix per component), in the data's units."""

    Cxx: list[Tensor]
    Cdx: list[Tensor]
    Cdd: list[Tensor]

    def scaled(self, state: Tensor, rate: Tensor) -> TimeGPJoint:
        """The covariances of ``x / state`` and ``dx / rate`` (per component ``(n,)`` scales)."""
        a = (1.0 / state)[:, None, None]
        b = (1.0 / rate)[:, None, None]
        return TimeGPJoint([c * a * a for c in self.Cxx], [c * a * b for c in self.Cdx], [c * b * b for c in self.Cdd])

    def restricted(self, rows: Tensor) -> TimeGPJoint:
        """The joint of the rows ``rows`` alone (ascending indices into the trajectories' concatenated rows): each
        trajectory's covariances at its selected rows (a trajectory without any is left out)."""
        if rows.dim() != 1 or (rows.numel() > 1 and not bool((rows[1:] > rows[:-1]).all())):
            raise ValueError("`rows` must be ascending row indices (N_sel,)")
        Cxx, Cdx, Cdd, start = [], [], [], 0
        for xx, dx, dd in zip(self.Cxx, self.Cdx, self.Cdd):
            size = dd.shape[-1]
            local = rows[(rows >= start) & (rows < start + size)] - start
            start += size
            if local.numel():
                Cxx.append(xx[:, local][:, :, local]), Cdx.append(dx[:, local][:, :, local]), Cdd.append(dd[:, local][:, :, local])
        return TimeGPJoint(Cxx, Cdx, Cdd)


def stationary_kernel(kind: str, tau: Tensor, ell: Tensor, sf2: Tensor) -> Tensor:
    r""":math:`k(\tau)` of :func:`stationary_terms` alone (what the hyperparameter fits factorise)."""
    if kind == "se":
        return sf2 * torch.exp(-0.5 * tau.pow(2) / ell.pow(2))
    if kind == "matern52":
        a = math.sqrt(5.0) / ell
        r = tau.abs()
        return sf2 * (1 + a * r + a.pow(2) * r.pow(2) / 3) * torch.exp(-a * r)
    if kind == "matern72":
        a = math.sqrt(7.0) / ell
        r = tau.abs()
        return sf2 * (1 + a * r + 0.4 * a.pow(2) * r.pow(2) + a.pow(3) * r.pow(3) / 15) * torch.exp(-a * r)
    raise ValueError(f"`kind` must be 'se', 'matern52' or 'matern72'; got {kind!r}")


def stationary_terms(kind: str, tau: Tensor, ell: Tensor, sf2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    r""":math:`k(\tau), k'(\tau), -k''(\tau)` of the ``"se"``, ``"matern52"`` or ``"matern72"`` kernel for lags
    ``tau (..., N, M)`` and lengthscales / variances broadcastable to it.

    SE: :math:`k = s_f^2 e^{-\tau^2/(2l^2)}`. Matern 5/2 (:math:`a = \sqrt5/l`, polynomial spectral
    tails, twice mean-square differentiable): :math:`k = s_f^2 (1 + a|\tau| + a^2\tau^2/3) e^{-a|\tau|}`,
    :math:`k' = -\tfrac{s_f^2 a^2}{3}\tau(1 + a|\tau|)e^{-a|\tau|}`,
    :math:`-k'' = \tfrac{s_f^2 a^2}{3}(1 + a|\tau| - a^2\tau^2)e^{-a|\tau|}`. Matern 7/2 (:math:`a = \sqrt7/l`,
    three times mean-square differentiable): :math:`k = s_f^2 (1 + a|\tau| + \tfrac25 a^2\tau^2 + \tfrac1{15}a^3|\tau|^3)
    e^{-a|\tau|}`, :math:`k' = -\tfrac{s_f^2 a^2}{15}\tau(3 + 3a|\tau| + a^2\tau^2)e^{-a|\tau|}`,
    :math:`-k'' = \tfrac{s_f^2 a^2}{15}(3 + 3a|\tau| - a^3|\tau|^3)e^{-a|\tau|}` (Rasmussen & Williams 2006, Sec. 4.2.1)."""
    k = stationary_kernel(kind, tau, ell, sf2)
    if kind == "se":
        return k, -tau / ell.pow(2) * k, (1.0 / ell.pow(2) - tau.pow(2) / ell.pow(4)) * k
    if kind == "matern52":
        a = math.sqrt(5.0) / ell
        r = tau.abs()
        e = torch.exp(-a * r)
        c = sf2 * a.pow(2) / 3
        return k, -c * tau * (1 + a * r) * e, c * (1 + a * r - a.pow(2) * r.pow(2)) * e
    if kind == "matern72":
        a = math.sqrt(7.0) / ell
        r = tau.abs()
        e = torch.exp(-a * r)
        c = sf2 * a.pow(2) / 15
        return k, -c * tau * (3 + 3 * a * r + a.pow(2) * r.pow(2)) * e, c * (3 + 3 * a * r - a.pow(3) * r.pow(3)) * e
    raise ValueError(f"`kind` must be 'se', 'matern52' or 'matern72'; got {kind!r}")


def posterior_operators(kind: str, s: Tensor, ell: Tensor, sf2: Tensor, s2: Tensor) -> dict[str, Tensor]:
    """The data-independent parts of :func:`joint_posterior` at times ``s (..., N)``: the prior blocks ``K``,
    ``D`` and ``W = (K + s^2 I)^{-1}`` and the covariances ``Cxx, Cdx, Cdd``, each ``(..., n, N, N)`` (the means
    are ``c + K W (y - c)`` and ``D W (y - c)``)."""
    tau = (s[..., :, None] - s[..., None, :]).unsqueeze(-3)
    K, D, K2 = stationary_terms(kind, tau, ell[:, None, None], sf2[:, None, None])
    eye = torch.eye(s.shape[-1], dtype=s.dtype, device=s.device)
    s2b = s2[:, None, None]
    L = torch.linalg.cholesky(K + s2b * eye)
    W = torch.cholesky_inverse(L)
    W = 0.5 * (W + W.mT)
    DW = D @ W
    return {"K": K, "D": D, "W": W, "Cxx": s2b * eye - s2b.square() * W, "Cdx": s2b * DW, "Cdd": K2 - DW @ D.mT}


def joint_posterior(kind: str, s: Tensor, y: Tensor, ell: Tensor, sf2: Tensor, s2: Tensor, c: Tensor) -> dict[str, Tensor]:
    """Posterior means ``x, dx (..., n, N)`` and covariances ``Cxx, Cdx, Cdd (..., n, N, N)`` of a time-GP with
    per-component hyperparameters ``(n,)`` at times ``s (..., N)`` for data ``y (..., n, N)`` (one Cholesky
    inverse and two products, see the module doc; leading batch dimensions, e.g. windows, broadcast)."""
    ops = posterior_operators(kind, s, ell, sf2, s2)
    alpha = ops["W"] @ (y - c[:, None]).unsqueeze(-1)
    return {"x": c[:, None] + (ops["K"] @ alpha).squeeze(-1), "dx": (ops["D"] @ alpha).squeeze(-1),
            "Cxx": ops["Cxx"], "Cdx": ops["Cdx"], "Cdd": ops["Cdd"]}


def se_joint(estimate: DerivativeEstimate) -> TimeGPJoint:
    """The :class:`TimeGPJoint` of an SE time-GP estimate (:func:`~phs_torch.derivatives.estimate_derivatives`)
    from its fitted hyperparameters, in the data's units."""
    if not estimate.hyperparameters or not all(estimate.hyperparameters) or estimate.order != 1:
        raise ValueError("`estimate` must come from a first-order time-GP (it has no time-GP hyperparameters)")
    Cxx, Cdx, Cdd = [], [], []
    for t, x, hyp in zip(estimate.split(estimate.t), estimate.split(estimate.x), estimate.hyperparameters):
        post = joint_posterior("se", t, x.mT, hyp["lengthscale"], hyp["outputscale"], hyp["noise"], hyp["mean"])
        Cxx.append(post["Cxx"]), Cdx.append(post["Cdx"]), Cdd.append(post["Cdd"])
    return TimeGPJoint(Cxx, Cdx, Cdd)
