r"""Drawing posterior sample paths of H from a fitted model (Matheron's rule), dispatched on the model type.

Exact model (data :math:`y = A \nabla H(X) + \varepsilon`, :math:`K_y = K_{phs}(X, X) + \Sigma`):
:math:`v_s = K_y^{-1}(y - A \nabla H^0_s(X) - \varepsilon_s)`, :math:`\varepsilon_s \sim \mathcal N(0, \Sigma)`;
optionally with one J/R per path from a Laplace approximation, each path then conditioned with its own
:math:`K_y(\theta_s)`. Sparse model (:math:`q(u) = N(L m, L S L^\top)`, :math:`K_{uu} = L L^\top`):
:math:`c_s = K_{uu}^{-1}(u_s - H^0_s(Z))`, :math:`u_s \sim q(u)`. New model types register a drawer
with :func:`draw_paths` (``functools.singledispatch``).
"""

from __future__ import annotations

import copy
import functools
from typing import Any, Literal

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor

from ..kernels import to_point_major
from ..models import ExactPHSModel, PolynomialMean, VariationalPHSModel
from ..rng import generator, randn
from ..settings import exact_computations
from ..structure import PHSStructure, Standardisation
from ..training import StructurePosterior, laplace_structure
from ..validation import check_int
from .fourier import FourierPrior
from .mean import BasisWeightPath, MeanPath
from .paths import HamiltonianSamples
from .updates import DerivativeDataUpdate, InducingValueUpdate

__all__ = ["DEFAULT_NUM_FEATURES", "draw_paths", "sample_hamiltonians"]

DEFAULT_NUM_FEATURES = 2048

StructurePosteriorLike = StructurePosterior | Literal["laplace"] | None


def sample_hamiltonians(
    model: Any,
    num_samples: int,
    *,
    num_features: int = DEFAULT_NUM_FEATURES,
    frequencies: Literal["random", "quadrature"] = "random",
    seed: int | None = None,
    structure_posterior: StructurePosteriorLike = None,
) -> HamiltonianSamples:
    r"""Draw ``num_samples`` posterior sample paths of H from a fitted GP-PHS model.

    Args:
        model: an :class:`~phs_torch.models.ExactPHSModel` or a :class:`~phs_torch.models.VariationalPHSModel`
            (paths drawn from q(u)) with an SE base kernel (its current hyperparameters are used; the
            model is put in eval mode).
        num_samples: S.
        num_features: F, the number of Fourier features (even: F/2 frequencies).
        frequencies: ``"random"`` (default) or ``"quadrature"`` (see :mod:`phs_torch.sampling.fourier`;
            the model may then use fewer than F features).
        seed: makes the draw reproducible (the random numbers are drawn on the CPU, so the same seed
            gives the same samples on any device); None uses torch's global generator.
        structure_posterior: None keeps the fitted J/R (point estimate). ``"laplace"`` (or a
            :class:`~phs_torch.training.StructurePosterior` from :func:`~phs_torch.laplace_structure`)
            draws one J/R per path and conditions that path on it (exact model only).

    Returns:
        :class:`HamiltonianSamples` on the model's device and dtype.

    Example:
        >>> H = sample_hamiltonians(model, 64, seed=0)
        >>> H(torch.zeros(5, 2)).shape            # (64, 5)
        >>> f = H.vector_field()                  # torchdiffeq form, x (64, B, 2) -> (64, B, 2)
    """
    S = check_int(num_samples, "num_samples")
    F = check_int(num_features, "num_features")
    if F % 2:
        raise ValueError(f"`num_features` must be even (F/2 frequencies with a cos and a sin feature each); got {F}")
    if frequencies not in ("random", "quadrature"):
        raise ValueError(f"`frequencies` must be 'random' or 'quadrature'; got {frequencies!r}")
    return draw_paths(model, S, F, frequencies, generator(seed), structure_posterior)


@functools.singledispatch
def draw_paths(model: Any, S: int, F: int, frequencies: str, gen: torch.Generator | None,
               structure_posterior: StructurePosteriorLike) -> HamiltonianSamples:
    """The drawer of ``type(model)`` (register new ones with ``@draw_paths.register``)."""
    raise TypeError(f"`model` must be an ExactPHSModel or a VariationalPHSModel; got {type(model).__name__}")


