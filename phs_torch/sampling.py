r"""Posterior sample paths of the Hamiltonian (pathwise conditioning, Wilson et al., 2020/2021).

Each sample is a deterministic, differentiable function :math:`H_s`, drawn from the exact GP-PHS
posterior by Matheron's rule. With derivative data :math:`y = A \nabla H(X) + \varepsilon`,
:math:`K_y = K_{phs}(X, X) + \Sigma` and an SE kernel :math:`k = s_f^2 \exp(-\tfrac12 |x - x'|^2_{\Lambda^{-1}})`:

.. math::
    \text{prior:}\quad & \omega_j \sim \mathcal N(0, \Lambda^{-1}),\;
        \phi(x) = \sqrt{2/F}\,[\cos(\Omega x), \sin(\Omega x)],\; H^0_s(x) = s_f\, \phi(x)^\top w_s,\;
        w_s \sim \mathcal N(0, I_F) \\
    \text{update:}\quad & v_s = K_y^{-1}\big(y - A \nabla H^0_s(X) - \varepsilon_s\big),\;
        \varepsilon_s \sim \mathcal N(0, \Sigma) \\
    \text{sample:}\quad & H_s(x) = H^0_s(x) + \sum_b k(x, x_b)\, r_b^\top A(x_b)^\top v_{s,b}
        = H^0_s(x) + k_{Hf}(x, X)\, v_s, \qquad r_b = \Lambda^{-1}(x - x_b).

F features are F/2 frequencies with a cos and a sin each, so that
:math:`\mathbb E[s_f^2 \phi(x)^\top \phi(x')] = k(x, x')` (Rahimi & Recht, 2007). Random frequencies
estimate the kernel with an error :math:`O(s_f^2 / \sqrt F)`, larger still for the derivative kernel
(the data) since it weights :math:`\omega \omega^\top`. In low dimension the frequencies can instead be
the nodes of a Gauss-Hermite product rule for :math:`\mathcal N(0, \Lambda^{-1})` with weights
:math:`\rho_j` (``frequencies="quadrature"``, :math:`\phi_j = \sqrt{\rho_j}[\cos, \sin]`): with q nodes per
axis the kernel and its derivatives are exact to ~1e-6 for :math:`|x_i - x'_i| \lesssim 0.2\, q\, l_i`
(q = 32 for F = 2048 in 2-D: 6.5 lengthscales) and wrong (aliased) beyond. Since
:math:`f_s = A \nabla H_s + G u` is a port-Hamiltonian vector field for every s, each sample obeys the
power balance :math:`\dot H_s = -\nabla H_s^\top R \nabla H_s + y^\top u` exactly.

For the sparse variational model (inducing values u = H(Z), :math:`q(u) = N(L m, L S L^\top)`,
:math:`K_{uu} = L L^\top`) the update is a value-type one:
:math:`H_s(x) = H^0_s(x) + k(x, Z)\, c_s`, :math:`c_s = K_{uu}^{-1}(u_s - H^0_s(Z))`, :math:`u_s \sim q(u)`.

Optionally the learnable J/R entries are sampled too, one value per path, from a Laplace approximation
of the marginal likelihood (:func:`laplace_structure`); each path is then conditioned with its own
:math:`K_y(\theta_s)`.

Gradients are closed form (:math:`\nabla \cos(\omega^\top x) = -\sin(\omega^\top x)\,\omega`, and for the
update term :math:`\nabla_x \sum_b k_b\, e_b = \sum_b k_b\, \tilde c_b - \Lambda^{-1} \sum_b k_b e_b (x - x_b)`
with :math:`\tilde c_b = \Lambda^{-1} A(x_b)^\top v_b`, :math:`e_b = (x - x_b)^\top \tilde c_b`), or by autograd.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import copy
import math

import numpy as np
import torch
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor, nn

from ._validation import check_int
from .kernels.phs_kernel import _to_point_major
from .rollout import InputSignal, as_input_signal
from .settings import exact_computations
from .structure import PHSStructure

if TYPE_CHECKING:
    from .models.exact import ExactPHSModel
    from .models.variational import VariationalPHSModel

__all__ = [
    "DEFAULT_NUM_FEATURES",
    "StructurePosterior",
    "HamiltonianSamples",
    "SampleVectorField",
    "laplace_structure",
    "sample_hamiltonians",
]

DEFAULT_NUM_FEATURES = 2048
#: bound on the elements of the (S, M, N) kernel blocks built at once when evaluating samples (2^21 doubles =
#: 16 MB: larger chunks were slower and, through the allocator's retention, grew the peak RSS to GBs)
_CHUNK_ELEMENTS = 2**21

GradientMethod = Literal["closed_form", "autograd"]


# ---------------------------------------------------------------------------------------- helpers
def _generator(seed: int | None) -> torch.Generator | None:
    if seed is None:
        return None
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise TypeError(f"`seed` must be an int or None; got {type(seed).__name__}")
    return torch.Generator().manual_seed(seed)


def _randn(shape: tuple[int, ...], gen: torch.Generator | None, like: Tensor) -> Tensor:
    """Standard normals drawn on the CPU (the same numbers on every device), moved to ``like``."""
    return torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype=like.dtype, device=like.device)


def _chunks(M: int, per_row: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(1, per_row)) if M else 1


def _chunked(fn: Any, x: Tensor, rows: int, dim: int) -> Tensor:
    """``fn`` over chunks of ``rows`` along ``dim`` of ``x``, written into one preallocated result (a list
    of small results between large temporaries fragments the allocator: GBs of retained RSS)."""
    M = x.shape[dim]
    if M <= rows:
        return fn(x)
    first = fn(x.narrow(dim, 0, rows))
    shape = list(first.shape)
    shape[dim] = M
    out = first.new_empty(shape)
    out.narrow(dim, 0, rows).copy_(first)
    for start in range(rows, M, rows):
        size = min(rows, M - start)
        out.narrow(dim, start, size).copy_(fn(x.narrow(dim, start, size)))
    return out


def _check_positive_int(value: Any, name: str, even: bool = False) -> int:
    check_int(value, name)
    if even and value % 2:
        raise ValueError(f"`{name}` must be even (F/2 frequencies with a cos and a sin feature each); got {value}")
    return value


def _frequencies(
    kind: str, F: int, n: int, inv_lam: Tensor, gen: torch.Generator | None
) -> tuple[Tensor, Tensor]:
    r"""Frequencies ``(F', n)`` for :math:`\mathcal N(0, \Lambda^{-1})` and their weights ``(F',)`` (sum 1).

    ``"random"``: F' = F/2 draws, weights 2/F. ``"quadrature"``: the Gauss-Hermite product rule with the
    largest q such that :math:`q^n \le F/2` nodes per axis (F' = q^n).
    """
    half = F // 2
    if kind == "random":
        omega = _randn((half, n), gen, inv_lam)
        weights = torch.full((half,), 1.0 / half, dtype=inv_lam.dtype, device=inv_lam.device)
    elif kind == "quadrature":
        q = int(math.floor(half ** (1.0 / n) + 1e-9))
        if q < 2:
            raise ValueError(f"`num_features` = {F} is too small for a quadrature rule in {n} dimensions (needs >= {2 * 2**n})")
        nodes, w = np.polynomial.hermite_e.hermegauss(q)  # probabilists' Hermite: weight exp(-x^2 / 2)
        grids = np.meshgrid(*([nodes] * n), indexing="ij")
        wgrid = np.prod(np.meshgrid(*([w / w.sum()] * n), indexing="ij"), axis=0)
        omega = torch.as_tensor(np.stack([g.ravel() for g in grids], -1)).to(inv_lam)
        weights = torch.as_tensor(wgrid.ravel()).to(inv_lam)
    else:
        raise ValueError(f"`frequencies` must be 'random' or 'quadrature'; got {kind!r}")
    return omega * inv_lam.sqrt(), weights


def _se_hyperparameters(model: "ExactPHSModel") -> tuple[Tensor, Tensor]:
    """(outputscale sf^2 (), inverse squared lengthscales (n,)) of the model's SE base kernel."""
    kernel = model.covar_module
    if len(kernel.batch_shape):
        raise ValueError(f"sampling needs a non-batched kernel; got batch_shape {tuple(kernel.batch_shape)}")
    se = kernel._se_hyperparameters()
    if se is None:
        raise ValueError(
            "random-Fourier-feature sample paths need an SE base kernel (RBFKernel or ScaleKernel(RBFKernel)); got "
            f"{type(kernel.base_kernel).__name__}"
        )
    scale, inv_lam = se
    return scale.detach().reshape(()), inv_lam.detach().reshape(-1)


def _noise_covariance(model: "ExactPHSModel") -> Tensor:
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
    z = _randn((S, noise.shape[-1]), gen, noise)
    diag = noise.diagonal()
    if bool((noise - torch.diag_embed(diag)).abs().max() == 0):
        return z * diag.clamp_min(0).sqrt()
    return z @ psd_safe_cholesky(noise).T


# ---------------------------------------------------------------------------------------- J/R Laplace
@dataclass
class StructurePosterior:
    r"""Gaussian (Laplace) approximation of the posterior of the learnable raw J/R parameters.

    :math:`\theta \sim \mathcal N(\hat\theta, (-\nabla^2_\theta \log p(y \mid \theta))^{-1})` with the
    other hyperparameters at their fitted values (flat prior on the raw, unconstrained entries, so a
    softplus-constrained damping stays positive in every sample).

    Attributes:
        names: the structure's parameter names, in the order of ``mean``.
        shapes: their shapes.
        mean: ``(k,)`` the fitted raw values.
        covariance: ``(k, k)`` the inverse Hessian of the negative log marginal likelihood.
    """

    names: list[str]
    shapes: list[torch.Size]
    mean: Tensor
    covariance: Tensor

    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """``(num_samples, k)`` raw parameter draws."""
        L = torch.linalg.cholesky(self.covariance)
        z = _randn((num_samples, self.mean.numel()), generator, self.mean)
        return self.mean + z @ L.T

    def interconnections(self, structure: PHSStructure, theta: Tensor) -> tuple[Tensor, Tensor]:
        """``(J_s, R_s)``, each ``(S, n, n)``, of the constant ``structure`` at raw values ``theta (S, k)``."""
        params = dict(structure.named_parameters())
        saved = {name: params[name].detach().clone() for name in self.names}
        Js, Rs = [], []
        try:
            with torch.no_grad():
                for row in theta:
                    offset = 0
                    for name, shape in zip(self.names, self.shapes):
                        size = shape.numel()
                        params[name].copy_(row[offset : offset + size].reshape(shape))
                        offset += size
                    Js.append(structure.skew().clone())
                    Rs.append(structure.dissipation().clone())
        finally:
            with torch.no_grad():
                for name, value in saved.items():
                    params[name].copy_(value)
        return torch.stack(Js), torch.stack(Rs)


def laplace_structure(model: "ExactPHSModel") -> StructurePosterior:
    r"""Laplace approximation of the learnable J/R entries at the fitted marginal-likelihood optimum.

    The Hessian of :math:`-\log p(y \mid X, \theta)` (total, not per observation) with respect to the
    raw J/R parameters is taken by autograd (double backward through the Cholesky factorisation).

    Raises:
        ValueError: the structure has no learnable entries, is state-dependent, or the Hessian is not
            positive definite (the model is not at a maximum: fit it first).
    """
    from .training import exact_mll_loss

    structure = model.structure
    if not structure.is_constant:
        raise ValueError("`laplace_structure` supports constant J/R structures only")
    named = [(name, p) for name, p in structure.named_parameters() if p.requires_grad and p.numel()]
    if not named:
        raise ValueError("the structure has no learnable J/R entries: nothing to put a Laplace approximation on")
    params = [p for _, p in named]
    was_training = model.training
    model.train()
    try:
        with torch.enable_grad():
            loss = exact_mll_loss(model) * model.train_targets.numel()
            grads = torch.autograd.grad(loss, params, create_graph=True)
            g = torch.cat([gr.reshape(-1) for gr in grads])
            rows = [
                torch.cat([h.reshape(-1) for h in torch.autograd.grad(g[i], params, retain_graph=True)])
                for i in range(g.numel())
            ]
    finally:
        model.train(was_training)
    hess = torch.stack(rows).detach()
    hess = 0.5 * (hess + hess.T)
    eig = torch.linalg.eigvalsh(hess)
    if bool((eig <= 0).any()):
        raise ValueError(
            "the Hessian of the negative marginal likelihood w.r.t. the J/R entries is not positive definite "
            f"(eigenvalues {eig.tolist()}): the model is not at an interior maximum of the marginal likelihood. Fit it "
            "first; an entry driven to its bound (e.g. a damping at 0, raw value -> -inf) has a flat likelihood"
        )
    mean = torch.cat([p.detach().reshape(-1) for p in params])
    return StructurePosterior(
        names=[name for name, _ in named],
        shapes=[p.shape for p in params],
        mean=mean,
        covariance=torch.linalg.inv(hess),
    )


# ---------------------------------------------------------------------------------------- sample paths
class HamiltonianSamples(nn.Module):
    r"""S posterior sample paths :math:`H_s` of the Hamiltonian (see the module docstring).

    Everything is stored in buffers, so ``.to(device / dtype)`` moves the samples. Build them with
    :func:`sample_hamiltonians`.

    Shapes:
        * ``samples(x)``: shared states ``x (..., n)`` -> ``(S, ...)``.
        * ``samples.evaluate(x)``: per-sample states ``x (S, ..., n)`` -> ``(S, ...)`` (sample s at
          ``x[s]``; what a rollout needs).
        * ``samples.gradient(x)``: per-sample states ``(S, ..., n)`` -> :math:`\nabla H_s` ``(S, ..., n)``.

    Buffers:
        frequencies ``(F/2, n)``; frequency_weights ``(F/2,)`` (:math:`\rho_j`, sum 1; 2/F for random
        frequencies); prior_weights ``(S, F)`` (:math:`s_f \sqrt{\rho_j}\, w_{s,j}`, cos part a then sin
        part b); prior_amplitudes / prior_phases ``(S, F/2)`` (the same paths as
        :math:`\sum_j \text{amp}_j \cos(\omega_j^\top x - \text{phase}_j)`, cheaper per sample);
        train_x ``(N, n)``; inv_lengthscale_sq ``(n,)``; outputscale ``()``;
        update_weights ``(S, N, n)`` (:math:`\Lambda^{-1} A(x_b)^\top v_{s,b}`); update_offsets
        ``(S, N)`` (:math:`x_b^\top` update_weights); skew / dissipation ``(S, n, n)`` (J_s, R_s;
        None for a state-dependent structure, whose J(x), R(x) come from ``structure``).
    """

    def __init__(
        self,
        frequencies: Tensor,
        frequency_weights: Tensor,
        prior_weights: Tensor,
        train_x: Tensor,
        inv_lengthscale_sq: Tensor,
        outputscale: Tensor,
        update_weights: Tensor,
        structure: PHSStructure,
        skew: Tensor | None,
        dissipation: Tensor | None,
        inducing_points: Tensor | None = None,
        inducing_weights: Tensor | None = None,
    ) -> None:
        super().__init__()
        self.register_buffer("frequencies", frequencies)
        self.register_buffer("frequency_weights", frequency_weights)
        self.register_buffer("prior_weights", prior_weights)
        self.register_buffer("train_x", train_x)
        self.register_buffer("inv_lengthscale_sq", inv_lengthscale_sq)
        self.register_buffer("outputscale", outputscale)
        self.register_buffer("update_weights", update_weights)
        self.register_buffer("update_offsets", (update_weights * train_x).sum(-1))
        # per-sample form of the prior for paired evaluation: a cos z + b sin z = amplitude cos(z - phase)
        half = frequencies.shape[0]
        a, b = prior_weights[:, :half], prior_weights[:, half:]
        self.register_buffer("prior_amplitudes", torch.hypot(a, b))
        self.register_buffer("prior_phases", torch.atan2(b, a))
        # scaled training inputs X Lambda^{-1/2} and their squared norms, for k(x, X)
        scaled = train_x * inv_lengthscale_sq.sqrt()
        self.register_buffer("_scaled_train_x", scaled)
        self.register_buffer("_scaled_train_sq", scaled.pow(2).sum(-1))
        # everything k(x, X) is contracted with, for the update term and its gradient (one batched
        # matmul per evaluation, no (S, M, N) temporaries besides k): with c_b = update_weights,
        # d_b = x_b . c_b: columns [c_b (n) | d_b (1) | x_b c_b^T (n n) | d_b x_b (n)]
        S, N, n = update_weights.shape
        offsets = self.update_offsets.unsqueeze(-1)
        outer = (train_x.unsqueeze(-1) * update_weights.unsqueeze(-2)).reshape(S, N, n * n)
        self.register_buffer("_update_table", torch.cat([update_weights, offsets, outer, offsets * train_x], -1))
        self.register_buffer("skew", skew)
        self.register_buffer("dissipation", dissipation)
        self.structure = structure
        # value-type update sum_m k(x, z_m) c_{s,m} (sparse variational posterior): table [c | c z^T]
        if (inducing_points is None) != (inducing_weights is None):
            raise ValueError("give both `inducing_points` and `inducing_weights`, or neither")
        if inducing_points is None:
            inducing_points = train_x.new_zeros(0, train_x.shape[-1])
            inducing_weights = train_x.new_zeros(prior_weights.shape[0], 0)
        self.register_buffer("inducing_points", inducing_points)
        self.register_buffer("inducing_weights", inducing_weights)
        scaled_z = inducing_points * inv_lengthscale_sq.sqrt()
        self.register_buffer("_scaled_inducing", scaled_z)
        self.register_buffer("_scaled_inducing_sq", scaled_z.pow(2).sum(-1))
        c = inducing_weights.unsqueeze(-1)
        self.register_buffer("_inducing_table", torch.cat([c, c * inducing_points], -1))  # (S, M, 1 + n)

    # ------------------------------------------------------------------ sizes
    @property
    def num_samples(self) -> int:
        return self.prior_weights.shape[0]

    @property
    def num_features(self) -> int:
        return self.prior_weights.shape[1]

    @property
    def n(self) -> int:
        return self.train_x.shape[-1]

    def extra_repr(self) -> str:
        return f"num_samples={self.num_samples}, num_features={self.num_features}, n={self.n}, num_train={self.train_x.shape[0]}"

    def _check(self, x: Tensor, paired: bool) -> None:
        if not isinstance(x, Tensor):
            raise TypeError(f"`x` must be a tensor; got {type(x).__name__}")
        if x.dim() < (2 if paired else 1) or x.shape[-1] != self.n:
            want = f"(S, ..., {self.n})" if paired else f"(..., {self.n})"
            raise ValueError(f"`x` must have shape {want}; got shape {tuple(x.shape)}")
        if paired and x.shape[0] != self.num_samples:
            raise ValueError(f"`x` must have the {self.num_samples} samples in its first axis; got shape {tuple(x.shape)}")

    # ------------------------------------------------------------------ kernel pieces
    def _kernel(self, x: Tensor, inducing: bool = False) -> Tensor:
        """k(x, X) (or k(x, Z) with ``inducing``) for x ``(..., M, n)``: ``(..., M, N)`` (scaled-coordinate
        expansion, matmul only; in place when no gradient is recorded)."""
        points, sq = (self._scaled_inducing, self._scaled_inducing_sq) if inducing else (self._scaled_train_x, self._scaled_train_sq)
        xs = x * self.inv_lengthscale_sq.sqrt()
        d2 = xs.pow(2).sum(-1, keepdim=True) + sq - 2.0 * (xs @ points.T)
        if torch.is_grad_enabled() and x.requires_grad:
            return self.outputscale * torch.exp(-0.5 * d2.clamp_min(0))
        return d2.clamp_min_(0).mul_(-0.5).exp_().mul_(self.outputscale)

    # ------------------------------------------------------------------ shared states
    def features(self, x: Tensor) -> Tensor:
        r"""Fourier features :math:`\phi(x) = [\sqrt{\rho}\cos(\Omega x), \sqrt{\rho}\sin(\Omega x)]` for
        ``x (..., n)``: ``(..., F)`` (:math:`\rho = 2/F` for random frequencies). The prior covariance they
        represent is :math:`s_f^2 \phi(x)^\top \phi(x')`."""
        self._check(x, paired=False)
        z = x @ self.frequencies.T
        root = self.frequency_weights.sqrt()
        return torch.cat([z.cos() * root, z.sin() * root], -1)

    def prior(self, x: Tensor) -> Tensor:
        """The prior paths :math:`H^0_s` alone at shared states ``x (..., n)``: ``(S, ...)``."""
        self._check(x, paired=False)
        flat = x.reshape(-1, self.n)

        def chunk(xc: Tensor) -> Tensor:
            z = xc @ self.frequencies.T
            return torch.cat([z.cos(), z.sin()], -1) @ self.prior_weights.T  # (M, S)

        out = _chunked(chunk, flat, _chunks(flat.shape[0], self.num_samples + self.num_features), 0)
        return out.T.reshape(self.num_samples, *x.shape[:-1])

    def forward(self, x: Tensor) -> Tensor:
        """All S samples at shared states ``x (..., n)``: ``(S, ...)``."""
        self._check(x, paired=False)
        flat = x.reshape(-1, self.n)
        S, N = self.num_samples, self.train_x.shape[0]

        def chunk(xc: Tensor) -> Tensor:
            z = xc @ self.frequencies.T  # (M, F/2)
            prior = torch.cat([z.cos(), z.sin()], -1) @ self.prior_weights.T  # (M, S)
            K = self._kernel(xc)  # (M, N)
            KC = (K @ self.update_weights.permute(1, 0, 2).reshape(N, S * self.n)).view(-1, S, self.n)  # (M, S, n)
            values = self._kernel(xc, inducing=True) @ self.inducing_weights.T  # (M, S)
            return prior + (xc.unsqueeze(-2) * KC).sum(-1) - K @ self.update_offsets.T + values  # (M, S)

        per_row = N + self.inducing_points.shape[0] + S * (self.n + 1) + self.num_features
        out = _chunked(chunk, flat, _chunks(flat.shape[0], per_row), 0)
        return out.T.reshape(S, *x.shape[:-1])

    # ------------------------------------------------------------------ per-sample states
    def _paired_terms(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """For x ``(S, M, n)``: the prior phases z_s = Omega x - phase_s ``(S, M, F/2)``, the update term
        u = sum_b k_b (x - x_b)^T c_b (+ sum_m k(x, z_m) c_m) ``(S, M)``, and k contracted with c_b
        ``(S, M, n)`` and with the gradient columns of ``_update_table`` (and ``_inducing_table``)."""
        n = self.n
        z = x @ self.frequencies.T - self.prior_phases.unsqueeze(-2)
        KT = self._kernel(x) @ self._update_table  # (S, M, 2n + 1 + n^2)
        Kc, Kd = KT[..., :n], KT[..., n]
        u = (x * Kc).sum(-1) - Kd
        rest = KT[..., n + 1 :]
        if self.inducing_points.shape[0]:
            # value-type update V = sum_m k_m c_m, gradient -Lambda^{-1} (x V - W), W = sum_m k_m c_m z_m: with
            # u = U + V the gradient below is right once W is subtracted from the "sum_b k_b d_b x_b" column
            KI = self._kernel(x, inducing=True) @ self._inducing_table  # (S, M, 1 + n): [V | W]
            u = u + KI[..., 0]
            rest = torch.cat([rest[..., : n * n], rest[..., n * n :] - KI[..., 1:]], -1)
        return z, u, Kc, rest

    def _chunk_rows(self, M: int) -> int:
        return _chunks(M, self.num_samples * (self.train_x.shape[0] + self.inducing_points.shape[0] + self.frequencies.shape[0]))

    def evaluate(self, x: Tensor) -> Tensor:
        """Sample s at its own states ``x[s]``: ``x (S, ..., n)`` -> ``(S, ...)`` (differentiable in x)."""
        self._check(x, paired=True)
        S = self.num_samples
        flat = x.reshape(S, -1, self.n)
        amplitudes = self.prior_amplitudes.unsqueeze(-1)  # (S, F/2, 1)

        def chunk(xc: Tensor) -> Tensor:
            z, u, _, _ = self._paired_terms(xc)
            return (z.cos() @ amplitudes).squeeze(-1) + u

        return _chunked(chunk, flat, self._chunk_rows(flat.shape[1]), 1).reshape(x.shape[:-1])

    def gradient(self, x: Tensor, method: GradientMethod = "closed_form") -> Tensor:
        r""":math:`\nabla H_s(x_s)` for per-sample states ``x (S, ..., n)``: ``(S, ..., n)``.

        ``method="closed_form"`` (default, fast) or ``"autograd"`` (through :meth:`evaluate`; inside a
        ``no_grad`` context too). The closed form is differentiable in x as well.
        """
        if method == "autograd":
            with torch.enable_grad():
                xg = x.detach().requires_grad_(True)
                (g,) = torch.autograd.grad(self.evaluate(xg).sum(), xg)
            return g
        if method != "closed_form":
            raise ValueError(f"`method` must be 'closed_form' or 'autograd'; got {method!r}")
        self._check(x, paired=True)
        S, n = self.num_samples, self.n
        flat = x.reshape(S, -1, n)
        amplitudes = self.prior_amplitudes.unsqueeze(-2)  # (S, 1, F/2)

        def chunk(xc: Tensor) -> Tensor:
            z, u, Kc, rest = self._paired_terms(xc)
            prior = -(z.sin() * amplitudes) @ self.frequencies  # grad of amplitude cos(Omega x - phase)
            # sum_b k_b e_b (x - x_b) = x u - (sum_b k_b x_b c_b^T) x + sum_b k_b d_b x_b
            Mx = (rest[..., : n * n].unflatten(-1, (n, n)) @ xc.unsqueeze(-1)).squeeze(-1)
            return prior + Kc - self.inv_lengthscale_sq * (xc * u.unsqueeze(-1) - Mx + rest[..., n * n :])

        return _chunked(chunk, flat, self._chunk_rows(flat.shape[1]), 1).reshape(x.shape)

    # ------------------------------------------------------------------ structure per sample
    def _matrices(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """J and R for per-sample states ``x (S, ..., n)``, broadcastable to ``(S, ..., n, n)``."""
        if self.skew is not None:
            shape = (self.num_samples,) + (1,) * (x.dim() - 2) + (self.n, self.n)
            return self.skew.reshape(shape), self.dissipation.reshape(shape)
        return self.structure.skew(x), self.structure.dissipation(x)

    def interconnection(self, x: Tensor) -> Tensor:
        """A_s = J_s - R_s at per-sample states ``x (S, ..., n)``: broadcastable to ``(S, ..., n, n)``."""
        J, R = self._matrices(x)
        return J - R

    def drift(self, x: Tensor, method: GradientMethod = "closed_form") -> Tensor:
        r""":math:`A_s(x) \nabla H_s(x)` for per-sample states ``x (S, ..., n)``: ``(S, ..., n)``."""
        grad = self.gradient(x, method)
        return (self.interconnection(x) @ grad.unsqueeze(-1)).squeeze(-1)

    def power_balance(self, x: Tensor, u: Tensor | None = None, method: GradientMethod = "closed_form") -> Tensor:
        r"""The right-hand side :math:`-\nabla H_s^\top R_s \nabla H_s + y^\top u` at ``x (S, ..., n)``
        with inputs ``u`` broadcastable to ``(S, ..., m)`` (None: no input): ``(S, ...)``."""
        grad = self.gradient(x, method)
        _, R = self._matrices(x)
        out = -(grad.unsqueeze(-2) @ R @ grad.unsqueeze(-1)).squeeze(-1).squeeze(-1)
        if u is not None and self.structure.G is not None:
            out = out + (grad * self.structure.input_term(x, u)).sum(-1)
        return out

    def vector_field(self, u: InputSignal = None, method: GradientMethod = "closed_form") -> "SampleVectorField":
        """The S sampled vector fields in torchdiffeq's ``forward(t, x)`` form (see :class:`SampleVectorField`)."""
        return SampleVectorField(self, u, method)


class SampleVectorField(nn.Module):
    r"""``forward(t, x)``: :math:`A_s(x) \nabla H_s(x) + G(x) u(t)` for ``x (S, B, n)`` (any ``(S, ..., n)``).

    Args:
        samples: the :class:`HamiltonianSamples`.
        u: input signal ``u(t)`` (a callable of the scalar time tensor, or a constant), None for none.
        method: ``"closed_form"`` (default) or ``"autograd"`` gradients of :math:`H_s`.
    """

    def __init__(self, samples: HamiltonianSamples, u: InputSignal = None, method: GradientMethod = "closed_form") -> None:
        super().__init__()
        if method not in ("closed_form", "autograd"):
            raise ValueError(f"`method` must be 'closed_form' or 'autograd'; got {method!r}")
        self.samples = samples
        self.method: GradientMethod = method
        self.u = as_input_signal(u, samples.structure.m)

    def with_gradient(self, t: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
        r"""``(dx/dt, \nabla H_s)`` at per-sample states ``x (S, ..., n)``, each ``(S, ..., n)``."""
        grad = self.samples.gradient(x, self.method)
        dx = (self.samples.interconnection(x) @ grad.unsqueeze(-1)).squeeze(-1)
        if self.u is not None:
            dx = dx + self.samples.structure.input_term(x, self.u(t))
        return dx, grad

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        return self.with_gradient(t, x)[0]


# ---------------------------------------------------------------------------------------- construction
def sample_hamiltonians(
    model: "ExactPHSModel | VariationalPHSModel",
    num_samples: int,
    *,
    num_features: int = DEFAULT_NUM_FEATURES,
    frequencies: Literal["random", "quadrature"] = "random",
    seed: int | None = None,
    structure_posterior: StructurePosterior | Literal["laplace"] | None = None,
) -> HamiltonianSamples:
    r"""Draw ``num_samples`` posterior sample paths of H from a fitted exact GP-PHS model.

    Args:
        model: an :class:`~phs_torch.models.exact.ExactPHSModel` or a
            :class:`~phs_torch.models.variational.VariationalPHSModel` (paths drawn from q(u)) with an SE
            base kernel (its current hyperparameters are used; the model is put in eval mode).
        num_samples: S.
        num_features: F, the number of Fourier features (even: F/2 frequencies).
        frequencies: ``"random"`` (default: :math:`\omega_j \sim \mathcal N(0, \Lambda^{-1})`, kernel error
            :math:`O(s_f^2/\sqrt F)`) or ``"quadrature"`` (Gauss-Hermite product rule, q nodes per axis with
            :math:`q^n \le F/2`, so the model may use fewer than F features: near-exact kernel within
            ~0.2 q lengthscales per axis, aliased beyond; for low n only).
        seed: makes the draw reproducible (the random numbers are drawn on the CPU, so the same seed
            gives the same samples on any device); None uses torch's global generator.
        structure_posterior: None keeps the fitted J/R (point estimate). ``"laplace"`` (or a
            :class:`StructurePosterior` from :func:`laplace_structure`) draws one J/R per path and
            conditions that path on it.

    Returns:
        :class:`HamiltonianSamples` on the model's device and dtype.

    Example:
        >>> H = sample_hamiltonians(model, 64, seed=0)
        >>> H(torch.zeros(5, 2)).shape            # (64, 5)
        >>> f = H.vector_field()                  # torchdiffeq form, x (64, B, 2) -> (64, B, 2)
    """
    from .models.exact import ExactPHSModel
    from .models.variational import VariationalPHSModel

    if not isinstance(model, (ExactPHSModel, VariationalPHSModel)):
        raise TypeError(f"`model` must be an ExactPHSModel or a VariationalPHSModel; got {type(model).__name__}")
    S = _check_positive_int(num_samples, "num_samples")
    F = _check_positive_int(num_features, "num_features", even=True)
    if frequencies not in ("random", "quadrature"):  # checked before any work (_frequencies runs later)
        raise ValueError(f"`frequencies` must be 'random' or 'quadrature'; got {frequencies!r}")
    gen = _generator(seed)
    if isinstance(model, VariationalPHSModel):
        if structure_posterior is not None:
            raise ValueError("`structure_posterior` is supported for the exact model only")
        return _sample_variational(model, S, F, frequencies, gen)
    model.eval()
    structure = model.structure
    X, y = model.train_x.detach(), model.train_targets.detach()
    N, n = X.shape
    outputscale, inv_lam = _se_hyperparameters(model)

    if isinstance(structure_posterior, str):
        if structure_posterior != "laplace":
            raise ValueError(f"`structure_posterior` must be None, 'laplace' or a StructurePosterior; got {structure_posterior!r}")
        structure_posterior = laplace_structure(model)
    elif structure_posterior is not None and not isinstance(structure_posterior, StructurePosterior):
        raise TypeError(f"`structure_posterior` must be None, 'laplace' or a StructurePosterior; got {type(structure_posterior).__name__}")

    if structure_posterior is not None and not structure.is_constant:
        raise ValueError("`structure_posterior` needs a constant J/R structure (this one is state-dependent)")

    # prior: frequencies Omega for N(0, Lambda^{-1}) with weights rho, path weights sf sqrt(rho) w
    omega, rho = _frequencies(frequencies, F, n, inv_lam, gen)
    F = 2 * rho.numel()
    prior_weights = _randn((S, F), gen, X) * (outputscale.sqrt() * rho.sqrt().repeat(2))
    noise = _noise_covariance(model)
    eps = _noise_draws(noise, S, gen)  # (S, N n)

    # grad H0_s at the training points: one (S, F) @ (F, N n) matmul
    z = X @ omega.T  # (N, F/2)
    dphi = torch.cat([-z.sin().unsqueeze(-1) * omega, z.cos().unsqueeze(-1) * omega], 1)  # (N, F, n)
    grad0 = (prior_weights @ dphi.permute(1, 0, 2).reshape(F, N * n)).view(S, N, n)

    with torch.no_grad(), exact_computations():
        struct_copy, skew, dissipation = _point_structure(structure, S, n)
        if structure_posterior is not None:  # one J/R draw per path
            theta = structure_posterior.sample(S, gen).to(X)
            skew, dissipation = structure_posterior.interconnections(structure, theta)
        if structure.is_constant:
            A_train = (skew - dissipation).unsqueeze(1)  # (S, 1, n, n)
        else:
            A_train = structure.interconnection(X).detach().unsqueeze(0)  # (1, N, n, n)
        resid = y - (A_train @ grad0.unsqueeze(-1)).squeeze(-1).reshape(S, N * n) - eps
        if structure_posterior is None:
            L, _ = model.posterior_cache()
            v = torch.cholesky_solve(resid.T, L).T.reshape(S, N, n)
        else:  # each path has its own K_y = A_s K A_s^T + Sigma
            kernel = model.covar_module
            vs = []
            for s in range(S):
                A = A_train[s, 0]
                K = _to_point_major(kernel._se_constant_blocks(X, X, False, A, A)) + noise
                vs.append(torch.cholesky_solve(resid[s].unsqueeze(-1), psd_safe_cholesky(K)).squeeze(-1))
            v = torch.stack(vs).reshape(S, N, n)
        update = (A_train.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1) * inv_lam  # Lambda^{-1} A^T v: (S, N, n)

    return HamiltonianSamples(
        frequencies=omega,
        frequency_weights=rho,
        prior_weights=prior_weights,
        train_x=X.clone(),
        inv_lengthscale_sq=inv_lam.clone(),
        outputscale=outputscale.clone(),
        update_weights=update,
        structure=struct_copy,
        skew=skew,
        dissipation=dissipation,
    )


def _point_structure(structure: PHSStructure, S: int, n: int) -> tuple[PHSStructure, Tensor | None, Tensor | None]:
    """A frozen copy of the structure and its (J, R) repeated per sample (None when state-dependent)."""
    copied = copy.deepcopy(structure)
    for p in copied.parameters():
        p.requires_grad_(False)
    if not structure.is_constant:
        return copied, None, None
    with torch.no_grad():
        return copied, structure.skew().detach().expand(S, n, n).clone(), structure.dissipation().detach().expand(S, n, n).clone()


def _sample_variational(model: "VariationalPHSModel", S: int, F: int, frequencies: str,
                        gen: torch.Generator | None) -> HamiltonianSamples:
    r"""Paths from q(u) of the sparse model: :math:`H_s = H^0_s + k(\cdot, Z) K_{uu}^{-1}(u_s - H^0_s(Z))`."""
    model.eval()
    Z = model.inducing_points.detach()
    M, n = Z.shape
    outputscale, inv_lam = _se_hyperparameters(model)
    omega, rho = _frequencies(frequencies, F, n, inv_lam, gen)
    F = 2 * rho.numel()
    prior_weights = _randn((S, F), gen, Z) * (outputscale.sqrt() * rho.sqrt().repeat(2))
    with torch.no_grad():
        zz = Z @ omega.T
        prior_at_Z = torch.cat([zz.cos(), zz.sin()], -1) @ prior_weights.T  # (M, S)
        L, w, L_S = model.posterior_cache()  # K_uu = L L^T (with the strategy's jitter); q(v) = N(m, L_S L_S^T)
        v = (L.T @ w.unsqueeze(-1)).squeeze(-1)  # the whitened mean m
        u = (v.unsqueeze(-1) + L_S @ _randn((M, S), gen, Z))  # whitened draws (M, S)
        u = L @ u  # u_s = L v_s ~ q(u)
        c = torch.cholesky_solve(u - prior_at_Z, L).T  # (S, M)
    structure, skew, dissipation = _point_structure(model.structure, S, n)
    return HamiltonianSamples(
        frequencies=omega,
        frequency_weights=rho,
        prior_weights=prior_weights,
        train_x=Z.new_zeros(0, n),
        inv_lengthscale_sq=inv_lam.clone(),
        outputscale=outputscale.clone(),
        update_weights=Z.new_zeros(S, 0, n),
        structure=structure,
        skew=skew,
        dissipation=dissipation,
        inducing_points=Z.clone(),
        inducing_weights=c,
    )
