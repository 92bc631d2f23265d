r"""Sufficient statistics of the collapsed bound with a :class:`~phs_torch.noise.RegressionNoise`: white
rows as they are, AR rows whitened along time.

The bound (:mod:`phs_torch.training.collapsed`) needs, over all outputs p with noise variance
:math:`\Sigma_p`, :math:`\sum_p a_p a_p^\top / \Sigma_p`, :math:`\sum_p a_p y_p / \Sigma_p`,
:math:`\sum_p y_p^2 / \Sigma_p`, :math:`\sum_p \log \Sigma_p` and :math:`\sum_p (k_{pp} - \|a_p\|^2) / \Sigma_p`
with :math:`a_p = L^{-1} k_{u f_p}`. An AR row's outputs are replaced by their innovations
:math:`\tilde y_t = \sum_j w_{t,j} y_{t-j}` (:class:`~phs_torch.noise.Whitening`; unit lower-triangular,
so the likelihood is unchanged); these are linear functionals of H too, with
:math:`\tilde a_t = \sum_j w_{t,j} a_{t-j}`, prior variance
:math:`\tilde k_t = \sum_{j,l} w_{t,j} w_{t,l} k_{ii}(x_{t-j}, x_{t-l})` and noise variance
:math:`\nu_i v_{k_t}/v_p + \sum_j w_{t,j}^2 \sigma^2_{t-j,i}` (the known part's diagonal, see
:mod:`phs_torch.noise.regression`). Rows are processed in chunks, each with the p rows before it.

With the banded errors-in-variables noise of long trajectories (:mod:`phs_torch.noise.banded`) the whole point
is whitened instead: :math:`\tilde y_t = \sum_{d=0}^w W_{t,d}\, y_{t-d}` (n outputs, unit noise),
:math:`\tilde a_t = \sum_d a_{t-d} W_{t,d}^\top`, prior covariance
:math:`\sum_{d,e} W_{t,d} K(x_{t-d}, x_{t-e}) W_{t,e}^\top` (of which the bound needs the trace) and
:math:`\log|\Sigma| = \sum_t \log|D_t|` (:func:`banded_rows`, :func:`banded_statistics`). The collapsed bound
with these statistics is that of the noise :math:`c\, S + \sigma_0^2 I` (Titsias 2009 with a correlated
Gaussian noise, whose trace term is :math:`\mathrm{tr}\,\Sigma^{-1}(K - Q)`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from ..models import VariationalPHSModel
from ..noise import RegressionNoise, block_innovations

__all__ = ["BandedRows", "banded_rows", "banded_statistics", "whitened_statistics"]

#: entries of the per-chunk band matrices ((w + 1) n)^2 per row: bounds the chunk of :func:`banded_statistics`
_BAND_ENTRIES = 1 << 23


def _padded(v: Tensor, p: int) -> Tensor:
    """``v`` with p copies of its first row in front (rows whose filter weight is 0 read them)."""
    return torch.cat([v[:1].expand(p, *v.shape[1:]), v]) if p else v


def whitened_statistics(model: VariationalPHSModel, x: Tensor, y: Tensor, known: Tensor, noise: RegressionNoise,
                        trajectory: Tensor, chunk: int) -> dict[str, Tensor]:
    """The bound's statistics (the keys of :func:`~phs_torch.training.collapsed.collapsed_bound`'s) for
    states ``x (N, n)``, targets ``y (N, n)``, known variances ``known (N, n)`` and the rows' trajectory
    ids ``trajectory (N,)`` (consecutive, time-ordered rows), differentiable in everything learned."""
    kernel = model.covar_module
    strategy = model.variational_strategy
    Z = strategy.inducing_points
    M, n = Z.shape[0], kernel.n
    L = strategy.inducing_factor(Z)
    nu = noise.variances().to(y)
    ar = list(noise.ar_rows)
    white = [i for i in range(n) if i not in ar]
    p = noise.ar_order if ar else 0
    filt = noise.whitening(trajectory) if ar else None
    w = filt.weights().to(y) if filt is not None else None  # (r, N, p + 1)
    ratios = filt.ratios.to(y) if filt is not None else None  # (r, N)
    zero = torch.zeros((), dtype=y.dtype, device=y.device)
    AiA, Aiy = y.new_zeros(M, M), y.new_zeros(M)
    yiy = logdet = trace = zero
    N = x.shape[0]
    for a in range(0, N, chunk):
        b = min(N, a + chunk)
        lo = max(0, a - p)
        pad = p - (a - lo)  # rows before the first one: padding that only zero weights read
        xc = _padded(x[lo:b], pad)  # (p + B, n): row p + j is row a + j
        A = torch.linalg.solve_triangular(L, kernel.hamiltonian_cross_covariance(Z, xc), upper=False).view(M, -1, n)
        kff = (kernel.forward(xc, xc, diag=True) + strategy.jitter_val).view(-1, n)
        B = b - a
        cols, targets, sigmas, priors = [], [], [], []
        if white:
            cols.append(A[:, p:, white].reshape(M, -1))
            targets.append(y[a:b, white].reshape(-1))
            sigmas.append((known[a:b, white] + nu[white]).reshape(-1))
            priors.append(kff[p:, white].reshape(-1))
        if ar:
            yc, sc = _padded(y[lo:b], pad), _padded(known[lo:b], pad)
            for r, i in enumerate(ar):
                wr = w[r, a:b]  # (B, p + 1): weight of row t - j
                shifted = [slice(p - j, p - j + B) for j in range(p + 1)]
                cols.append(sum(wr[:, j] * A[:, s, i] for j, s in enumerate(shifted)))
                targets.append(sum(wr[:, j] * yc[s, i] for j, s in enumerate(shifted)))
                sigmas.append(ratios[r, a:b] * nu[i] + sum(wr[:, j].square() * sc[s, i] for j, s in enumerate(shifted)))
                prior = sum(wr[:, j].square() * kff[s, i] for j, s in enumerate(shifted))
                for j in range(p + 1):
                    for m in range(j + 1, p + 1):
                        cross = kernel.forward(xc[shifted[j]], xc[shifted[m]], diag=True).view(-1, n)[:, i]
                        prior = prior + 2 * wr[:, j] * wr[:, m] * cross
                priors.append(prior)
        Ac, yv, sig, kp = torch.cat(cols, 1), torch.cat(targets), torch.cat(sigmas), torch.cat(priors)
        As = Ac / sig
        AiA = AiA + As @ Ac.T
        Aiy = Aiy + As @ yv
        yiy = yiy + (yv * yv / sig).sum()
        logdet = logdet + sig.log().sum()
        trace = trace + ((kp - Ac.pow(2).sum(0)) / sig).sum()
    return {"L": L, "AiA": AiA, "Aiy": Aiy, "yiy": yiy, "logdet": logdet, "trace": trace}


class BandedRows(NamedTuple):
    r"""Whitened rows of the banded noise: ``A (M, B, n)`` (:math:`\tilde a_t`), ``y (B, n)``
    (:math:`\tilde y_t`), ``prior (B,)`` (the trace of the whitened prior covariance of each point) and
    ``logdet (B,)`` (:math:`\log|D_t|`)."""

    A: Tensor
    y: Tensor
    prior: Tensor
    logdet: Tensor


def banded_rows(model: VariationalPHSModel, L: Tensor, x: Tensor, y: Tensor, band: Tensor, position: Tensor,
                scale: Tensor | float, white: Tensor | float, rows: Tensor) -> BandedRows:
    """The whitened ``rows (B,)`` (ascending indices into the N rows, cheapest when contiguous; each reads its w
    predecessors in its trajectory) of
    states ``x (N, n)``, targets ``y (N, n)``, the noise ``scale * band + white * I`` (``band (N, w + 1, n, n)``,
    ``position (N,)`` in the trajectory) and the inducing factor ``L (M, M)``; see the module doc."""
    kernel = model.covar_module
    Z = model.variational_strategy.inducing_points
    n, w = kernel.n, band.shape[1] - 1
    W, logdet = block_innovations(band, position, scale, white, rows)  # (B, w + 1, n, n), (B,)
    B, P, M = rows.shape[0], (w + 1) * n, Z.shape[0]
    # the rows read: the span from w rows before the first row to the last (padded with copies of row 0 before
    # the data start); a row's lag-d predecessor is read even across a trajectory start, where its weight is 0
    first, span = int(rows[0]), int(rows[-1] - rows[0]) + 1
    pad = max(0, w - first)
    read = torch.arange(first - w + pad, first + span, device=x.device)
    xr, yr = _padded(x[read], pad), _padded(y[read], pad)  # (span + w, n): row b + w is row first + b
    offset = rows - first  # (B,) each row's place in the span
    # each row's filter as one (n, (w + 1) n) matrix against its stacked predecessors [r_{t-w}, ..., r_t] (oldest
    # first), applied lag by lag to the rows read (_BandedProduct: no stacked copy, and a backward pass that adds
    # into one gradient)
    Wt = W.flip(1).permute(0, 2, 1, 3).reshape(B, n, P)  # [W_{t,w} ... W_{t,0}]
    AT = torch.linalg.solve_triangular(L, kernel.hamiltonian_cross_covariance(Z, xr), upper=False)  # (M, (span + w) n)
    start = offset if span != B else None
    At = _BandedProduct.apply(Wt, AT.T.reshape(-1, n, M), start).permute(2, 0, 1)  # (M, B, n)
    yt = _BandedProduct.apply(Wt, yr.unsqueeze(-1), start).squeeze(-1)  # (B, n)
    # the trace of W_t K_t W_t^T with K_t the prior covariance of the stacked predecessors: its block (a, b)
    # (oldest first) is K(x_{t-w+a}, x_{t-w+b}) = G_{a-b}[t-w+a] for a > b and G_{b-a}[t-w+b]^T else, with
    # G_g[r] = K(x_r, x_{r-g}) at the rows read (one batched kernel call); K_t is one gather of entries of G and
    # its transposed blocks, in K_t's layout
    lag = torch.arange(w + 1, device=x.device)
    U = xr.shape[0]
    G = kernel.paired_blocks(xr.repeat(w + 1, 1), xr[(torch.arange(U, device=x.device) - lag[:, None]).clamp_min(0).reshape(-1)])
    entries = torch.cat([G.reshape(-1), G.transpose(-1, -2).reshape(-1)])  # G (w + 1, U, n, n), then its transposes
    a, b = lag[:, None], lag[None, :]
    block = ((a <= b).long() * (w + 1) + (a - b).abs()) * U + offset[:, None, None] + torch.maximum(a, b)  # (B, w+1, w+1)
    within = torch.arange(n, device=x.device)
    index = block[:, :, None, :, None] * (n * n) + within[:, None, None] * n + within  # (B, w + 1, n, w + 1, n)
    Kt = entries.index_select(0, index.reshape(-1)).view(B, P, P)
    # K_ff with the strategy's jitter, as predictions add it
    prior = ((Wt @ Kt) * Wt).sum((-1, -2)) + model.variational_strategy.jitter_val * Wt.square().sum((-1, -2))
    return BandedRows(At, yt, prior, logdet)


class _BandedProduct(torch.autograd.Function):
    r"""``out[b] = sum_k F[b, :, k] R[s_b + k]`` ``(B, n, c)`` for filters ``F (B, n, (w + 1) n)`` (viewed ``(B, n, w + 1,
    n)``, block k for the k-th of the w + 1 stacked rows, oldest first) and rows ``R (S, n, c)`` read from ``s_b``
    (``start (B,)``; None: ``s_b = b``, contiguous rows: one product with the stacks as an overlapping strided view
    of R). (Written here: autograd's backward of that product materialises every stack and scatters it back; this
    one adds each stack's gradient into one buffer, lag by lag.)"""

    @staticmethod
    def forward(ctx, F: Tensor, R: Tensor, start: Tensor | None) -> Tensor:  # type: ignore[override]
        B, n = F.shape[:2]
        L = F.shape[2] // n
        ctx.save_for_backward(F, R)
        ctx.start = start
        if start is None:  # contiguous rows: one product with the overlapping stacks, read in place
            return torch.bmm(F, _stacks(R, B, L))
        F4 = F.view(B, n, L, n)
        out = R.new_zeros(B, n, R.shape[-1])
        for k in range(L):
            out.baddbmm_(F4[:, :, k], R[start + k])
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, None]:  # type: ignore[override]
        # (torch operations only, recorded under create_graph: the Laplace approximation's Hessian differentiates
        # the bound twice)
        F, R = ctx.saved_tensors
        start = ctx.start
        B, n = F.shape[:2]
        L = F.shape[2] // n
        F4 = F.view(B, n, L, n)
        grad_F = None
        if ctx.needs_input_grad[0] and start is None:
            grad_F = torch.bmm(grad, _stacks(R, B, L).transpose(1, 2))
        elif ctx.needs_input_grad[0]:
            grad_F = torch.empty(B, n, L, n, dtype=F.dtype, device=F.device)
            for k in range(L):
                grad_F[:, :, k] = torch.bmm(grad, R[start + k].transpose(1, 2))
            grad_F = grad_F.view(B, n, L * n)
        grad_R = None
        if ctx.needs_input_grad[1]:  # each stack's gradient added into its rows: one buffer, lag by lag
            grad_R = torch.zeros_like(R)
            for k in range(L):
                if start is None:
                    grad_R[k:k + B].baddbmm_(F4[:, :, k].transpose(1, 2), grad)
                else:
                    grad_R.index_add_(0, start + k, torch.bmm(F4[:, :, k].transpose(1, 2), grad))
        return grad_F, grad_R, None


