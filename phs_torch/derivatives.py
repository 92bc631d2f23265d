"""State derivatives from (noisy) trajectories with time-GPs (the original toolbox's ``set_default_dX``).

For every trajectory ``k`` and state component ``j`` an independent 1-D Gaussian process is fitted to
the samples ``(t_i, x_j(t_i))``::

    x_j(t) = c_j + f_j(t) + eps,   f_j ~ GP(0, k_j),   eps ~ N(0, s_j^2),
    k_j(t, t') = sf_j^2 exp(-(t - t')^2 / (2 l_j^2))            (squared exponential, SE)

with ``(c, sf^2, l, s^2)`` chosen by the exact marginal likelihood. Since differentiation is linear,
``dx_j/dt`` is Gaussian under the posterior too, in closed form for the SE kernel. With
``K = k(t, t)``, ``K_y = K + s^2 I``, ``alpha = K_y^{-1} (x - c)`` and
``dK[p, q] = d k(t_p, t_q) / d t_p = -(t_p - t_q) / l^2 K[p, q]``::

    E[x(t)]    = c + K alpha       Var[x(t)]  = sf^2 - diag(K K_y^{-1} K)
    E[dx/dt]   = dK alpha          Var[dx/dt] = sf^2 / l^2 - diag(dK K_y^{-1} dK^T)
    Cov[dx/dt] = K'' - dK K_y^{-1} dK^T,
    K''[p, q]  = sf^2 (1/l^2 - (t_p - t_q)^2 / l^4) exp(-(t_p - t_q)^2 / (2 l^2))

The input term ``G(x) u`` is *not* subtracted here: the estimate is of the full ``dx/dt``; the PHS
model removes ``G(x) u`` itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.likelihoods import GaussianLikelihood
from gpytorch.means import ConstantMean
from gpytorch.mlls import ExactMarginalLogLikelihood
from linear_operator.utils.cholesky import psd_safe_cholesky
from linear_operator.utils.errors import NanError, NotPSDError
from torch import Tensor

from ._validation import as_tensor, as_trajectory_list, check_finite, check_int, check_states, check_times
from .settings import exact_computations

__all__ = ["DerivativeEstimate", "estimate_derivatives", "measured_derivatives", "smoothing_autocorrelation_time"]

#: points of the window on which the smoothing-error correlation is evaluated (its interior is what matters)
_AUTOCORRELATION_WINDOW = 400

# Initial lengthscales, in sampling intervals of the thinned copy below: several starts keep the fit away from the
# "everything is noise" optimum (long lengthscale, noise = data variance) of the 1-D SE marginal likelihood.
_INIT_LENGTHSCALES = (3.0, 10.0, 30.0)
_INIT_NOISE = 0.01  # fraction of the (standardised, unit) data variance
_MIN_NOISE = {torch.float64: 1e-6}  # likewise, per dtype (1e-4 for lower precisions)
_MAX_START_POINTS = 150  # the starts run on a thinned copy of a trajectory with at most this many points


@dataclass(frozen=True)
class DerivativeEstimate:
    """State derivatives at the observed times, all trajectories concatenated (``N = sum_k N_k``).

    Attributes:
        t: (N,) observation times.
        x: (N, n) observed states, as given.
        x_smooth: (N, n) posterior mean of the noise-free states.
        x_smooth_var: (N, n) its marginal posterior variance.
        dx: (N, n) posterior mean of dx/dt (``G(x) u`` not subtracted).
        dx_var: (N, n) marginal posterior variance of dx/dt.
        trajectory: (N,) int64 trajectory index 0..K-1 of each row.
        dx_cov: ``None``, or per trajectory k an (n, N_k, N_k) posterior covariance of dx_k over time,
            one matrix per component (components and trajectories are independent).
        hyperparameters: per trajectory a dict of (n,) tensors in the data's units:
            'lengthscale' (time), 'outputscale' (sf^2), 'noise' (s^2), 'mean' (c). Empty dicts for
            measured derivatives.
    """

    t: Tensor
    x: Tensor
    x_smooth: Tensor
    x_smooth_var: Tensor
    dx: Tensor
    dx_var: Tensor
    trajectory: Tensor
    dx_cov: list[Tensor] | None = None
    hyperparameters: list[dict[str, Tensor]] = field(default_factory=list)

    @property
    def num_trajectories(self) -> int:
        return int(self.trajectory.max()) + 1 if self.trajectory.numel() else 0

    @property
    def lengths(self) -> list[int]:
        """Number of points N_k of each trajectory."""
        return torch.bincount(self.trajectory, minlength=self.num_trajectories).tolist()

    def split(self, values: Tensor) -> list[Tensor]:
        """Split (N, ...) ``values`` (e.g. ``self.dx``) into per-trajectory (N_k, ...) slices."""
        if values.shape[0] != self.t.shape[0]:
            raise ValueError(f"`values` must have {self.t.shape[0]} rows; got shape {tuple(values.shape)}")
        return list(torch.split(values, self.lengths))

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> DerivativeEstimate:
        """Copy with all floating tensors on ``device`` / in ``dtype`` (``trajectory`` stays int64)."""

        def move(v: Tensor) -> Tensor:
            return v.to(device=device, dtype=dtype if v.is_floating_point() else None)

        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Tensor):
                out[f.name] = move(v)
            elif f.name == "dx_cov" and v is not None:
                out[f.name] = [move(c) for c in v]
            elif f.name == "hyperparameters":
                out[f.name] = [{k: move(h) for k, h in d.items()} for d in v]
        return replace(self, **out)


class _TimeGP(gpytorch.models.ExactGP):
    """n independent 1-D GPs (batch_shape (n,)) on shared inputs s: (n, N, 1), targets (n, N)."""

    def __init__(self, s: Tensor, y: Tensor, likelihood: GaussianLikelihood) -> None:
        super().__init__(s, y, likelihood)
        batch = torch.Size([y.shape[0]])
        self.mean_module = ConstantMean(batch_shape=batch)
        self.covar_module = ScaleKernel(RBFKernel(batch_shape=batch), batch_shape=batch)

    def forward(self, s: Tensor) -> MultivariateNormal:
        return MultivariateNormal(self.mean_module(s), self.covar_module(s))


def _train(model: _TimeGP, max_iter: int) -> Tensor | None:
    """L-BFGS on the summed exact MLLs; the per-component MLL (n,) after, or None if Cholesky failed."""
    sb, y = model.train_inputs[0], model.train_targets
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    model.train()
    opt = torch.optim.LBFGS(
        model.parameters(), lr=1.0, max_iter=max_iter, tolerance_change=1e-7, line_search_fn="strong_wolfe"
    )

    def closure() -> Tensor:
        opt.zero_grad()
        loss = -mll(model(sb), y).sum()
        loss.backward()
        return loss

    try:
        opt.step(closure)
        with torch.no_grad():
            return torch.nan_to_num(mll(model(sb), y), nan=-torch.inf)
    except (NotPSDError, NanError):
        return None


def _fit(s: Tensor, y: Tensor, max_iter: int) -> _TimeGP:
    """Fit the batched time-GP to standardised data s (N,), y (n, N).

    Several starts on every ``step``-th point (cheap), the best MLL per component kept, then one
    refinement on all points from there.
    """
    n, N = y.shape
    step = -(-N // _MAX_START_POINTS)
    sc, yc = s[::step], y[:, ::step]
    dt = float((sc[1:] - sc[:-1]).median())
    noise_floor = GreaterThan(_MIN_NOISE.get(y.dtype, 1e-4))
    likelihood = GaussianLikelihood(batch_shape=torch.Size([n]), noise_constraint=noise_floor)
    model = _TimeGP(sc.expand(n, -1).unsqueeze(-1), yc, likelihood).to(device=y.device, dtype=y.dtype)
    best: dict[str, Tensor] | None = None
    best_mll = torch.full((n,), -torch.inf, dtype=y.dtype, device=y.device)
    for ell in _INIT_LENGTHSCALES:
        model.initialize(
            **{
                "covar_module.base_kernel.lengthscale": ell * dt,
                "covar_module.outputscale": 1.0,
                "likelihood.noise": _INIT_NOISE,
                "mean_module.constant": 0.0,
            }
        )
        value = _train(model, max_iter)
        if value is None:
            continue
        state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if best is None:
            best = state
        else:  # per component: the raw parameters of the better start
            better = value > best_mll
            for k, v in state.items():
                if v.dim() and v.shape[0] == n:
                    best[k] = torch.where(better.view(-1, *([1] * (v.dim() - 1))), v, best[k])
        best_mll = torch.maximum(best_mll, value)
    if best is None or not bool(torch.isfinite(best_mll).all()):
        raise RuntimeError("time-GP fit failed from every initialisation (Cholesky not positive definite)")
    model.load_state_dict(best)
    model.set_train_data(s.expand(n, -1).unsqueeze(-1), y, strict=False)
    if step > 1:
        value = _train(model, max_iter)
        if value is None or not bool(torch.isfinite(value).all()):
            model.load_state_dict(best)  # keep the fit on the subset
    return model


def _posterior(model: _TimeGP, s: Tensor, y: Tensor, cov: bool) -> tuple[Tensor, ...]:
    """Closed-form posterior (standardised units) of f and df/ds at the training inputs, each (n, N)."""
    n, N = y.shape
    sb = s.expand(n, -1).unsqueeze(-1)
    ell = model.covar_module.base_kernel.lengthscale  # (n, 1, 1)
    sf2 = model.covar_module.outputscale[:, None]  # (n, 1)
    c = model.mean_module.constant[:, None]  # (n, 1)
    inv_l2 = ell.reciprocal().square()  # (n, 1, 1)
    K = model.covar_module(sb).to_dense()  # (n, N, N)
    diff = s[:, None] - s[None, :]  # s_p - s_q
    dK = -diff * inv_l2 * K  # d k(s_p, s_q) / d s_p
    L = psd_safe_cholesky(K + model.likelihood.noise[..., None] * torch.eye(N, dtype=y.dtype, device=y.device))
    alpha = torch.cholesky_solve((y - c).unsqueeze(-1), L)
    A = torch.linalg.solve_triangular(L, K, upper=False)  # L^{-1} K
    B = torch.linalg.solve_triangular(L, dK.mT, upper=False)  # L^{-1} dK^T
    mean = c + (K @ alpha).squeeze(-1)
    var = (sf2 - A.square().sum(-2)).clamp_min(0)
    dmean = (dK @ alpha).squeeze(-1)
    dvar = (sf2 * inv_l2[..., 0] - B.square().sum(-2)).clamp_min(0)
    dcov = K * (inv_l2 - diff.square() * inv_l2.square()) - B.mT @ B if cov else None
    return mean, var, dmean, dvar, dcov


def _first_device(*values: Any) -> torch.device | None:
    for v in values:
        for item in v if isinstance(v, (list, tuple)) else [v]:
            if isinstance(item, Tensor):
                return item.device
    return None


def _trajectories(t: Any, x: Any, dtype: torch.dtype, device: torch.device | None) -> tuple[list[Tensor], list[Tensor]]:
    """Validated per-trajectory times (N_k,) and states (N_k, n)."""
    ts, xs = as_trajectory_list(t), as_trajectory_list(x)
    if len(ts) != len(xs):
        raise ValueError(f"`t` and `x` must list the same number of trajectories; got {len(ts)} and {len(xs)}")
    many = len(ts) > 1
    out_t, out_x, n = [], [], None
    for k, (tk, xk) in enumerate(zip(ts, xs)):
        tname, xname = (f"t[{k}]", f"x[{k}]") if many else ("t", "x")
        tk = check_times(tk, tname, min_points=3, dtype=dtype, device=device)
        xk = check_states(xk, xname, n, dtype=dtype, device=device)
        n = xk.shape[1]
        if xk.shape[0] != tk.shape[0]:
            where = f" (trajectory {k})" if many else ""
            raise ValueError(f"`{xname}` has {xk.shape[0]} rows but `{tname}` has {tk.shape[0]} times{where}")
        out_t.append(tk)
        out_x.append(xk)
    return out_t, out_x


def _standardisation(t: Tensor, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Units of a standardised fit of the segment ``t (N,)``, ``x (N, n)``: its time span T and the
    per-component mean and std of x (std 1 for a constant component)."""
    mu, sd = x.mean(0), x.std(0)
    return t[-1] - t[0], mu, torch.where(sd > 0, sd, torch.ones_like(sd))


