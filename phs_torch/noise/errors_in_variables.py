r"""The regression-noise covariance of the GP-PHS from the time-GP's joint error model.

The GP-PHS regresses estimated derivatives :math:`\hat{\dot x} = \dot x + e_d` on smoothed states
:math:`\hat x = x + e_x` (both from the time-GP, :class:`~phs_torch.derivatives.TimeGPJoint`). To first
order its residual at the truth is :math:`y - f(\hat x) = e_d - J_f(\hat x)\, e_x`, so

.. math::
    \Sigma = C_{dd} + J_f C_{xx} J_f^\top - J_f C_{xd} - C_{dx} J_f^\top

(errors-in-variables, McHutchon & Rasmussen, "Gaussian process training with input noise", NIPS 2011):
a dense block per trajectory, coupled across components by the Jacobian :math:`J_f` of the vector
field; different trajectories are independent. With :math:`J_f = 0` it is the derivative covariance
:math:`C_{dd}` alone. :class:`DenseNoiseGaussianLikelihood` adds such a fixed covariance to a learned
homoscedastic noise inside a gpytorch likelihood (gpytorch has fixed *diagonal* noise only), so the
exact model factorises :math:`K_{phs} + c\,\Sigma + \sigma_0^2 I` at the cost of a diagonal noise; the scale
:math:`c` is 1 or, with ``learn_scale``, a hyperparameter of the marginal likelihood (the time-GP gives the
error's correlation structure, the regression's own likelihood its size).
"""

from __future__ import annotations

from typing import Any

import torch
from gpytorch.constraints import GreaterThan, Positive
from gpytorch.likelihoods import GaussianLikelihood
from linear_operator.operators import DenseLinearOperator
from torch import Tensor

from ..derivatives import TimeGPJoint

__all__ = ["DenseNoiseGaussianLikelihood", "diagonal_blocks", "errors_in_variables_covariance"]


def _trajectory_block(Cxx: Tensor, Cdx: Tensor, Cdd: Tensor, Jf: Tensor | None) -> Tensor:
    """Sigma of one trajectory, point-major ``(N n, N n)``; ``Jf (N, n, n)`` or None (``C_dd`` only)."""
    n, N, _ = Cdd.shape
    blocks = torch.zeros(N, N, n, n, dtype=Cdd.dtype, device=Cdd.device)
    idx = torch.arange(n, device=Cdd.device)
    blocks[:, :, idx, idx] = Cdd.permute(1, 2, 0)
    if Jf is not None:  # components are independent a priori: sums over the component l only
        blocks = blocks + torch.einsum("pil,qjl,lpq->pqij", Jf, Jf, Cxx)
        blocks = blocks - torch.einsum("qji,ipq->pqij", Jf, Cdx) - torch.einsum("pij,jqp->pqij", Jf, Cdx)
    return blocks.transpose(1, 2).reshape(N * n, N * n)


def errors_in_variables_covariance(joint: TimeGPJoint, jacobian: Tensor | None = None) -> Tensor:
    r"""The block-diagonal (over trajectories) :math:`\Sigma` ``(N n, N n)``, point-major, rows in the
    concatenated order of the estimate. ``jacobian (N, n, n)``: :math:`J_f` at the smoothed states (None:
    :math:`C_{dd}` alone)."""
    sizes = [c.shape[-1] for c in joint.Cdd]
    n = joint.Cdd[0].shape[0]
    if jacobian is not None and jacobian.shape != (sum(sizes), n, n):
        raise ValueError(f"`jacobian` must have shape ({sum(sizes)}, {n}, {n}); got {tuple(jacobian.shape)}")
    out = joint.Cdd[0].new_zeros(sum(sizes) * n, sum(sizes) * n)
    row = point = 0
    for k, Nk in enumerate(sizes):
        J = None if jacobian is None else jacobian[point : point + Nk]
        out[row : row + Nk * n, row : row + Nk * n] = _trajectory_block(joint.Cxx[k], joint.Cdx[k], joint.Cdd[k], J)
        row += Nk * n
        point += Nk
    return 0.5 * (out + out.T)


