"""Time-GP derivative estimates for long trajectories, linear in N: exact GP posteriors in overlapping windows.

The model is that of :mod:`phs_torch.derivatives` (per trajectory and state component an SE time-GP
``x_j(t) = c_j + f_j(t) + eps``), with two approximations that make the cost O(N W^2) instead of
O(N^3) per trajectory (W the window length):

1. **Hyperparameters from segments.** ``(c, sf^2, l, s^2)`` are fitted by the exact marginal
   likelihood (:func:`phs_torch.derivatives._fit`, the same multi-start L-BFGS on the same
   standardisation) on up to S contiguous segments of ``P = hyperparameter_points`` points spread
   over the trajectory (the whole trajectory when N <= P), then held fixed; per component, the
   segment with the largest outputscale wins. The fits cost O(S P^3), independent of N. (Why not
   the central segment alone, or an average: on the decaying magnet oscillation the quiet middle
   gives a 10-100x smaller sf^2, and the estimates near the start are then over-smoothed and
   over-confident: z-scores of rms 2.5-7.6 instead of ~1.0; a log-average of the segments still
   gives 1.7-3.6.)
2. **Local posteriors.** The trajectory is covered by windows of W consecutive points, consecutive
   windows sharing (at least) ``O = overlap`` points; in each window the exact posterior given *that
   window's data only* is computed (mean and marginal variance of f and df/dt, the closed forms of
   :mod:`phs_torch.derivatives`), and each point takes its estimate from the window in which it is
   most central: window k keeps the points between the midpoints of its overlaps with windows k-1
   and k+1, so every kept point is at least ``floor(O / 2)`` points from an inner window edge.

Each windowed estimate is itself an exact posterior, ``E[f'(t) | y_window]``, so it stays calibrated;
it differs from the full-trajectory posterior by a zero-mean error of variance
``Var[f' | y_window] - Var[f' | y_all]`` (law of total variance). The variances therefore converge
much faster than the means: on the magnet case (lengthscale l = 12.6 points, sf^2 / s^2 = 134),
with O / 2 = (2.5, 5, 10, 15) l, max |dx - dx_exact| / max |dx| = (6e-3, 7e-4, 1.3e-5, 4e-7) and the
relative dx_var differences (1.7e-2, 3e-4, 2e-7, 5e-10). The accuracy against the true derivative
is the exact estimator's already at O / 2 = 2 l (RMSE within 1 %), because the windowing error is
small next to the posterior standard deviation.

Windows are gathered ``chunk // n`` at a time into (B, n, W, W) batches (``chunk`` systems of size W
per batched Cholesky), so memory is O(chunk W^2 + N n), never O(N^2).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor

from ._validation import as_tensor, check_finite, check_int
from .derivatives import (
    DerivativeEstimate,
    _assemble,
    _first_device,
    _fit,
    _hyperparameters_in_data_units,
    _in_data_units,
    _standardisation,
    _trajectories,
)
from .settings import exact_computations

__all__ = ["estimate_derivatives_windowed"]

_HYPER_KEYS = ("lengthscale", "outputscale", "noise", "mean")
_MIN_WINDOW = 8
# warn when floor(overlap / 2) is below this many time-GP lengthscales (in median time steps)
_MIN_HALF_OVERLAP_LENGTHSCALES = 1.5


def _window_layout(N: int, window: int, overlap: int) -> tuple[Tensor, Tensor, int]:
    """Window starts (M,), kept-row bounds (M + 1,) and the window length for N points.

    Window k covers rows ``starts[k] .. starts[k] + W - 1`` and supplies the estimates of rows
    ``bounds[k] .. bounds[k + 1] - 1``. Starts advance by ``window - overlap``; the last window is
    aligned to the end of the trajectory (so it may share more than ``overlap`` points with the
    one before). A trajectory of at most ``window`` points is one window of all its points.
    """
    if N <= window:
        return torch.zeros(1, dtype=torch.int64), torch.tensor([0, N], dtype=torch.int64), N
    stride = window - overlap
    M = -(-(N - window) // stride) + 1
    starts = (torch.arange(M, dtype=torch.int64) * stride).clamp_max(N - window)
    # boundary between windows k-1 and k: the midpoint of their shared rows [starts[k], starts[k-1] + W)
    mid = (starts[1:] + starts[:-1] + window) // 2
    bounds = torch.cat([torch.zeros(1, dtype=torch.int64), mid, torch.tensor([N], dtype=torch.int64)])
    return starts, bounds, window


def _central_segment(N: int, points: int) -> tuple[int, int]:
    """Rows [a, b) of the central contiguous segment of at most ``points`` rows."""
    if N <= points:
        return 0, N
    a = (N - points) // 2
    return a, a + points


def _segments(N: int, points: int, count: int) -> list[tuple[int, int]]:
    """Rows [a, b) of up to ``count`` segments of ``points`` rows, evenly spread from the first row to
    the last (the central one when only one fits or ``count == 1``; all rows when N <= points)."""
    if N <= points:
        return [(0, N)]
    count = min(count, -(-N // points))
    if count == 1:
        return [_central_segment(N, points)]
    starts = [round(i * (N - points) / (count - 1)) for i in range(count)]
    return [(a, a + points) for a in starts]


def _fit_hyperparameters(t: Tensor, x: Tensor, segments: list[tuple[int, int]], max_iter: int) -> dict[str, Tensor]:
    """Time-GP hyperparameters (data units, (n,) each) fitted on segments of one trajectory.

    Each segment is standardised and fitted exactly like a whole trajectory in
    :func:`~phs_torch.estimate_derivatives` (:func:`phs_torch.derivatives._fit`). With several
    segments, component j takes all four values from the segment with the largest fitted
    outputscale ``sf_j^2``: the most energetic part of the trajectory. A smaller-than-true sf^2 over-
    smooths and is over-confident where the signal is large; a larger one costs little.
    """
    fits = []
    for a, b in segments:
        ts, xs = t[a:b], x[a:b]
        T, mu, sd = _standardisation(ts, xs)
        model = _fit((ts - ts[0]) / T, ((xs - mu) / sd).mT.contiguous(), max_iter)
        fits.append(_hyperparameters_in_data_units(model, T, mu, sd))
    if len(fits) == 1:
        return fits[0]
    best = torch.stack([f["outputscale"] for f in fits]).argmax(0, keepdim=True)  # (1, n)
    return {key: torch.stack([f[key] for f in fits]).gather(0, best)[0] for key in fits[0]}


def _check_hyperparameters(
    value: Any, K: int, n: int, dtype: torch.dtype, device: torch.device
) -> list[dict[str, Tensor]]:
    """Per-trajectory hyperparameter dicts (data units) as (n,) tensors; positive scales, finite means."""
    many = isinstance(value, Sequence) and not isinstance(value, (str, bytes, Mapping))
    items = list(value) if many else [value]
    if len(items) != K:
        raise ValueError(f"`hyperparameters` must hold one dict per trajectory ({K}); got {len(items)}")
    out = []
    for k, d in enumerate(items):
        where = f"hyperparameters[{k}]" if many else "hyperparameters"
        if not isinstance(d, Mapping):
            raise TypeError(f"`{where}` must be a dict with keys {_HYPER_KEYS}; got {type(d).__name__}")
        missing = [key for key in _HYPER_KEYS if key not in d]
        if missing:
            raise ValueError(f"`{where}` lacks the key(s) {missing} (needs {list(_HYPER_KEYS)})")
        entry = {}
        for key in _HYPER_KEYS:
            name = f"{where}['{key}']"
            v = check_finite(as_tensor(d[key], name, dtype=dtype, device=device), name)
            if v.dim() == 0:
                v = v.expand(n)
            if v.shape != (n,):
                raise ValueError(f"`{name}` must have shape ({n},) (one per state component); got {tuple(v.shape)}")
            if key != "mean" and bool((v <= 0).any()):
                raise ValueError(f"`{name}` must be positive; got {v.tolist()}")
            entry[key] = v.clone()
        out.append(entry)
    return out


def _check_overlap(lengthscale_points: Tensor, overlap: int, k: int) -> None:
    """Warn when the half-overlap spans fewer than 1.5 lengthscales (``lengthscale_points``: (n,))."""
    j = int(lengthscale_points.argmax())
    ell = float(lengthscale_points[j])
    if overlap // 2 < _MIN_HALF_OVERLAP_LENGTHSCALES * ell:
        warnings.warn(
            f"trajectory {k}: overlap // 2 = {overlap // 2} points is under {_MIN_HALF_OVERLAP_LENGTHSCALES} "
            f"time-GP lengthscales (one is {ell:.0f} time steps, component {j}); the windows miss data that "
            "the exact posterior uses (variances up to 30x larger measured at 0.13 lengthscales): increase "
            "`overlap` (and `window`)",
            UserWarning,
            stacklevel=3,
        )


def _standardised_kernel(
    hyp: dict[str, Tensor], T: Tensor, mu: Tensor, sd: Tensor
) -> tuple[ScaleKernel, Tensor, Tensor]:
    """gpytorch ``ScaleKernel(RBFKernel)`` (batch (n,)), noise (n, 1) and constant (n,) in standardised units.

    Standardised units: time ``s = t / T``, values ``y = (x - mu) / sd``; so ``l_s = l / T``,
    ``sf_s^2 = sf^2 / sd^2``, ``s_s^2 = s^2 / sd^2``, ``c_s = (c - mu) / sd``.
    """
    n = mu.shape[0]
    kernel = ScaleKernel(RBFKernel(batch_shape=torch.Size([n])), batch_shape=torch.Size([n]))
    kernel = kernel.to(device=mu.device, dtype=mu.dtype)
    kernel.base_kernel.lengthscale = (hyp["lengthscale"] / T).view(n, 1, 1)
    kernel.outputscale = hyp["outputscale"] / sd.square()
    noise = (hyp["noise"] / sd.square()).view(n, 1)
    constant = (hyp["mean"] - mu) / sd
    return kernel, noise, constant


def _window_posterior(
    kernel: ScaleKernel, noise: Tensor, constant: Tensor, s: Tensor, y: Tensor, lo: int, hi: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Exact SE posterior of f and df/ds in a batch of windows, at the window rows ``lo .. hi - 1``.

    Args:
        kernel: ``ScaleKernel(RBFKernel)`` with batch_shape (n,); noise: (n, 1); constant: (n,).
        s: (B, W) standardised times of B windows; y: (B, n, W) standardised values.

    Returns:
        mean, var, dmean, dvar, each (B, n, hi - lo).

    With ``K_y = K + s^2 I = L L^T``, ``z = L^{-1} (y - c)``, ``A = L^{-1} K[:, P]`` and
    ``D = L^{-1} dK[P, :]^T`` (P the kept rows, ``dK[p, q] = -(s_p - s_q) / l^2 K[p, q]``)::

        mean = c + A^T z,   var = sf^2 - colsum(A * A),
        dmean = D^T z,      dvar = sf^2 / l^2 - colsum(D * D)

    i.e. the formulas of :mod:`phs_torch.derivatives` (``K alpha = K L^{-T} L^{-1} (y - c)``), with one
    Cholesky and one triangular solve with ``1 + 2 (hi - lo)`` right-hand sides per window.
    """
    B, n, W = y.shape
    R = hi - lo
    inv_l2 = kernel.base_kernel.lengthscale.reciprocal().square()  # (n, 1, 1)
    sf2 = kernel.outputscale[:, None]  # (n, 1)
    c = constant[:, None]  # (n, 1)
    K = kernel(s[:, None, :, None].expand(B, n, W, 1)).to_dense()  # (B, n, W, W)
    rhs = torch.empty(B, n, W, 1 + 2 * R, dtype=y.dtype, device=y.device)
    rhs[..., 0] = y - c
    Kp = rhs[..., 1 : 1 + R]
    Kp.copy_(K[..., lo:hi])  # K[q, p] = K[p, q], p kept
    # dK[p, q] = -(s_p - s_q) / l^2 K[p, q], stored transposed: (s_q - s_p) / l^2 K[q, p]
    torch.mul((s[:, None, :, None] - s[:, None, None, lo:hi]) * inv_l2, Kp, out=rhs[..., 1 + R :])
    K.diagonal(dim1=-2, dim2=-1).add_(noise)
    L = psd_safe_cholesky(K)
    del K, Kp
    Z = torch.linalg.solve_triangular(L, rhs, upper=False)
    del L, rhs
    z, A, D = Z[..., :1], Z[..., 1 : 1 + R], Z[..., 1 + R :]
    mean = c + (A * z).sum(-2)
    var = (sf2 - A.square().sum(-2)).clamp_min(0)
    dmean = (D * z).sum(-2)
    dvar = (sf2 * inv_l2[..., 0] - D.square().sum(-2)).clamp_min(0)
    return mean, var, dmean, dvar


