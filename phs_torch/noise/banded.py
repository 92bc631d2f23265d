r"""The errors-in-variables noise of long trajectories: a banded covariance and its block innovations filter.

With the time-GP's joint error model kept at lags :math:`0 \le d \le w`
(:class:`~phs_torch.derivatives.BandedJoint`), the regression residual at the truth,
:math:`r_t = e_{d,t} - J_f(x_t)\, e_{x,t}` (:mod:`phs_torch.noise.errors_in_variables`), has the blocks

.. math::
    S_{t,d} = \mathrm{cov}(r_t, r_{t-d}) = C_{dd} + J_t C_{xx} J_{t-d}^\top - C_{dx} J_{t-d}^\top - J_t C_{xd}
    \qquad (n \times n,\ C_{\cdot\cdot} \text{ diagonal over components at lag } d),

:func:`errors_in_variables_band`. The regression's noise covariance is that band (zero beyond lag w) times a
scale c, plus a learned :math:`\sigma_0^2 I`. It is whitened point by point (:func:`block_innovations`): the
Vecchia approximation (Vecchia 1988; Katzfuss & Guinness, Stat. Sci. 2021) conditions the residual of point t
on those of its w predecessors in the same trajectory,

.. math::
    r_t \mid r_{t-1..t-w} \sim N\Big(\sum_{d \ge 1} B_{t,d}\, r_{t-d},\ D_t\Big), \qquad
    \tilde r_t = L_t^{-1}\Big(r_t - \sum_{d \ge 1} B_{t,d}\, r_{t-d}\Big) \sim N(0, I),

with :math:`[B_{t,1} \dots B_{t,w}] = \Sigma_{t,\mathrm{past}} \Sigma_{\mathrm{past}}^{-1}`, :math:`D_t = L_t L_t^\top`
the conditional covariance. So the filter :math:`W_{t,0} = L_t^{-1}`, :math:`W_{t,d} = -L_t^{-1} B_{t,d}` is
unit-block lower triangular with :math:`\log|\Sigma| \approx \sum_t \log|D_t|`, exact when every point's
predecessors are the whole trajectory before it, and costs :math:`O(N (w n)^3)` time in chunks of points.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..derivatives import BandedJoint
from .regression import trajectory_positions

__all__ = ["BandedNoise", "block_innovations", "errors_in_variables_band", "past_blocks"]


def _cholesky(A: Tensor) -> Tensor:
    """Batched lower Cholesky factors of ``A (B, k, k)``; the few matrices that are not positive definite (a band
    assembled from windows is PSD only up to the windows' error) get their eigenvalues raised to 1e-10 of their
    largest first. (Written here: linear_operator's ``psd_safe_cholesky`` adds one absolute jitter to the whole
    batch, too little for some matrices and too much for others.)"""
    L, info = torch.linalg.cholesky_ex(A)
    bad = info != 0
    if not bool(bad.any()):
        return L
    vals, vecs = torch.linalg.eigh(A[bad])
    floor = 1e-10 * vals.abs().amax(-1, keepdim=True).clamp_min(1e-300)
    fixed = (vecs * vals.clamp_min(floor).unsqueeze(-2)) @ vecs.transpose(-1, -2)
    L = L.clone()
    L[bad] = torch.linalg.cholesky(0.5 * (fixed + fixed.transpose(-1, -2)))
    return L


def _local_positions(position: Tensor, read: Tensor) -> Tensor:
    """Positions of the ``read`` rows, capped where the row before in ``read`` is not the previous row (so that a
    gathered subset never reads across a gap as if the rows were consecutive)."""
    gap = torch.ones_like(read, dtype=torch.bool)
    gap[1:] = read[1:] != read[:-1] + 1
    return torch.minimum(position, trajectory_positions(gap.cumsum(0)))  # each run of consecutive rows as one


def errors_in_variables_band(joint: BandedJoint, position: Tensor, jacobian: Tensor | None = None) -> Tensor:
    r"""The blocks :math:`S_{t,d}` ``(N, w + 1, n, n)`` of the banded errors-in-variables covariance (module doc)
    for all trajectories concatenated; ``position (N,)`` is each row's index in its trajectory and
    ``jacobian (N, n, n)`` :math:`J_f` at the smoothed states (None: :math:`C_{dd}` alone). Zero where t - d
    leaves the trajectory. Built trajectory by trajectory in chunks of rows, so that the temporaries stay small."""
    n, L = joint.dd[0].shape[0], joint.dd[0].shape[-1]
    N = sum(c.shape[1] for c in joint.dd)
    if position.shape != (N,):
        raise ValueError(f"`position` must have shape ({N},); got {tuple(position.shape)}")
    if jacobian is not None and jacobian.shape != (N, n, n):
        raise ValueError(f"`jacobian` must have shape ({N}, {n}, {n}); got {tuple(jacobian.shape)}")
    out = joint.dd[0].new_empty(N, L, n, n)
    lag = torch.arange(L, device=out.device)
    offset = 0
    for xx, dx, xd, dd in zip(joint.xx, joint.dx, joint.xd, joint.dd):  # each (n, N_k, w + 1)
        for a in range(0, dd.shape[1], _BAND_ROWS):
            b = min(dd.shape[1], a + _BAND_ROWS)
            rows = torch.arange(offset + a, offset + b, device=out.device)
            valid = lag <= position[rows, None]  # (B, w + 1): t - d in t's trajectory
            S = torch.diag_embed(dd[:, a:b].permute(1, 2, 0))  # (B, w + 1, n, n)
            if jacobian is not None:
                Cxx, Cdx, Cxd = (c[:, a:b].permute(1, 2, 0) for c in (xx, dx, xd))  # (B, w + 1, n)
                Jt = jacobian[rows]  # J_t
                Jp = jacobian[torch.where(valid, rows[:, None] - lag, rows[:, None])]  # J_{t-d} (B, w + 1, n, n)
                S = S + torch.einsum("til,tdjl,tdl->tdij", Jt, Jp, Cxx)
                S = S - Jp.transpose(-1, -2) * Cdx[..., :, None]  # [i, j] = J_{t-d}[j, i] C_dx,i
                S = S - Jt[:, None] * Cxd[..., None, :]  # [i, j] = J_t[i, j] C_xd,j
            out[offset + a:offset + b] = S * valid.to(S.dtype)[..., None, None]
        offset += dd.shape[1]
    return out


#: rows per chunk of :func:`errors_in_variables_band`
_BAND_ROWS = 1 << 15


def past_blocks(band: Tensor, position: Tensor, rows: Tensor | None = None) -> tuple[Tensor, Tensor]:
    r"""For each of ``rows (B,)`` (default all N) the covariance of its stacked predecessors
    :math:`(r_{t-1}, \dots, r_{t-w})` ``(B, w n, w n)`` and their cross-covariance with :math:`r_t` ``(B, n, w n)``,
    from the ``band (N, w + 1, n, n)`` and the rows' ``position (N,)`` in their trajectories (predecessors outside
    t's trajectory get an identity block and no cross-covariance, so that they get zero weight)."""
    N, L, n, _ = band.shape
    w = L - 1
    rows = torch.arange(N, device=band.device) if rows is None else rows
    B = rows.shape[0]
    pos = position[rows]
    lags = torch.arange(1, w + 1, device=band.device)
    a, b = lags[:, None], lags[None, :]
    later, lag = torch.minimum(a, b), (a - b).abs()  # cov(r_{t-a}, r_{t-b}) = S_{t - min(a, b), |a - b|} (a <= b)
    # one gather of every entry, in the layout of the result: from the band, its transposed blocks
    # (cov(r_{t-a}, r_{t-b}) = S^T for a > b), an identity block (a predecessor outside t's trajectory, a == b) and
    # a zero block (outside, a != b)
    eye = torch.eye(n, dtype=band.dtype, device=band.device)
    entries = torch.cat([band.reshape(-1), band.transpose(-1, -2).reshape(-1), eye.reshape(-1), eye.new_zeros(n * n)])
    inside = pos[:, None, None] >= torch.maximum(a, b)  # (B, w, w)
    block = torch.where(inside, ((a > b) * N + (rows[:, None, None] - later).clamp_min(0)) * L + lag,
                        2 * N * L + (a != b).long())
    within = torch.arange(n, device=band.device)
    index = block[:, :, None, :, None] * (n * n) + within[:, None, None] * n + within  # (B, w, n, w, n)
    past = entries[index.reshape(B, w * n, w * n)]
    valid = (pos[:, None] >= lags).to(band.dtype)[..., None, None]  # (B, w, 1, 1)
    cross = (band[rows, 1:] * valid).permute(0, 2, 1, 3).reshape(B, n, w * n)
    return past, cross


def block_innovations(band: Tensor, position: Tensor, scale: Tensor | float = 1.0, white: Tensor | float = 0.0,
                      rows: Tensor | None = None) -> tuple[Tensor, Tensor]:
    r"""The filter :math:`W_{t,d}` ``(B, w + 1, n, n)`` and :math:`\log|D_t|` ``(B,)`` (module doc) of the noise
    ``scale * band + white * I`` at ``rows (B,)`` (default all N rows of ``band (N, w + 1, n, n)``; ``position (N,)``
    is each row's index in its trajectory), differentiable in ``scale`` and ``white``.

    The band is data: its blocks are gathered without a graph, and the conditional covariances are formed from them
    linearly in ``scale`` and ``white``, so the backward pass runs through the per-row factorisations only."""
    N, L, n, _ = band.shape
    rows = torch.arange(N, device=band.device) if rows is None else rows
    B = rows.shape[0]
    eye = torch.eye(n, dtype=band.dtype, device=band.device)
    with torch.no_grad():
        D0 = band[rows, 0]
        if L > 1:
            # the rows read: ``rows`` and their predecessors
            lag = torch.arange(L, device=band.device)
            read = torch.unique((rows[:, None] - lag).clamp_min(0))
            local = torch.full((N,), -1, dtype=torch.long, device=band.device)
            local[read] = torch.arange(read.shape[0], device=band.device)
            sub_pos = _local_positions(position[read], read)
            past0, cross0 = past_blocks(band[read], sub_pos, local[rows])
            # which predecessors lie in the row's trajectory (their diagonal blocks get the white part; the others
            # are identity blocks, neither scaled nor whitened)
            inside = (sub_pos[local[rows]][:, None] >= lag[1:]).to(band.dtype).repeat_interleave(n, 1)  # (B, w n)
            past0 = past0 - torch.diag_embed(1 - inside)

    D = scale * D0 + white * eye
    if L == 1:
        LD = torch.linalg.cholesky(D)
        W0 = torch.linalg.solve_triangular(LD, eye.expand(B, n, n), upper=False)
        return W0[:, None], 2 * LD.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    past = scale * past0 + torch.diag_embed(white * inside + (1 - inside))
    cross = scale * cross0
    Lp = _cholesky(past)
    Bt = torch.cholesky_solve(cross.transpose(-1, -2), Lp).transpose(-1, -2)  # (B, n, w n)
    D = D - Bt @ cross.transpose(-1, -2)
    LD = _cholesky(0.5 * (D + D.transpose(-1, -2)))
    W0 = torch.linalg.solve_triangular(LD, eye.expand(B, n, n), upper=False)
    Wd = -(W0 @ Bt).reshape(B, n, L - 1, n).permute(0, 2, 1, 3)  # (B, w, n, n)
    return torch.cat([W0[:, None], Wd], 1), 2 * LD.diagonal(dim1=-2, dim2=-1).log().sum(-1)


class BandedNoise(torch.nn.Module):
    r"""The banded noise covariance :math:`S` of the regression rows: its blocks ``band (N, w + 1, n, n)``
    (:func:`errors_in_variables_band`) and each row's ``position (N,)`` in its trajectory, kept as buffers (not in
    the ``state_dict``: the training noise is not needed to predict from a variational posterior). The collapsed
    bound whitens it with :func:`block_innovations`."""

    def __init__(self, band: Tensor, position: Tensor) -> None:
        super().__init__()
        if band.dim() != 4 or band.shape[-1] != band.shape[-2] or position.shape != band.shape[:1]:
            raise ValueError(f"`band` must have shape (N, w + 1, n, n) and `position` (N,); got {tuple(band.shape)} "
                             f"and {tuple(position.shape)}")
        if not bool(torch.isfinite(band).all()):
            raise ValueError("`band` has NaN/inf entries")
        self.register_buffer("band", band.detach().clone(), persistent=False)
        self.register_buffer("position", position.detach().to(torch.long).clone(), persistent=False)

    @property
    def width(self) -> int:
        return self.band.shape[1] - 1

    def dense(self, rows: Tensor | None = None) -> Tensor:
        """The covariance ``(R n, R n)`` (point-major) of ``rows (R,)`` (ascending; default all N), zero beyond the band."""
        N, L, n, _ = self.band.shape
        rows = torch.arange(N, device=self.band.device) if rows is None else rows
        lag = rows[:, None] - rows[None, :]  # (R, R): row i later than row j by lag
        start = rows - self.position[rows]  # each row's trajectory start
        same = start[:, None] == start[None, :]
        near = same & (lag.abs() < L)
        later = torch.where(lag >= 0, rows[:, None], rows[None, :]).expand_as(lag)
        blocks = self.band[later, lag.abs().clamp_max(L - 1)]  # (R, R, n, n): S_{later, |lag|}
        blocks = torch.where((lag < 0)[..., None, None], blocks.transpose(-1, -2), blocks) * near[..., None, None]
        R = rows.shape[0]
        out = blocks.permute(0, 2, 1, 3).reshape(R * n, R * n)
        return 0.5 * (out + out.T)