class DenseNoiseGaussianLikelihood(GaussianLikelihood):
    r"""Observation noise :math:`c\,\Sigma + \sigma_0^2 I`: a dense :math:`\Sigma` ``(P, P)`` at the training
    outputs, scaled by :math:`c` (``covariance_scale``: 1, or learned with ``learn_scale``), plus a learned
    homoscedastic :math:`\sigma_0^2` (``noise``). Outputs of another size (test points) get
    :math:`\sigma_0^2 I` only.

    Args:
        covariance: :math:`\Sigma` ``(P, P)``, symmetric PSD (kept as the buffer ``fixed_covariance``; it is not in
            the ``state_dict``: :meth:`payload` holds its diagonal blocks, which :meth:`from_payload` reassembles).
        noise_floor: lower bound of :math:`\sigma_0^2`.
        learn_scale: make :math:`c` a positive hyperparameter (start 1; raw parameter ``raw_covariance_scale``).
    """

    def __init__(self, covariance: Tensor, noise_floor: float = 1e-10, learn_scale: bool = False) -> None:
        super().__init__(noise_constraint=GreaterThan(noise_floor))
        if covariance.dim() != 2 or covariance.shape[0] != covariance.shape[1]:
            raise ValueError(f"`covariance` must be a square matrix (P, P); got shape {tuple(covariance.shape)}")
        if not bool(torch.isfinite(covariance).all()):
            raise ValueError("`covariance` has NaN/inf entries")
        self.register_buffer("fixed_covariance", covariance.detach().clone(), persistent=False)
        self.noise_floor = float(noise_floor)
        self.learn_scale = bool(learn_scale)
        if self.learn_scale:
            constraint = Positive()
            self.register_parameter("raw_covariance_scale", torch.nn.Parameter(
                constraint.inverse_transform(torch.ones((), dtype=covariance.dtype, device=covariance.device))))
            self.register_constraint("raw_covariance_scale", constraint)

    def payload(self) -> dict[str, Any]:
        """What rebuilds this likelihood besides its ``state_dict``: the diagonal blocks of the covariance (one per
        trajectory for an errors-in-variables covariance; :func:`diagonal_blocks`), the floor and ``learn_scale``."""
        return {"blocks": diagonal_blocks(self.fixed_covariance.detach()), "noise_floor": self.noise_floor,
                "learn_scale": self.learn_scale}

    @classmethod
    def from_payload(cls, payload: dict[str, Any]) -> "DenseNoiseGaussianLikelihood":
        """The likelihood of :meth:`payload` (load its ``state_dict`` next)."""
        blocks = payload.get("blocks")
        if not isinstance(blocks, (list, tuple)) or not blocks or not all(isinstance(b, Tensor) and b.dim() == 2 for b in blocks):
            raise ValueError("the dense noise payload must hold `blocks`, a list of square covariance tensors")
        return cls(torch.block_diag(*blocks), float(payload.get("noise_floor", 1e-10)), bool(payload.get("learn_scale", False)))

    def set_covariance(self, covariance: Tensor) -> None:
        r"""Replace :math:`\Sigma` (same shape; e.g. the errors-in-variables covariance with a new Jacobian)."""
        if covariance.shape != self.fixed_covariance.shape or not bool(torch.isfinite(covariance).all()):
            raise ValueError(f"`covariance` must be a finite {tuple(self.fixed_covariance.shape)} matrix; got "
                             f"shape {tuple(covariance.shape)}")
        self.fixed_covariance = covariance.detach().to(self.fixed_covariance).clone()

    @property
    def covariance_scale(self) -> Tensor:
        """The scale :math:`c` of the dense covariance (a 0-d tensor; 1 unless learned)."""
        if not self.learn_scale:
            return torch.ones((), dtype=self.fixed_covariance.dtype, device=self.fixed_covariance.device)
        return self.raw_covariance_scale_constraint.transform(self.raw_covariance_scale)

    def _shaped_noise_covar(self, base_shape: torch.Size, *params, **kwargs):  # gpytorch's hook for the noise
        res = super()._shaped_noise_covar(base_shape, *params, **kwargs)
        if base_shape[-1] == self.fixed_covariance.shape[-1]:
            dense = self.fixed_covariance if not self.learn_scale else self.covariance_scale * self.fixed_covariance
            res = res + DenseLinearOperator(dense)
        return res


def diagonal_blocks(covariance: Tensor) -> list[Tensor]:
    """The finest diagonal blocks ``[(P_k, P_k)]`` of a block-diagonal ``covariance (P, P)`` (``torch.block_diag`` of
    them is the matrix again): a block ends at index e when no row up to e has an entry right of e."""
    nonzero = covariance != 0
    P = covariance.shape[0]
    cols = torch.arange(P, device=covariance.device)
    last = torch.where(nonzero.any(-1), (nonzero * cols).amax(-1), cols)  # each row's last non-zero column
    ends = torch.nonzero(last.cummax(0).values == cols).reshape(-1).tolist()
    edges = [0] + [e + 1 for e in ends]
    return [covariance[a:b, a:b].clone() for a, b in zip(edges[:-1], edges[1:])]