def _windowed_posterior(
    t: Tensor,
    y: Tensor,
    T: Tensor,
    kernel: ScaleKernel,
    noise: Tensor,
    constant: Tensor,
    window: int,
    overlap: int,
    chunk: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Mean and variance of f and df/ds at every row of one trajectory, each (N, n), standardised units.

    ``t``: (N,) times, ``y``: (N, n) standardised values, ``T``: the time unit (``s = t / T``, shifted
    to start at 0 in each window). Windows are processed ``max(1, chunk // n)`` at a time; in each
    batch only the window rows that some window of the batch keeps are solved for.
    """
    N, n = y.shape
    starts, bounds, W = _window_layout(N, window, overlap)
    M = starts.shape[0]
    keep_lo, keep_hi = (bounds[:-1] - starts).tolist(), (bounds[1:] - starts).tolist()
    starts, bounds = starts.to(t.device), bounds.to(t.device)
    owner = torch.repeat_interleave(torch.arange(M, device=t.device), bounds[1:] - bounds[:-1])  # (N,)
    local = torch.arange(N, device=t.device) - starts[owner]  # row index inside its window
    outs = [torch.empty(N, n, dtype=y.dtype, device=y.device) for _ in range(4)]
    offsets = torch.arange(W, device=t.device)
    per_batch = max(1, chunk // n)
    for m0 in range(0, M, per_batch):
        m1 = min(M, m0 + per_batch)
        lo, hi = min(keep_lo[m0:m1]), max(keep_hi[m0:m1])
        idx = starts[m0:m1, None] + offsets  # (B, W)
        tw = t[idx]
        s = (tw - tw[:, :1]) / T  # (B, W); from 0 in each window, so that s / l stays O(W / l)
        post = _window_posterior(kernel, noise, constant, s, y[idx].mT, lo, hi)  # each (B, n, hi - lo)
        r0, r1 = int(bounds[m0]), int(bounds[m1])
        w, j = owner[r0:r1] - m0, local[r0:r1] - lo
        for out, p in zip(outs, post):
            out[r0:r1] = p[w, :, j]
    mean, var, dmean, dvar = outs
    return mean, var, dmean, dvar


def estimate_derivatives_windowed(
    t: Any,
    x: Any,
    *,
    window: int = 256,
    overlap: int = 64,
    max_iter: int = 200,
    hyperparameter_points: int = 512,
    hyperparameter_segments: int = 3,
    chunk: int = 64,
    hyperparameters: Mapping[str, Any] | Sequence[Mapping[str, Any]] | None = None,
    dtype: torch.dtype = torch.float64,
) -> DerivativeEstimate:
    """Estimate dx/dt (and smoothed states) like :func:`~phs_torch.estimate_derivatives`, in O(N W^2).

    Args:
        t: (N,) strictly increasing times, or a list of K such (N_k,) tensors/arrays (regular or
            irregular grids, N_k >= 3).
        x: (N, n) states, or a list of K (N_k, n) tensors/arrays matching ``t``.
        window: W, points per window (>= 8). A trajectory of at most W points is one window, i.e. the
            exact estimator's posterior.
        overlap: O, points shared by consecutive windows (0 <= O < W); every estimate comes from a
            window in which its point is at least ``floor(O / 2)`` points from an inner edge. A
            ``UserWarning`` says when ``floor(O / 2)`` is under 1.5 fitted lengthscales (in median
            time steps); at 2 lengthscales the variances are within ~5 % of the exact posterior's,
            at 10 within 1e-6 (see the module docstring).
        max_iter: L-BFGS iterations per initialisation of the hyperparameter fit.
        hyperparameter_points: P (>= 3), the hyperparameters are fitted on segments of P points of
            each trajectory (all of them when N_k <= P), in O(P^3) each.
        hyperparameter_segments: S (>= 1), the number of segments, evenly spread from the first
            point to the last (at most ceil(N_k / P); S = 1: the central segment). Per component,
            the segment with the largest fitted outputscale gives all four values.
        chunk: (window, component) systems per batched Cholesky (>= 1): the batches are
            (max(1, chunk // n), n, W, W), so the working memory is about 8 chunk W^2 floats
            (130 MB for the defaults). Larger batches are not faster on CPU (cache).
        hyperparameters: instead of fitting, per trajectory a dict (or one dict for one trajectory)
            with (n,) 'lengthscale', 'outputscale', 'noise', 'mean' in the data's units, e.g. the
            ``hyperparameters`` of an earlier :class:`DerivativeEstimate`.
        dtype: floating dtype of the computation and of the outputs. The device is that of the
            first tensor given (CPU for arrays/lists).

    Returns:
        A :class:`DerivativeEstimate` (``dx_cov=None``) at the observed times, with the
        hyperparameters used. ``dx`` is the full time derivative (``G(x) u`` not subtracted).

    Per trajectory, times map to ``s = (t - t_w) / T_P`` (t_w the first time of each window, T_P the
    time span of the central segment of P points) and the states to ``(x_j - mean_j) / std_j`` over
    that segment, in every window; results are mapped back (derivatives scale by std_j / T_P, their
    variances by (std_j / T_P)^2). For N_k <= min(P, W) the result is the exact estimator's.
    """
    window = check_int(window, "window", _MIN_WINDOW)
    overlap = check_int(overlap, "overlap", 0)
    if overlap >= window:
        raise ValueError(f"`overlap` must be smaller than `window` ({window}); got {overlap}")
    max_iter = check_int(max_iter, "max_iter", 1)
    hyperparameter_points = check_int(hyperparameter_points, "hyperparameter_points", 3)
    hyperparameter_segments = check_int(hyperparameter_segments, "hyperparameter_segments", 1)
    chunk = check_int(chunk, "chunk", 1)
    device = _first_device(t, x)
    ts, xs = _trajectories(t, x, dtype, device)
    given = None
    if hyperparameters is not None:
        given = _check_hyperparameters(hyperparameters, len(ts), xs[0].shape[1], dtype, xs[0].device)
    smoothed: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []
    hypers: list[dict[str, Tensor]] = []
    with exact_computations():
        for k, (tk, xk) in enumerate(zip(ts, xs)):
            # units of the windows' standardisation: those of the central segment (the whole
            # trajectory when it has at most P points, as in the exact estimator)
            a, b = _central_segment(tk.shape[0], hyperparameter_points)
            T, mu, sd = _standardisation(tk[a:b], xk[a:b])
            if given is None:
                segments = _segments(tk.shape[0], hyperparameter_points, hyperparameter_segments)
                hyp = _fit_hyperparameters(tk, xk, segments, max_iter)
            else:
                hyp = given[k]
            if tk.shape[0] > window:
                _check_overlap(hyp["lengthscale"] / (tk[1:] - tk[:-1]).median(), overlap, k)
            with torch.no_grad():
                kernel, noise, constant = _standardised_kernel(hyp, T, mu, sd)
                mean, var, dmean, dvar = _windowed_posterior(
                    tk, (xk - mu) / sd, T, kernel, noise, constant, window, overlap, chunk
                )
            smoothed.append(_in_data_units(T, mu, sd, mean, var, dmean, dvar))
            hypers.append(hyp)
    return _assemble(ts, xs, smoothed, hypers)