def _se_hyperparameters(model: ExactPHSModel | VariationalPHSModel) -> tuple[Tensor, Tensor]:
    """(outputscale sf^2 (), inverse squared lengthscales (n,)) of the model's SE base kernel."""
    kernel = model.covar_module
    if len(kernel.batch_shape):
        raise ValueError(f"sampling needs a non-batched kernel; got batch_shape {tuple(kernel.batch_shape)}")
    radial = kernel.radial_hyperparameters()
    if radial is None or radial[0] != "se":
        # a Matern's Student-t random features were measured to give 0.18-0.98 of the posterior variance of
        # H's differences near the data at 2048 features, 0.46-1.52 at 32768 (the SE's: 0.82-1.00, 0.91-1.05;
        # experiments/matern_features.py), so they are not offered
        raise ValueError(
            "random-Fourier-feature sample paths need an SE base kernel (RBFKernel or ScaleKernel(RBFKernel)); got "
            f"{type(kernel.base_kernel).__name__}"
            + (": random features of a Matern spectrum (Student-t) under-represent the posterior variance near the "
               "data, so its samples would be over-confident" if radial is not None else "")
        )
    _, scale, inv_lam = radial
    return scale.detach().reshape(()), inv_lam.detach().reshape(-1)


def _mean_path(model: ExactPHSModel | VariationalPHSModel) -> MeanPath | None:
    """A frozen copy of the model's prior mean of H as the samples' mean path (None without one)."""
    mean = model.hamiltonian_mean
    return None if mean is None else MeanPath(copy.deepcopy(mean))


def _transform(model: ExactPHSModel | VariationalPHSModel) -> Standardisation | None:
    """A copy of the model's units transform for its samples (None without one)."""
    tf = getattr(model, "transform", None)
    return None if tf is None else copy.deepcopy(tf)


def _basis_weight_draws(model: ExactPHSModel, S: int, gen: torch.Generator | None) -> BasisWeightPath | None:
    r"""The offsets :math:`\beta_s - \bar\beta \sim \mathcal N(0, C)` ``(S, K)`` of a polynomial mean with a
    weight covariance C, as a path (None for any other mean)."""
    mean = model.hamiltonian_mean
    if not isinstance(mean, PolynomialMean) or mean.weight_covariance is None:
        return None
    C = mean.weight_covariance
    offsets = randn((S, C.shape[0]), gen, C) @ psd_safe_cholesky(C).T
    return BasisWeightPath(copy.deepcopy(mean.basis), offsets)


def _noise_covariance(model: ExactPHSModel) -> Tensor:
    r"""The observation-noise covariance :math:`\Sigma` ``(N n, N n)`` of the model's likelihood."""
    size = model.train_targets.shape[-1]
    lik = model.likelihood
    if not hasattr(lik, "_shaped_noise_covar"):
        raise ValueError(f"sampling needs a Gaussian likelihood; got {type(lik).__name__}")
    with torch.no_grad():
        noise = lik._shaped_noise_covar(torch.Size([size]))
    noise = noise.to_dense() if hasattr(noise, "to_dense") else noise
    if noise.shape != (size, size):
        raise ValueError(f"the likelihood's noise covariance has shape {tuple(noise.shape)}; expected ({size}, {size})")
    return noise.detach()


def _noise_draws(noise: Tensor, S: int, gen: torch.Generator | None) -> Tensor:
    """``(S, N n)`` draws of N(0, Sigma): square roots of a diagonal, else a Cholesky factor."""
    z = randn((S, noise.shape[-1]), gen, noise)
    diag = noise.diagonal()
    if bool((noise - torch.diag_embed(diag)).abs().max() == 0):
        return z * diag.clamp_min(0).sqrt()
    return z @ psd_safe_cholesky(noise).T


def _point_structure(structure: PHSStructure, S: int, n: int) -> tuple[PHSStructure, Tensor | None, Tensor | None]:
    """A frozen copy of the structure and its (J, R) repeated per sample (None when state-dependent)."""
    copied = copy.deepcopy(structure)
    for p in copied.parameters():
        p.requires_grad_(False)
    if not structure.is_constant:
        return copied, None, None
    with torch.no_grad():
        return copied, structure.skew().detach().expand(S, n, n).clone(), structure.dissipation().detach().expand(S, n, n).clone()


def _resolve_structure_posterior(model: ExactPHSModel | VariationalPHSModel,
                                 value: StructurePosteriorLike) -> StructurePosterior | None:
    if isinstance(value, str):
        if value != "laplace":
            raise ValueError(f"`structure_posterior` must be None, 'laplace' or a StructurePosterior; got {value!r}")
        value = laplace_structure(model)
    elif value is not None and not isinstance(value, StructurePosterior):
        raise TypeError(f"`structure_posterior` must be None, 'laplace' or a StructurePosterior; got {type(value).__name__}")
    if value is not None and not model.structure.is_constant:
        raise ValueError("`structure_posterior` needs a constant J/R structure (this one is state-dependent)")
    return value


