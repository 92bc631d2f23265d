r"""Exact GP-PHS model: a gpytorch ``ExactGP`` on states and derivative targets.

Data: states :math:`X \in \mathbb{R}^{N \times n}`, state derivatives :math:`\dot X` (estimated or
measured) and inputs U. The targets are the derivatives minus the known input term,

.. math::
    y_b = \dot x_b - G(x_b) u_b = A(x_b) \nabla H(x_b) + \varepsilon_b ,

flattened point-major to ``(N n,)``; the PHS kernel makes :math:`y` jointly Gaussian under the GP
prior on H. With :math:`K_y = K_{phs}(X, X) + \Sigma` and :math:`\alpha = K_y^{-1} y`:

.. math::
    \mathbb{E}[H(x)] = k_{Hf}(x, X)\,\alpha, \qquad
    \mathrm{Var}[H(x)] = k(x, x) - k_{Hf}(x, X) K_y^{-1} k_{fH}(X, x),

and likewise for :math:`\nabla H` and :math:`f = A \nabla H`. H is identified only up to a constant
(the data see its gradient); the posterior mean has the prior's zero mean as that constant. With a prior
mean m of H (``hamiltonian_mean``, :mod:`phs_torch.models.mean`) the targets are
:math:`\dot x - G u - A \nabla m` and m is added back to every prediction.
"""

from __future__ import annotations

from typing import Any

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import FixedNoiseGaussianLikelihood, GaussianLikelihood, Likelihood
from linear_operator.operators import DiagLinearOperator, SumLinearOperator
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor

from ..data import PHSData
from ..kernels import PHSKernel
from ..noise import DenseNoiseGaussianLikelihood, RegressionNoise, RegressionNoiseLikelihood
from ..settings import exact_computations
from ..structure import PHSStructure, Standardisation, StandardisedStructure
from ..validation import DEFAULT_DTYPE, as_tensor, check_finite, check_positive, check_states
from .initialization import initialize_from_data
from .mean import as_hamiltonian_mean, mean_drift
from .posterior import CrossKind, PHSPredictive, claim_structure

__all__ = ["ExactPHSModel", "add_noise", "check_inputs"]


def check_inputs(u: Any, N: int, m: int, name: str = "train_u") -> Tensor | None:
    """Inputs at the training points: None, or ``(N, m)`` (``(N,)`` accepted for m = 1)."""
    if u is None:
        return None
    if m == 0:
        raise ValueError(f"`{name}` was given but the structure has no input matrix G")
    u = as_tensor(u, name)
    if u.dim() == 1 and m == 1:
        u = u.unsqueeze(-1)
    if u.shape != (N, m):
        raise ValueError(f"`{name}` must have shape (N, m) = ({N}, {m}); got shape {tuple(u.shape)}")
    return check_finite(u, name)


def add_noise(K: Tensor, noise: Any) -> Tensor:
    """``K + noise`` as a new dense matrix, for a dense ``K (..., P, P)`` and a likelihood's noise covariance of the
    same shape (a tensor, a linear operator or a sum of them): the dense parts, then the diagonal ones in place
    (linear_operator's ``to_dense`` of the sum would build each diagonal part as a dense matrix first)."""
    parts = list(noise.linear_ops) if isinstance(noise, SumLinearOperator) else [noise]
    out = None
    for part in parts:
        if not isinstance(part, DiagLinearOperator):
            dense = part if isinstance(part, Tensor) else part.to_dense()
            out = K + dense if out is None else out.add_(dense)
    out = K.clone() if out is None else out
    for part in parts:
        if isinstance(part, DiagLinearOperator):
            out.diagonal(dim1=-2, dim2=-1).add_(part.diagonal(dim1=-2, dim2=-1))
    return out