def _stacks(R: Tensor, B: int, L: int) -> Tensor:
    """The B overlapping stacks of L consecutive rows of ``R (S, n, c)``: a strided view ``(B, L n, c)``."""
    S, n, c = R.shape
    return R.contiguous().view(S * n, c).as_strided((B, L * n, c), (n * c, c, 1))


def banded_statistics(model: VariationalPHSModel, x: Tensor, y: Tensor, band: Tensor, position: Tensor,
                      scale: Tensor | float, white: Tensor | float, chunk: int) -> dict[str, Tensor]:
    """The bound's statistics (the keys of :func:`~phs_torch.training.collapsed.collapsed_bound`'s) with the
    banded noise ``scale * band + white * I`` (:func:`banded_rows`) over all N rows, in chunks of at most ``chunk``
    rows (fewer when the band is wide), differentiable in everything learned."""
    Z = model.variational_strategy.inducing_points
    M = Z.shape[0]
    L = model.variational_strategy.inducing_factor(Z)
    width = (band.shape[1] * band.shape[2]) ** 2
    step = max(64, min(chunk, _BAND_ENTRIES // width))
    AiA, Aiy = y.new_zeros(M, M), y.new_zeros(M)
    yiy = logdet = trace = torch.zeros((), dtype=y.dtype, device=y.device)

    def chunk_statistics(L: Tensor, white: Tensor | float, rows: Tensor) -> tuple[Tensor, ...]:
        r = banded_rows(model, L, x, y, band, position, scale, white, rows)
        A = r.A.reshape(M, -1)
        return A @ A.T, A @ r.y.reshape(-1), r.y.square().sum(), r.logdet.sum(), r.prior.sum() - A.square().sum()

    for a in range(0, x.shape[0], step):
        rows = torch.arange(a, min(x.shape[0], a + step), device=x.device)
        # recomputed in the backward pass (activation checkpointing): the graph keeps O(chunk), not O(N w^2)
        parts = checkpoint(chunk_statistics, L, white, rows, use_reentrant=False) if torch.is_grad_enabled() \
            else chunk_statistics(L, white, rows)
        AiA, Aiy = AiA + parts[0], Aiy + parts[1]
        yiy, logdet, trace = yiy + parts[2], logdet + parts[3], trace + parts[4]
    return {"L": L, "AiA": AiA, "Aiy": Aiy, "yiy": yiy, "logdet": logdet, "trace": trace}