@draw_paths.register
def _draw_exact(model: ExactPHSModel, S: int, F: int, frequencies: str, gen: torch.Generator | None,
                structure_posterior: StructurePosteriorLike) -> HamiltonianSamples:
    model.eval()
    structure = model.structure
    X, y = model.train_x.detach(), model.train_targets.detach()
    N, n = X.shape
    outputscale, inv_lam = _se_hyperparameters(model)
    posterior = _resolve_structure_posterior(model, structure_posterior)
    prior = FourierPrior.draw(S, F, frequencies, outputscale, inv_lam, gen)
    noise = _noise_covariance(model)
    eps = _noise_draws(noise, S, gen)  # (S, N n)
    grad0 = prior.gradients_at(X)  # (S, N, n)
    with torch.no_grad(), exact_computations():
        struct_copy, skew, dissipation = _point_structure(structure, S, n)
        if posterior is not None:  # one J/R draw per path
            theta = posterior.sample(S, gen).to(X)
            skew, dissipation = posterior.interconnections(structure, theta)
        if structure.is_constant:
            A_train = (skew - dissipation).unsqueeze(1)  # (S, 1, n, n)
        else:
            A_train = structure.interconnection(X).detach().unsqueeze(0)  # (1, N, n, n)
        if posterior is not None and model.hamiltonian_mean is not None:  # each draw's targets: dx - G u - A_s grad m
            gm = model.hamiltonian_mean.gradient(X).unsqueeze(-1)  # (N, n, 1)
            y = y + ((structure.interconnection() - A_train) @ gm).squeeze(-1).reshape(S, N * n)
        resid = y - (A_train @ grad0.unsqueeze(-1)).squeeze(-1).reshape(S, N * n) - eps
        extra = _basis_weight_draws(model, S, gen)
        if extra is not None:  # beta_s = beta_bar + delta_s: each path's targets y - Phi_s delta_s
            grad_basis = torch.einsum("bkj,sk->sbj", extra.basis.gradients(X), extra.offsets)  # (S, N, n)
            resid = resid - (A_train @ grad_basis.unsqueeze(-1)).squeeze(-1).reshape(S, N * n)
        if posterior is None:
            L, _ = model.posterior_cache()
            v = torch.cholesky_solve(resid.T, L).T.reshape(S, N, n)
        else:  # each path has its own K_y = A_s K A_s^T + Sigma
            kernel = model.covar_module
            vs = []
            for s in range(S):
                A = A_train[s, 0]
                K = to_point_major(kernel.constant_blocks(X, X, False, A, A)) + noise
                vs.append(torch.cholesky_solve(resid[s].unsqueeze(-1), psd_safe_cholesky(K)).squeeze(-1))
            v = torch.stack(vs).reshape(S, N, n)
        weights = (A_train.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1) * inv_lam  # Lambda^{-1} A^T v: (S, N, n)
    update = DerivativeDataUpdate(X.clone(), weights, inv_lam.clone(), outputscale.clone())
    paths = [update] if extra is None else [update, extra]
    return HamiltonianSamples(prior, paths, struct_copy, skew, dissipation, _mean_path(model), _transform(model))


@draw_paths.register
def _draw_variational(model: VariationalPHSModel, S: int, F: int, frequencies: str, gen: torch.Generator | None,
                      structure_posterior: StructurePosteriorLike) -> HamiltonianSamples:
    # a J/R posterior (e.g. the Laplace approximation of the collapsed bound, Identification.structure_posterior):
    # J/R drawn independently of H, whose q(u) does not depend on them (the exact model conditions each H draw on
    # its own J/R instead)
    posterior = _resolve_structure_posterior(model, structure_posterior)
    mean = model.hamiltonian_mean
    if isinstance(mean, PolynomialMean) and mean.weight_covariance is not None:
        raise ValueError("a polynomial mean with a weight posterior (condition_on_basis) is supported for the exact model "
                         "only; give the variational model a PolynomialMean without weight_covariance")
    model.eval()
    Z = model.inducing_points.detach()
    M, n = Z.shape
    outputscale, inv_lam = _se_hyperparameters(model)
    prior = FourierPrior.draw(S, F, frequencies, outputscale, inv_lam, gen)
    with torch.no_grad():
        prior_at_Z = prior.shared(Z)  # (M, S)
        L, w, L_S = model.posterior_cache()  # K_uu = L L^T (with the strategy's jitter); q(v) = N(m, L_S L_S^T)
        v = (L.T @ w.unsqueeze(-1)).squeeze(-1)  # the whitened mean m
        u = L @ (v.unsqueeze(-1) + L_S @ randn((M, S), gen, Z))  # u_s = L v_s ~ q(u): (M, S)
        c = torch.cholesky_solve(u - prior_at_Z, L).T  # (S, M)
    structure, skew, dissipation = _point_structure(model.structure, S, n)
    if posterior is not None:
        with torch.no_grad():
            skew, dissipation = posterior.interconnections(model.structure, posterior.sample(S, gen).to(Z))
    update = InducingValueUpdate(Z.clone(), c, inv_lam.clone(), outputscale.clone())
    return HamiltonianSamples(prior, [update], structure, skew, dissipation, _mean_path(model), _transform(model))