class ExactPHSModel(PHSPredictive, gpytorch.models.ExactGP):
    r"""Exact Gaussian-process port-Hamiltonian model (GP-PHS).

    Args:
        train_x: states ``(N, n)``.
        train_dx: state derivatives ``(N, n)`` (estimated, e.g. by
            :func:`phs_torch.derivatives.estimate_derivatives`, or measured).
        structure: the :class:`PHSStructure` (J, R, G); its learnable entries are trained with the
            kernel hyperparameters.
        train_u: inputs at the training points ``(N, m)``; None means no input. The model subtracts
            :math:`G(x) u` from ``train_dx``.
        base_kernel: kernel of H (default SE with ARD lengthscales, closed form).
        noise: optional fixed derivative-noise variances ``(N, n)`` (e.g. the derivative
            estimator's posterior variances); then a ``FixedNoiseGaussianLikelihood`` is used, with a
            learned additional homoscedastic noise when ``learn_additional_noise``.
        likelihood: a gpytorch Gaussian likelihood to use instead (e.g. the correlated noise of
            :class:`~phs_torch.noise.RegressionNoiseLikelihood`).
        initialize: set lengthscales, signal and noise variances from the data scale.
        hamiltonian_mean: the prior mean m of H (:mod:`phs_torch.models.mean`): None (zero), a
            :class:`~phs_torch.models.mean.HamiltonianMean` such as ``KineticEnergy(n, velocity=[1])``, any
            differentiable module ``(..., n) -> (...)``, or a spec ``{type: kinetic, velocity: [1]}``.

    With a :class:`~phs_torch.structure.StandardisedStructure` the training data are in its standardised units
    and the model keeps its :class:`~phs_torch.structure.Standardisation` as ``transform``: every public
    prediction, sample and rollout is then in the data's units (:mod:`phs_torch.models.posterior`).

    ``model(x)`` in eval mode is gpytorch's predictive distribution of the flattened, point-major
    :math:`f = A \nabla H` at ``x (M, n)``; the ``predict_*`` methods give shaped results.
    """

    def __init__(
        self,
        train_x: Any,
        train_dx: Any,
        structure: PHSStructure,
        train_u: Any = None,
        *,
        base_kernel: Kernel | None = None,
        noise: Any = None,
        learn_additional_noise: bool = True,
        likelihood: Likelihood | None = None,
        initialize: bool = True,
        hamiltonian_mean: Any = None,
    ) -> None:
        if not isinstance(structure, PHSStructure):
            raise TypeError(f"`structure` must be a PHSStructure; got {type(structure).__name__}")
        n = structure.n
        x = check_states(train_x, "train_x", n, dtype=DEFAULT_DTYPE)
        dx = check_states(train_dx, "train_dx", n, dtype=DEFAULT_DTYPE)
        N = x.shape[0]
        if dx.shape[0] != N:
            raise ValueError(f"`train_dx` must have as many rows as `train_x` ({N}); got {dx.shape[0]}")
        u = check_inputs(train_u, N, structure.m)
        claim_structure(structure, self)
        structure = structure.to(DEFAULT_DTYPE)
        if not structure.is_constant:
            structure.check(x)
        mean = as_hamiltonian_mean(hamiltonian_mean, n)
        with torch.no_grad():
            targets = structure.drift_targets(x, dx, u) - mean_drift(structure, mean, x)
        if likelihood is None:
            if noise is not None:
                noise = check_states(noise, "noise", n, dtype=DEFAULT_DTYPE)
                if noise.shape[0] != N or bool((noise < 0).any()):
                    raise ValueError(f"`noise` must be non-negative variances of shape ({N}, {n})")
                likelihood = FixedNoiseGaussianLikelihood(
                    noise=noise.reshape(-1).clamp_min(1e-12),
                    learn_additional_noise=learn_additional_noise,
                    noise_constraint=GreaterThan(1e-10),
                )
            else:
                likelihood = GaussianLikelihood(noise_constraint=GreaterThan(1e-8))
        super().__init__(x, targets.reshape(-1), likelihood)
        self.covar_module = PHSKernel(structure, base_kernel)
        self.add_module("transform", structure.standardisation if isinstance(structure, StandardisedStructure) else None)
        self.hamiltonian_mean = mean
        # the raw data: with learnable entries of G the targets dx - G u are recomputed at every evaluation
        self.register_buffer("train_dx", dx.clone(), persistent=False)
        self.register_buffer("train_u", None if u is None else u.clone(), persistent=False)
        self.to(DEFAULT_DTYPE)
        self._cache: tuple[Tensor, Tensor] | None = None
        if initialize:
            self.initialize_from_data()

    @classmethod
    def from_data(
        cls,
        data: PHSData,
        structure: PHSStructure,
        *,
        derivative_noise: bool = True,
        noise_scale: float = 1.0,
        regression_noise: RegressionNoise | None = None,
        **kwargs: Any,
    ) -> "ExactPHSModel":
        """Build a model from :func:`phs_torch.data.prepare_data` output (``kwargs``: e.g. ``hamiltonian_mean``,
        ``likelihood``, ``base_kernel``, as for the constructor).

        With ``derivative_noise`` (default) the regression noise of the data
        (:attr:`~phs_torch.data.PHSData.regression_noise`: the derivative estimator's variances,
        inflated for their correlation) is the fixed part of a heteroscedastic observation noise, plus
        a learned homoscedastic part: the estimates are not equally good everywhere, and one i.i.d.
        noise makes the model over-confident. ``noise_scale`` multiplies that noise further. With a
        ``regression_noise`` (:class:`~phs_torch.noise.RegressionNoise`) the learned part is that
        module's (per-row variances, AR equation error per trajectory), in a
        :class:`~phs_torch.noise.RegressionNoiseLikelihood`.
        """
        if not isinstance(data, PHSData):
            raise TypeError(f"`data` must be a PHSData (from phs_torch.prepare_data); got {type(data).__name__}")
        check_positive(noise_scale, "noise_scale")
        noise = data.regression_noise * float(noise_scale) if derivative_noise and bool((data.dx_var > 0).any()) else None
        if regression_noise is not None:  # the known part, learned rows and AR blocks in one dense covariance
            known = torch.zeros_like(data.x) if noise is None else noise
            kwargs["likelihood"] = RegressionNoiseLikelihood(regression_noise, known, data.estimate.trajectory
                                                             if data.estimate.trajectory.shape[0] == data.num_points else None)
        return cls(data.x, data.dx, structure, data.u, noise=noise, **kwargs)

    # ------------------------------------------------------------------ basics
    @property
    def train_x(self) -> Tensor:
        """Training states ``(N, n)``."""
        return self.train_inputs[0]

    @property
    def train_targets(self) -> Tensor:
        r"""The regression targets :math:`\dot x - G(x) u - A(x) \nabla m(x)`, flattened point-major ``(N n,)``;
        recomputed from ``train_dx`` and ``train_u`` (differentiably) when G has learnable entries or a prior
        mean is set (its drift moves with learnable J/R and its own parameters)."""
        if "covar_module" not in self._modules:  # inside the constructor
            return self._train_targets
        G = self.structure.G
        learnable_gain = G is not None and G.has_learnable_entries and self.train_u is not None
        if learnable_gain or self.hamiltonian_mean is not None:
            return self.regression_targets(self.train_x, self.train_dx, self.train_u).reshape(-1)
        return self._train_targets

    @train_targets.setter
    def train_targets(self, value: Tensor) -> None:
        self._train_targets = value

    def training_payload(self) -> dict[str, Tensor | None]:
        """What rebuilds this model besides its ``state_dict`` (which gpytorch's ``ExactGP`` does not fill
        with its data): ``train_x``, ``train_dx``, ``train_u``, the fixed noise variances, the spec of the
        prior mean of H (None without one; a mean without a spec must be given to :meth:`from_payload`) and,
        with a :class:`~phs_torch.noise.RegressionNoiseLikelihood`, its layout and known variances; with a units
        transform its values (``transform``), with a dense noise covariance its per-trajectory blocks
        (``dense_noise``, :meth:`~phs_torch.noise.DenseNoiseGaussianLikelihood.payload`)."""
        lik = self.likelihood
        fixed = lik.noise_covar.noise if isinstance(lik, FixedNoiseGaussianLikelihood) else None
        mean = self.hamiltonian_mean
        return {
            "train_x": self.train_x.detach().clone(),
            "train_dx": self.train_dx.detach().clone(),
            "train_u": None if self.train_u is None else self.train_u.detach().clone(),
            "fixed_noise": None if fixed is None else fixed.detach().clone(),
            "hamiltonian_mean": None if mean is None else mean.spec(),
            "regression_noise": lik.payload() if isinstance(lik, RegressionNoiseLikelihood) else None,
            "transform": None if self.transform is None else self.transform.values(),
            "dense_noise": lik.payload() if isinstance(lik, DenseNoiseGaussianLikelihood) else None,
        }

    @classmethod
    def from_payload(cls, payload: dict[str, Any], structure: PHSStructure, *,
                     learn_additional_noise: bool = True, **kwargs: Any) -> "ExactPHSModel":
        """A skeleton model on the data of :meth:`training_payload` (load its ``state_dict`` next);
        the fixed noise is restored exactly (the constructor would clamp it), the prior mean of H from its
        spec. ``kwargs`` go to the constructor (e.g. ``hamiltonian_mean`` for a mean without a spec, or the
        ``likelihood`` of a model trained with one). With a saved units transform, ``structure`` is the user's
        (data-unit) structure and is wrapped in the saved standardisation."""
        x, dx, u, fixed = (payload.get(k) for k in ("train_x", "train_dx", "train_u", "fixed_noise"))
        n = structure.n
        if not isinstance(x, Tensor) or not isinstance(dx, Tensor) or x.dim() != 2 or x.shape[1] != n or dx.shape != x.shape:
            shapes = [tuple(v.shape) if isinstance(v, Tensor) else v for v in (x, dx)]
            raise ValueError(f"the payload's train_x / train_dx must be two (N, {n}) tensors; got {shapes}")
        noise = None if fixed is None else fixed.reshape(-1, n)
        kwargs.setdefault("hamiltonian_mean", payload.get("hamiltonian_mean"))
        if payload.get("regression_noise") is not None:
            kwargs.setdefault("likelihood", RegressionNoiseLikelihood.from_payload(payload["regression_noise"]))
        if payload.get("dense_noise") is not None:
            kwargs.setdefault("likelihood", DenseNoiseGaussianLikelihood.from_payload(payload["dense_noise"]))
        units = payload.get("transform")
        if units is not None and not isinstance(structure, StandardisedStructure):
            structure = StandardisedStructure(structure, Standardisation(units["mu"], units["D"], units["T"], units["c"]))
        model = cls(x, dx, structure, u, noise=noise, learn_additional_noise=learn_additional_noise, initialize=False,
                    **kwargs)
        if fixed is not None:
            model.likelihood.noise_covar.noise = fixed.to(model.train_x)
        return model

    @property
    def train_y(self) -> Tensor:
        r"""Training targets :math:`\dot x - G u`, ``(N, n)``."""
        return self.train_targets.view(-1, self.n)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        with exact_computations():
            return super().__call__(*args, **kwargs)

    def set_train_data(self, inputs: Any = None, targets: Any = None, strict: bool = True) -> None:
        self._cache = None
        super().set_train_data(inputs, targets, strict)

    def initialize_from_data(self) -> None:
        """Data-scaled initial hyperparameters (see :mod:`phs_torch.models.initialization`)."""
        initialize_from_data(self.covar_module, self.likelihood, self.train_x, self.train_y)

    def training_covariance(self) -> Tensor:
        r""":math:`K_y = K_{phs}(X, X) + \Sigma` ``(N n, N n)`` at the training states, dense and differentiable
        in the hyperparameters (what the marginal likelihood factorises): the kernel matrix with the likelihood's
        noise operator added to it in place (:func:`add_noise`)."""
        x = self.train_x
        with exact_computations():
            K = self.covar_module(x).to_dense()
            K = add_noise(K, self.likelihood._shaped_noise_covar(torch.Size([K.shape[-1]])))
        if not bool(torch.isfinite(K.sum())):  # (one reduction: NaN or inf anywhere makes the sum non-finite)
            raise FloatingPointError(
                "the training covariance K_y has NaN/inf entries: check the hyperparameters (kernel outputscale, "
                "lengthscales, noise) and the scale of train_x / train_dx"
            )
        return K

    # ------------------------------------------------------------------ posterior cache
    def posterior_cache(self) -> tuple[Tensor, Tensor]:
        r"""``(L, alpha)``: the Cholesky factor of :math:`K_y` ``(N n, N n)`` and
        :math:`\alpha = K_y^{-1} y` ``(N n,)``; computed once per eval session (detached)."""
        if self._cache is None:
            with torch.no_grad():
                L = psd_safe_cholesky(self.training_covariance())
                alpha = torch.cholesky_solve(self.train_targets.unsqueeze(-1), L).squeeze(-1)
            self._cache = (L, alpha)
        return self._cache

    # ------------------------------------------------------------------ PHSPredictive
    @property
    def _reference(self) -> Tensor:
        return self.train_x

    def _pseudo_cross(self, x: Tensor, kind: CrossKind) -> Tensor:
        kernel = self.covar_module
        if kind == "hamiltonian":
            return kernel.hamiltonian_cross_covariance(x, self.train_x)  # (M, N n)
        if kind == "gradient":
            return kernel.gradient_cross_covariance(x, self.train_x)  # (M n, N n)
        return kernel.forward(x, self.train_x)  # (M n, N n)

    def _pseudo_weights(self) -> Tensor:
        return self.posterior_cache()[1]

    def _explained_factors(self, cross: Tensor) -> list[tuple[float, Tensor]]:
        L, _ = self.posterior_cache()
        return [(1.0, torch.linalg.solve_triangular(L, cross.transpose(-1, -2), upper=False))]

    # ------------------------------------------------------------------ dynamics
