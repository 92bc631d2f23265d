r"""Explicit polynomial basis functions in the Hamiltonian, marginalised (Rasmussen & Williams 2006, Sec. 2.7).

The prior :math:`H(x) = \phi(x)^\top \beta + f(x)`, :math:`\beta \sim \mathcal N(0, B)`,
:math:`f \sim \mathcal{GP}(0, k)` makes the targets :math:`y = \Phi \beta + A \nabla f(X) + \varepsilon`
with the design :math:`\Phi_b = A(x_b) \nabla \phi(x_b)` ``(N n, K)``, so

* the hyperparameters (and J/R) maximise the marginal likelihood of
  :math:`y \sim \mathcal N(0, K_y + \Phi B \Phi^\top)` (:func:`basis_marginal_loss`, with
  :func:`~phs_torch.training.fit_exact`'s ``objective``);
* the weights' posterior is :math:`\mathcal N(\bar\beta, C)`, :math:`C = (B^{-1} + \Phi^\top K_y^{-1} \Phi)^{-1}`,
  :math:`\bar\beta = C \Phi^\top K_y^{-1} y` (generalised least squares), and f given
  :math:`\beta` is the GP posterior with targets :math:`y - \Phi \beta` (:func:`condition_on_basis`).

Why: with an SE prior alone the posterior of H reverts to its mean away from the data, and a long
fitted lengthscale makes that reversion look certain; a quartic potential or an exponential chain
then leaves the training region with trajectory bands that cover half of the truth. With the basis,
the spread of H grows like the polynomial outside the training states. The variances B (one per degree) are
hyperparameters like the kernel's: learned by the marginal likelihood (a fixed broad B, the vague
limit, loses to the GP alone on the evidence by the Occam factor of every weight).
"""

from __future__ import annotations

import copy
import math

import torch
from gpytorch.constraints import Positive
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor, nn

from ..models import ExactPHSModel, PolynomialBasis, PolynomialMean
from ..marginal import negative_log_marginal

__all__ = ["BasisPrior", "basis_design", "basis_marginal_loss", "condition_on_basis"]


class BasisPrior(nn.Module):
    r"""The weights' prior :math:`B = \mathrm{diag}(b^2_{d(k)})`: one variance per polynomial degree d, learned
    with the other hyperparameters (``learn=True``: a softplus-constrained ``raw_variance (d,)``) or fixed.

    Args:
        basis: the :class:`~phs_torch.models.PolynomialBasis`.
        variance: the start (or fixed value) of every degree's variance, in the model's units.
        learn: learn the variances by the marginal likelihood.
    """

    def __init__(self, basis: PolynomialBasis, variance: float = 1.0, learn: bool = True) -> None:
        super().__init__()
        self.basis = basis
        start = torch.full((basis.degree,), float(variance), dtype=torch.float64, device=basis.center.device)
        self.raw_variance_constraint = Positive()
        self.raw_variance = nn.Parameter(self.raw_variance_constraint.inverse_transform(start), requires_grad=learn)
        self.register_buffer("degree_of_feature", basis.powers.sum(-1) - 1)

    def variances(self) -> Tensor:
        """The prior variance of each degree ``(d,)``."""
        return self.raw_variance_constraint.transform(self.raw_variance)

    def feature_variances(self) -> Tensor:
        """The prior variance of each weight ``(K,)``."""
        return self.variances()[self.degree_of_feature]


def basis_design(model: ExactPHSModel, basis: PolynomialBasis) -> Tensor:
    r""":math:`\Phi` ``(N n, K)`` point-major: :math:`A(x_b) \nabla \phi(x_b)` at the training states
    (differentiable in learnable J/R)."""
    X = model.train_x
    N, n = X.shape
    structure = model.structure
    A = structure.interconnection(None if structure.is_constant else X)
    A = A.expand(N, n, n) if A.dim() == 2 else A
    return torch.einsum("bij,bkj->bik", A, basis.gradients(X)).reshape(N * n, basis.num_features)


def basis_marginal_loss(model: ExactPHSModel, prior: BasisPrior) -> Tensor:
    r"""Negative log marginal likelihood per observation of :math:`y \sim \mathcal N(0, K_y + \Phi B \Phi^\top)`
    (training mode; one Cholesky factorisation, closed-form gradient). The model must have no prior mean."""
    if model.hamiltonian_mean is not None:
        raise ValueError("basis_marginal_loss: the model already has a prior mean of H; the basis replaces it")
    Phi = basis_design(model, prior.basis)
    y = model.train_targets
    K = model.training_covariance() + (Phi * prior.feature_variances()) @ Phi.T
    return negative_log_marginal(K, y) / y.numel() + 0.5 * math.log(2 * math.pi)


def condition_on_basis(model: ExactPHSModel, prior: BasisPrior) -> PolynomialMean:
    r"""Set the model's prior mean to :math:`\phi^\top \bar\beta` with the weights' posterior covariance C
    (see the module doc) and return it. The model's predictions are then conditional on :math:`\bar\beta`;
    :func:`~phs_torch.sample_hamiltonians` draws :math:`\beta_s \sim \mathcal N(\bar\beta, C)` too."""
    if model.hamiltonian_mean is not None:
        raise ValueError("condition_on_basis: the model already has a prior mean of H; the basis replaces it")
    basis = prior.basis
    if basis.n != model.n:
        raise ValueError(f"`prior.basis` is for n = {basis.n} states; the model has n = {model.n}")
    model.eval()
    with torch.no_grad():
        Phi = basis_design(model, basis)
        L = psd_safe_cholesky(model.training_covariance())
        W = torch.cholesky_solve(Phi, L)  # K_y^{-1} Phi
        precision = Phi.T @ W + torch.diag(1.0 / prior.feature_variances())
        Lp = psd_safe_cholesky(0.5 * (precision + precision.T))
        weights = torch.cholesky_solve((W.T @ model.train_targets).unsqueeze(-1), Lp).squeeze(-1)
        covariance = torch.cholesky_inverse(Lp)
    mean = PolynomialMean(copy.deepcopy(basis), weights, 0.5 * (covariance + covariance.T)).to(Phi.device)
    model.hamiltonian_mean = mean
    model.train()  # drops the posterior cache: the targets are now y - Phi beta_bar
    model.eval()
    return mean