def _hyperparameters_in_data_units(model: _TimeGP, T: Tensor, mu: Tensor, sd: Tensor) -> dict[str, Tensor]:
    """A fitted time-GP's hyperparameters, ``(n,)`` each, in the units of t and x."""
    return {
        "lengthscale": T * model.covar_module.base_kernel.lengthscale.detach().view(-1),
        "outputscale": sd.square() * model.covar_module.outputscale.detach(),
        "noise": sd.square() * model.likelihood.noise.detach().view(-1),
        "mean": mu + sd * model.mean_module.constant.detach(),
    }


def _in_data_units(T: Tensor, mu: Tensor, sd: Tensor, mean: Tensor, var: Tensor, dmean: Tensor,
                   dvar: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Standardised posteriors ``(N, n)`` of y and dy/ds back in data units: x_smooth, its variance,
    dx/dt and its variance (d x / d t = (std / T) d y / d s)."""
    rate = sd / T
    return mu + sd * mean, sd.square() * var, rate * dmean, rate.square() * dvar


def _assemble(ts: list[Tensor], xs: list[Tensor], smoothed: list[tuple[Tensor, Tensor, Tensor, Tensor]],
              hyperparameters: list[dict[str, Tensor]], dx_cov: list[Tensor] | None = None) -> DerivativeEstimate:
    """One :class:`DerivativeEstimate` from per-trajectory ``(x_smooth, x_smooth_var, dx, dx_var)``."""
    columns = list(zip(*smoothed))
    return DerivativeEstimate(
        t=torch.cat(ts),
        x=torch.cat(xs),
        x_smooth=torch.cat(columns[0]),
        x_smooth_var=torch.cat(columns[1]),
        dx=torch.cat(columns[2]),
        dx_var=torch.cat(columns[3]),
        trajectory=_trajectory_index(ts),
        dx_cov=dx_cov,
        hyperparameters=hyperparameters,
    )


def _trajectory_index(ts: list[Tensor]) -> Tensor:
    """``(N,)`` trajectory number of every row of the concatenated trajectories."""
    return torch.cat([torch.full((tk.shape[0],), k, dtype=torch.int64, device=tk.device) for k, tk in enumerate(ts)])


def estimate_derivatives(
    t: Any,
    x: Any,
    *,
    max_iter: int = 200,
    return_covariance: bool = False,
    dtype: torch.dtype = torch.float64,
) -> DerivativeEstimate:
    """Estimate dx/dt (and smoothed states) from sampled trajectories with one time-GP per component.

    Args:
        t: (N,) strictly increasing times, or a list of K such (N_k,) tensors/arrays (regular or
            irregular grids, N_k >= 3).
        x: (N, n) states, or a list of K (N_k, n) tensors/arrays matching ``t``.
        max_iter: L-BFGS iterations per initialisation of the marginal-likelihood fit.
        return_covariance: also return per trajectory the (n, N_k, N_k) posterior covariance of dx.
        dtype: floating dtype of the computation and of the outputs. The device is that of the
            first tensor given (CPU for arrays/lists).

    Returns:
        A :class:`DerivativeEstimate` at the observed times. ``dx`` is the full time derivative:
        the input term ``G(x) u`` is not subtracted (the PHS model does that).

    Per trajectory, times are mapped to ``s = (t - t_0) / T`` (T the time span) and each component
    to ``(x_j - mean_j) / std_j``; a batched gpytorch ``ExactGP`` (ConstantMean, Scale(RBF),
    Gaussian noise; batch_shape (n,)) is fitted by L-BFGS on the summed exact marginal likelihoods,
    from several initial lengthscales (the best MLL per component is kept). Results are mapped back:
    derivatives scale by std_j / T, their variances by (std_j / T)^2.
    """
    check_int(max_iter, "max_iter")
    device = _first_device(t, x)
    ts, xs = _trajectories(t, x, dtype, device)
    smoothed: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []
    covs: list[Tensor] = []
    hypers: list[dict[str, Tensor]] = []
    with exact_computations():
        for tk, xk in zip(ts, xs):
            T, mu, sd = _standardisation(tk, xk)
            s, y = (tk - tk[0]) / T, ((xk - mu) / sd).mT.contiguous()
            model = _fit(s, y, max_iter)
            with torch.no_grad():
                mean, var, dmean, dvar, dcov = _posterior(model, s, y, return_covariance)
                smoothed.append(_in_data_units(T, mu, sd, mean.mT, var.mT, dmean.mT, dvar.mT))
                if dcov is not None:
                    covs.append((sd / T).square()[:, None, None] * dcov)
                hypers.append(_hyperparameters_in_data_units(model, T, mu, sd))
    return _assemble(ts, xs, smoothed, hypers, covs if return_covariance else None)


def measured_derivatives(t: Any, x: Any, dx: Any, dx_var: Any = None) -> DerivativeEstimate:
    """Wrap measured derivatives in a :class:`DerivativeEstimate` (``x_smooth = x``, zero state variance).

    Args:
        t: (N,) times or a list of (N_k,), as for :func:`estimate_derivatives` (N_k >= 3).
        x: (N, n) states or a list of (N_k, n).
        dx: measured dx/dt, same structure and shapes as ``x`` (``G(x) u`` not subtracted).
        dx_var: ``None`` (exact derivatives, variance 0), a non-negative scalar, or variances with
            the structure and shapes of ``dx``.
    """
    dtype = torch.float64
    device = _first_device(t, x, dx)
    ts, xs = _trajectories(t, x, dtype, device)
    n = xs[0].shape[1]
    many = len(ts) > 1

    def per_trajectory(value: Any, name: str) -> list[Tensor]:
        vs = as_trajectory_list(value)
        if len(vs) != len(xs):
            raise ValueError(f"`{name}` must list {len(xs)} trajectories like `x`; got {len(vs)}")
        out = []
        for k, (v, xk) in enumerate(zip(vs, xs)):
            vname = f"{name}[{k}]" if many else name
            v = check_states(v, vname, n, dtype=dtype, device=device)
            if v.shape != xk.shape:
                raise ValueError(f"`{vname}` must have shape {tuple(xk.shape)} like `x`; got {tuple(v.shape)}")
            out.append(v)
        return out

    dxs = per_trajectory(dx, "dx")
    X = torch.cat(xs)
    if dx_var is None:
        var = torch.zeros_like(X)
    elif isinstance(dx_var, (int, float)) or (isinstance(dx_var, Tensor) and dx_var.dim() == 0):
        var = check_finite(as_tensor(dx_var, "dx_var", dtype=dtype, device=device), "dx_var").expand_as(X).clone()
    else:
        var = torch.cat(per_trajectory(dx_var, "dx_var"))
    if bool((var < 0).any()):
        raise ValueError("`dx_var` must be non-negative")
    return DerivativeEstimate(
        t=torch.cat(ts),
        x=X,
        x_smooth=X,
        x_smooth_var=torch.zeros_like(X),
        dx=torch.cat(dxs),
        dx_var=var,
        trajectory=_trajectory_index(ts),
        dx_cov=None,
        hyperparameters=[{} for _ in ts],
    )


def smoothing_autocorrelation_time(estimate: DerivativeEstimate) -> Tensor:
    r"""Integrated autocorrelation time, in samples, of the time-GP's posterior error of the smoothed
    states: ``(K, n)`` for K trajectories and n components.

    With the fitted SE time-GP (hyperparameters in ``estimate.hyperparameters``) the posterior error
    covariance at the sample times is :math:`C = K - K (K + s^2 I)^{-1} K`; with :math:`\bar\rho_k` the
    mean correlation of C at lag k, :math:`\tau = 1 + 2 \sum_{k \ge 1} \bar\rho_k` over the initial
    positive lags. N estimates with errors correlated like this carry about the information of N/tau
    independent ones, so tau is the factor by which to inflate the derivative variances before one
    regression treats them as independent. Evaluated on a central window of at most 400 samples.
    """
    if not isinstance(estimate, DerivativeEstimate):
        raise TypeError(f"`estimate` must be a DerivativeEstimate; got {type(estimate).__name__}")
    if not estimate.hyperparameters or not all(estimate.hyperparameters):
        raise ValueError("`estimate` has no time-GP hyperparameters (measured derivatives have no smoothing error)")
    out = []
    for t, hyp in zip(estimate.split(estimate.t), estimate.hyperparameters):
        N = t.numel()
        lo = max(0, (N - _AUTOCORRELATION_WINDOW) // 2)
        tw = t[lo : lo + _AUTOCORRELATION_WINDOW]
        d2 = (tw[:, None] - tw[None, :]).pow(2)
        eye = torch.eye(tw.numel(), dtype=tw.dtype, device=tw.device)
        taus = []
        for ell, sf2, s2 in zip(hyp["lengthscale"], hyp["outputscale"], hyp["noise"]):
            K = sf2 * torch.exp(-0.5 * d2 / ell.pow(2))
            L = torch.linalg.cholesky(K + s2 * eye)
            V = torch.linalg.solve_triangular(L, K, upper=False)
            C = K - V.T @ V
            sd = C.diagonal().clamp_min(1e-300).sqrt()
            R = C / sd[:, None] / sd[None, :]
            rho = torch.stack([R.diagonal(k).mean() for k in range(1, max(2, tw.numel() // 4))])
            stop = int(torch.nonzero(rho <= 0)[0]) if bool((rho <= 0).any()) else rho.numel()
            taus.append(1 + 2 * rho[:stop].sum())
        out.append(torch.stack(taus))
    return torch.stack(out)
