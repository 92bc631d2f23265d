r"""Sparse variational GP-PHS with inter-domain inducing variables on H (see
:mod:`phs_torch.models.inducing`).

The ELBO on a minibatch of B points (B n outputs) is

.. math::
    \frac{1}{Bn} \sum_{b, i} \mathbb{E}_{q}[\log N(y_{bi} \mid f_{bi}, \sigma_{bi}^2)]
    - \frac{\mathrm{KL}(q(v) \,\|\, N(0, I))}{N n},

so ``num_data`` of gpytorch's ``VariationalELBO`` is the number of *outputs* N n (its minibatch
term is averaged over the B n outputs of the flattened, point-major distribution).
"""

from __future__ import annotations

from typing import Any, Literal

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import Likelihood
from gpytorch.variational import CholeskyVariationalDistribution, TrilNaturalVariationalDistribution
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor

from ..data import PHSData
from ..kernels import PHSKernel
from ..likelihoods import KnownNoiseGaussianLikelihood
from ..structure import PHSStructure, StandardisedStructure
from ..validation import DEFAULT_DTYPE, check_states
from .inducing import HamiltonianInducingStrategy, select_inducing_points
from .initialization import initialize_from_data
from .mean import as_hamiltonian_mean
from .posterior import CrossKind, PHSPredictive, claim_structure

__all__ = ["VariationalPHSModel"]


