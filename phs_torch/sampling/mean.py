r"""The mean part of posterior sample paths: the prior mean m of H, the same for every sample.

With :math:`H \sim \mathcal{GP}(m, k)` a posterior sample is :math:`H_s = m + H^0_s + \sum_i U^{(i)}_s`
(prior path and update paths of H - m), so the mean path is added as botorch's pathwise samplers
add a mean module to their paths. It evaluates a :class:`~phs_torch.models.mean.HamiltonianMean`
at shared or per-sample states. With a :class:`~phs_torch.models.PolynomialMean` whose weights have a
posterior covariance, each sample also carries its own weight offset :math:`\beta_s - \bar\beta`
(:class:`BasisWeightPath`, composed like an update path).
"""

from __future__ import annotations

from torch import Tensor, nn

from ..models.mean import HamiltonianMean
from ..models.polynomial import PolynomialBasis

__all__ = ["BasisWeightPath", "MeanPath"]


class MeanPath(nn.Module):
    """m at shared states (``shared``: ``x (M, n) -> (M, 1)``, broadcasting over samples) or per-sample states
    (``paired``: ``x (S, M, n)`` -> value ``(S, M)`` and gradient ``(S, M, n)``)."""

    def __init__(self, mean: HamiltonianMean) -> None:
        super().__init__()
        self.mean = mean
        for p in self.mean.parameters():
            p.requires_grad_(False)

    def shared(self, x: Tensor) -> Tensor:
        return self.mean(x).unsqueeze(-1)

    def paired_values(self, x: Tensor) -> Tensor:
        return self.mean(x)

    def paired_gradients(self, x: Tensor) -> Tensor:
        return self.mean.gradient(x)


class BasisWeightPath(nn.Module):
    r""":math:`\phi(x)^\top \delta_s` with per-sample weight offsets ``offsets (S, K)`` of a polynomial basis
    (the interface of :class:`~phs_torch.sampling.UpdatePath`: ``shared``, ``paired``, ``paired_values``)."""

    def __init__(self, basis: PolynomialBasis, offsets: Tensor) -> None:
        super().__init__()
        self.basis = basis
        self.register_buffer("offsets", offsets)

    @property
    def num_points(self) -> int:
        """K (what a chunk of states costs per sample, like an update's points)."""
        return self.offsets.shape[-1]

    def shared(self, x: Tensor) -> Tensor:
        """All S offsets at shared states ``x (M, n)``: ``(M, S)``."""
        return self.basis.features(x) @ self.offsets.T

    def paired(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Offset s and its gradient at its own states: ``x (S, M, n)`` -> ``(S, M)``, ``(S, M, n)``."""
        phi, grad = self.basis.features(x), self.basis.gradients(x)  # (S, M, K), (S, M, K, n)
        weights = self.offsets.unsqueeze(1)  # (S, 1, K)
        return (phi * weights).sum(-1), (grad * weights.unsqueeze(-1)).sum(-2)

    def paired_values(self, x: Tensor) -> Tensor:
        return (self.basis.features(x) * self.offsets.unsqueeze(1)).sum(-1)