class VariationalPHSModel(PHSPredictive, gpytorch.models.ApproximateGP):
    r"""Sparse variational GP-PHS for large data: M inducing values of H, minibatch ELBO.

    Args:
        inducing_points: initial inducing locations ``(M, n)`` (e.g. :func:`select_inducing_points`).
        structure: the :class:`PHSStructure`; learnable J/R entries are trained with the ELBO.
        base_kernel: kernel of H (default SE with ARD lengthscales).
        likelihood: default :class:`~phs_torch.likelihoods.KnownNoiseGaussianLikelihood`: a learned
            homoscedastic noise plus each minibatch's known derivative variances, passed as
            ``known_noise=`` to the ELBO (:func:`phs_torch.training.variational_elbo_loss` does).
        learn_inducing_locations: whether Z is learned.
        variational_distribution: ``"natural"`` (default; natural parameters of :math:`q(v)`, trained
            by natural-gradient steps with ``gpytorch.optim.NGD`` in
            :func:`phs_torch.training.fit_variational`) or ``"cholesky"`` (mean and Cholesky factor,
            trained by Adam with the rest).
        hamiltonian_mean: the prior mean m of H (as for :class:`~phs_torch.models.ExactPHSModel`); the
            inducing values are then those of H - m.

    Calling the model on x ``(B, n)`` gives q(f(x)) over the flattened point-major ``(B n,)``
    outputs; the ``predict_*`` methods, ``vector_field`` and ``rollout`` are those of
    :class:`ExactPHSModel`.
    """

    def __init__(
        self,
        inducing_points: Any,
        structure: PHSStructure,
        *,
        base_kernel: Kernel | None = None,
        likelihood: Likelihood | None = None,
        learn_inducing_locations: bool = True,
        variational_distribution: Literal["cholesky", "natural"] = "natural",
        hamiltonian_mean: Any = None,
    ) -> None:
        if not isinstance(structure, PHSStructure):
            raise TypeError(f"`structure` must be a PHSStructure; got {type(structure).__name__}")
        mean = as_hamiltonian_mean(hamiltonian_mean, structure.n)
        claim_structure(structure, self)
        Z = check_states(inducing_points, "inducing_points", structure.n, dtype=DEFAULT_DTYPE)
        if variational_distribution == "cholesky":
            distribution = CholeskyVariationalDistribution(Z.shape[0])
        elif variational_distribution == "natural":
            distribution = TrilNaturalVariationalDistribution(Z.shape[0])
        else:
            raise ValueError(f"`variational_distribution` must be 'cholesky' or 'natural'; got {variational_distribution!r}")
        strategy = HamiltonianInducingStrategy(self, Z, distribution, learn_inducing_locations=learn_inducing_locations)
        super().__init__(strategy)
        self.covar_module = PHSKernel(structure, base_kernel)
        self.add_module("transform", structure.standardisation if isinstance(structure, StandardisedStructure) else None)
        self.hamiltonian_mean = mean
        if likelihood is None:
            likelihood = KnownNoiseGaussianLikelihood(noise_constraint=GreaterThan(1e-10))
        self.likelihood = likelihood
        self.to(DEFAULT_DTYPE)
        self._cache: tuple[Tensor, Tensor, Tensor] | None = None

    @classmethod
    def from_data(cls, data: PHSData, structure: PHSStructure, num_inducing: int, *, seed: int = 0,
                  **kwargs: Any) -> "VariationalPHSModel":
        """A model on :func:`phs_torch.data.prepare_data` output: ``num_inducing`` k-means inducing
        points of the states (:func:`select_inducing_points`, ``seed``) and data-scaled initial
        hyperparameters (:func:`~phs_torch.models.initialization.initialize_from_data`); ``kwargs``
        go to the constructor. Train it on :func:`phs_torch.data.as_dataset` of the same data."""
        if not isinstance(data, PHSData):
            raise TypeError(f"`data` must be a PHSData (from phs_torch.prepare_data); got {type(data).__name__}")
        model = cls(select_inducing_points(data.x, num_inducing, seed=seed), structure, **kwargs)
        with torch.no_grad():
            y = model.regression_targets(data.x, data.dx, data.u)
        initialize_from_data(model.covar_module, model.likelihood, data.x, y)
        return model

    @property
    def uses_natural_gradients(self) -> bool:
        return isinstance(self.variational_strategy._variational_distribution, TrilNaturalVariationalDistribution)

    def variational_distribution_parameters(self) -> list[torch.nn.Parameter]:
        """Parameters of q(v) (not the inducing locations)."""
        return list(self.variational_strategy._variational_distribution.parameters())

    @property
    def num_inducing(self) -> int:
        return self.variational_strategy.inducing_points.shape[0]

    @property
    def inducing_points(self) -> Tensor:
        return self.variational_strategy.inducing_points

    @torch.no_grad()
    def set_variational_distribution(self, mean: Tensor, covariance: Tensor) -> None:
        """Set q(v) (natural or Cholesky parameters) to ``N(mean (M,), covariance (M, M))`` of the whitened inducing
        values exactly (gpytorch's initialiser, without its random jitter of the mean), and drop stale caches."""
        dist = self.variational_strategy._variational_distribution
        jitter_free = getattr(dist, "mean_init_std", 0.0)
        dist.mean_init_std = 0.0
        dist.initialize_variational_distribution(
            gpytorch.distributions.MultivariateNormal(mean.detach(), 0.5 * (covariance + covariance.mT).detach()))
        dist.mean_init_std = jitter_free
        self.variational_strategy.variational_params_initialized.fill_(1)
        self.train(self.training)

    def train(self, mode: bool = True) -> "VariationalPHSModel":
        self.variational_strategy._clear_cache()  # gpytorch keeps the last training Cholesky factor otherwise
        return super().train(mode)

    # ------------------------------------------------------------ PHSPredictive
    @property
    def _reference(self) -> Tensor:
        return self.inducing_points

    def posterior_cache(self) -> tuple[Tensor, Tensor, Tensor]:
        r"""``(L, w, L_S)``: Cholesky of :math:`K_{uu}` ``(M, M)``, :math:`w = L^{-\top} m` ``(M,)``,
        the variational Cholesky factor :math:`L_S` ``(M, M)`` (whitened :math:`S = L_S L_S^\top`); detached."""
        if self._cache is None:
            strategy = self.variational_strategy
            with torch.no_grad():
                L = strategy.inducing_factor(strategy.inducing_points)
                q = strategy.variational_distribution  # q(v) = N(m, S), whitened
                w = torch.linalg.solve_triangular(L.T, q.mean.unsqueeze(-1), upper=True).squeeze(-1)
                L_S = psd_safe_cholesky(q.covariance_matrix)
            self._cache = (L, w, L_S)
        return self._cache

    def _pseudo_cross(self, x: Tensor, kind: CrossKind) -> Tensor:
        Z = self.inducing_points.detach()
        kernel = self.covar_module
        if kind == "hamiltonian":
            return kernel.hamiltonian_covariance(x, Z)
        cross = kernel.hamiltonian_cross_covariance(Z, x, interconnection=(kind == "derivative"))
        return cross.transpose(-1, -2)

    def _pseudo_weights(self) -> Tensor:
        return self.posterior_cache()[1]

    def _explained_factors(self, cross: Tensor) -> list[tuple[float, Tensor]]:
        L, _, L_S = self.posterior_cache()
        V = torch.linalg.solve_triangular(L, cross.transpose(-1, -2), upper=False)  # L^{-1} C^T
        return [(1.0, V), (-1.0, L_S.transpose(-1, -2) @ V)]
