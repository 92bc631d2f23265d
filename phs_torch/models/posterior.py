r"""Predictions shared by the GP-PHS models.

Both the exact and the sparse variational posterior are linear in a set of P *pseudo-observations*
(the derivative data f(X) for the exact model, the inducing values H(Z) for the variational one).
For any linear functional q of H (H itself, its gradient, the vector field f = A grad H):

.. math::
    \mathbb{E}[q(x)] = C_q(x)\, w, \qquad
    \mathrm{Cov}[q(x)] = k_q(x, x) - C_q(x)\, Q\, C_q(x)^\top ,

with :math:`C_q(x)` the prior cross-covariance of q(x) with the pseudo-observations. Exact:
:math:`w = K_y^{-1} y`, :math:`Q = K_y^{-1}`. Variational (whitened, :math:`K_{uu} = L L^\top`,
:math:`q(v) = N(m, S)`): :math:`w = L^{-\top} m`, :math:`Q = L^{-\top}(I - S) L^{-1}`. A model
supplies :math:`C_q`, w and Q as a signed sum of factors :math:`Q = \sum_i s_i F_i^\top F_i`-style
products (:meth:`_explained_factors`); this mixin does the rest. With a prior mean m of H
(:mod:`phs_torch.models.mean`) the pseudo-observations are of H - m, and the means of H, its gradient,
f and y add m, :math:`\nabla m`, :math:`A \nabla m` and :math:`G^\top \nabla m`.

A model that holds a units transform (``model.transform``, a
:class:`~phs_torch.structure.Standardisation`: the model's GP lives in standardised states, time and
energy) answers every public prediction in the data's units: states go in and come out in data units, H
is scaled by c, gradients, derivatives and outputs by the congruence of the transform's module doc, and
rollouts run in the data's time. The ``_model_*`` methods are the same quantities in the model's own units
(what the fits, the samplers and the noise models work in).
"""

from __future__ import annotations

import functools
import gc
import weakref
from collections.abc import Callable
from typing import Any, Literal

import torch
from gpytorch.distributions import MultivariateNormal
from torch import Tensor, nn

from ..dynamics import InputSignal, PHSVectorField, model_time_options, model_time_signal, rollout
from ..kernels import PHSKernel
from ..structure import PHSStructure, Standardisation, StandardisedStructure
from ..validation import as_tensor, check_finite, check_states
from .mean import HamiltonianMean, mean_drift

__all__ = ["PHSPredictive", "PREDICTION_CHUNK", "claim_structure"]

#: rows of test points processed at once (bounds memory to chunk x P doubles)
PREDICTION_CHUNK = 2048

CrossKind = Literal["hamiltonian", "gradient", "derivative"]

# which model owns which structure: a structure's learnable entries are the parameters of one model
_OWNERS: weakref.WeakKeyDictionary[PHSStructure, weakref.ref[nn.Module]] = weakref.WeakKeyDictionary()


def claim_structure(structure: PHSStructure, model: nn.Module) -> None:
    """Make ``model`` the owner of ``structure``; refuse a structure another live model already uses
    (fitting one would silently change the other)."""
    owner = _OWNERS.get(structure)
    if owner is not None and owner() is not None and owner() is not model:
        gc.collect()  # an unreachable model in a reference cycle still answers its weak reference until collected
    if owner is not None and owner() is not None and owner() is not model:
        raise ValueError(
            "`structure` already belongs to another model: its learnable J/R/G entries are that model's "
            "parameters, so fitting one model would change the other. Build a new PHSStructure (or pass "
            "copy.deepcopy(structure))"
        )
    _OWNERS[structure] = weakref.ref(model)


def _differentiable_in_x(method: Callable[..., Any]) -> Callable[..., Any]:
    """Predictions are differentiable in the test states x, never in the hyperparameters (the cached
    weights are detached): record a graph only when x requires grad."""

    @functools.wraps(method)
    def wrapper(self: Any, x: Any, *args: Any, **kwargs: Any) -> Any:
        wants_grad = torch.is_grad_enabled() and isinstance(x, Tensor) and x.requires_grad
        with torch.set_grad_enabled(wants_grad):
            return method(self, x, *args, **kwargs)

    return wrapper


def _mean_and_variance(out: Tensor | tuple[Tensor, Tensor], scale: Callable[[Tensor], Tensor]) -> Tensor | tuple[Tensor, Tensor]:
    """A prediction in the model's units (a mean, or a mean and its variance) through the linear map ``scale`` to
    the data's: the variance through it twice."""
    if isinstance(out, tuple):
        return scale(out[0]), scale(scale(out[1]))
    return scale(out)


class _MeanDrift(nn.Module):
    """x (..., n) -> posterior mean of (J - R) grad H at x (data units; ``model_units``: the model's)."""

    def __init__(self, model: "PHSPredictive", model_units: bool = False) -> None:
        super().__init__()
        self.model = model
        self.model_units = model_units

    def forward(self, x: Tensor) -> Tensor:
        return self.model._model_drift(x) if self.model_units else self.model.drift(x)


class PHSPredictive:
    """Mixin: H, grad H, f, y predictions, mean vector field and rollouts from a pseudo-observation posterior.

    A model provides ``covar_module`` (:class:`PHSKernel`), ``_reference`` (a tensor fixing dtype
    and device), ``_pseudo_cross``, ``_pseudo_weights`` and ``_explained_factors``.
    """

    covar_module: PHSKernel
    training: bool
    _cache: Any  # the model's cached posterior factors; dropped on train() and on device/dtype moves
    hamiltonian_mean: HamiltonianMean | None  # the prior mean of H (a submodule), or None
    transform: Standardisation | None  # the units transform (a submodule), or None: the model speaks the data's units

    # ------------------------------------------------------------ to be provided by the model
    @property
    def _reference(self) -> Tensor:
        raise NotImplementedError

    def _pseudo_cross(self, x: Tensor, kind: CrossKind) -> Tensor:
        """Prior cross-covariance ``(rows, P)`` of H(x) (rows M), grad H(x) or f(x) (rows M n, point-major)."""
        raise NotImplementedError

    def _pseudo_weights(self) -> Tensor:
        """w ``(P,)``."""
        raise NotImplementedError

    def _explained_factors(self, cross: Tensor) -> list[tuple[float, Tensor]]:
        """Factors ``(s_i, V_i)`` with :math:`C Q C^\\top = \\sum_i s_i V_i^\\top V_i`, each V_i ``(P', rows)``."""
        raise NotImplementedError

    # ------------------------------------------------------------ shared
    def forward(self, x: Tensor) -> MultivariateNormal:
        """Zero-mean GP prior of the derivative data at ``x (N, n)``: covariance ``(N n, N n)``."""
        covar = self.covar_module(x)
        return MultivariateNormal(torch.zeros(covar.shape[:-1], dtype=x.dtype, device=x.device), covar)

    def train(self, mode: bool = True) -> Any:
        self._cache = None
        return super().train(mode)  # type: ignore[misc]

    def _apply(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        self._cache = None
        return super()._apply(fn, *args, **kwargs)  # type: ignore[misc]

    @property
    def structure(self) -> PHSStructure:
        return self.covar_module.structure

    @property
    def n(self) -> int:
        return self.structure.n

    @property
    def data_structure(self) -> PHSStructure:
        """The structure in the data's units: the user's own (``structure`` is the model's, standardised when the
        model holds a units transform)."""
        structure = self.structure
        return structure.original if isinstance(structure, StandardisedStructure) else structure

    def mean_drift(self, x: Tensor) -> Tensor:
        r""":math:`A(x) \nabla m(x)` of the prior mean m for states ``(..., n)`` (zeros without one)."""
        return mean_drift(self.structure, self.hamiltonian_mean, x)

    def regression_targets(self, x: Tensor, dx: Tensor, u: Tensor | None) -> Tensor:
        r"""What the GP regresses: :math:`\dot x - G(x) u - A(x) \nabla m(x)`, ``(..., n)``; differentiable in
        learnable G, J/R and the mean's parameters. Every training loop forms its targets here."""
        targets = self.structure.drift_targets(x, dx, u)
        return targets if self.hamiltonian_mean is None else targets - self.mean_drift(x)

    def _check_eval(self) -> None:
        if self.training:
            raise RuntimeError("call `model.eval()` before predicting (the model is in training mode)")

    def _test_points(self, x: Any, name: str = "x") -> Tensor:
        ref = self._reference
        return check_states(x, name, self.n, dtype=ref.dtype, device=ref.device)

    def _explained_diag(self, cross: Tensor) -> Tensor:
        return sum(s * V.pow(2).sum(-2) for s, V in self._explained_factors(cross))  # type: ignore[return-value]

    def _explained_blocks(self, cross: Tensor) -> Tensor:
        """Per-point ``(M, n, n)`` blocks of C Q C^T for point-major rows."""
        n = self.n
        out = 0
        for s, V in self._explained_factors(cross):
            V = V.reshape(V.shape[0], -1, n)
            out = out + s * torch.einsum("kmi,kmj->mij", V, V)
        return out  # type: ignore[return-value]

    def _marginals(self, x: Tensor, kind: CrossKind, prior_diag: Callable[[Tensor], Tensor] | None) -> tuple[Tensor, Tensor | None]:
        """Posterior means (flat) of H or f at ``x (M, n)``, chunked, and their marginal variances when
        ``prior_diag`` (the prior variances at a chunk) is given."""
        w = self._pseudo_weights()
        means, variances = [], []
        for xc in torch.split(x, PREDICTION_CHUNK):
            cross = self._pseudo_cross(xc, kind)
            means.append(cross @ w)
            if prior_diag is not None:
                variances.append((prior_diag(xc) - self._explained_diag(cross)).clamp_min(0))
        return torch.cat(means), (torch.cat(variances) if prior_diag is not None else None)

    @_differentiable_in_x
    def predict_hamiltonian(self, x: Any, return_var: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        r"""Posterior mean of H at ``x (M, n)``: ``(M,)``, and its variance ``(M,)`` with ``return_var``.

        Differentiable in ``x`` (not in the hyperparameters). H is known up to a constant.
        """
        self._check_eval()
        x = self._test_points(x)
        tf = self.transform
        if tf is None:
            return self._model_hamiltonian(x, return_var)
        return _mean_and_variance(self._model_hamiltonian(tf.states(x), return_var), tf.data_energy)

    def _model_hamiltonian(self, x: Tensor, return_var: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        kernel = self.covar_module
        prior = (lambda xc: kernel.hamiltonian_covariance(xc, xc, diag=True)) if return_var else None
        mean, var = self._marginals(x, "hamiltonian", prior)
        if self.hamiltonian_mean is not None:
            mean = mean + self.hamiltonian_mean(x)
        return (mean, var) if return_var else mean

    @_differentiable_in_x
    def predict_gradient(self, x: Any) -> Tensor:
        r"""Posterior mean of :math:`\nabla H` at ``x (M, n)``: ``(M, n)``."""
        self._check_eval()
        x = self._test_points(x)
        tf = self.transform
        return self._model_gradient(x) if tf is None else tf.data_gradient(self._model_gradient(tf.states(x)))

    def _model_gradient(self, x: Tensor) -> Tensor:
        w = self._pseudo_weights()
        out = [self._pseudo_cross(xc, "gradient") @ w for xc in torch.split(x, PREDICTION_CHUNK)]
        grad = torch.cat(out).view(-1, self.n)
        return grad if self.hamiltonian_mean is None else grad + self.hamiltonian_mean.gradient(x)

    @_differentiable_in_x
    def drift(self, x: Tensor) -> Tensor:
        r"""Posterior mean of :math:`(J - R)\nabla H` for states of any batch shape ``(..., n)``."""
        tf = self.transform
        return self._model_drift(x) if tf is None else tf.data_derivatives(self._model_drift(tf.states(x)))

    @_differentiable_in_x
    def _model_drift(self, x: Tensor) -> Tensor:
        """:meth:`drift` in the model's units."""
        flat = x.reshape(-1, self.n)
        out = (self._pseudo_cross(flat, "derivative") @ self._pseudo_weights()).view(x.shape)
        return out if self.hamiltonian_mean is None else out + self.mean_drift(x)

    @_differentiable_in_x
    def predict_derivative(self, x: Any, u: Any = None, return_var: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        r"""Posterior mean of the state derivative :math:`f(x) + G(x) u` at ``x (M, n)``: ``(M, n)``.

        ``u``: inputs ``(M, m)`` or ``(m,)`` (broadcast), None for none. With ``return_var`` also the
        marginal posterior variance of :math:`f(x)` ``(M, n)`` (latent, without observation noise).
        """
        self._check_eval()
        x = self._test_points(x)
        if u is not None:
            u = check_finite(as_tensor(u, "u", dtype=x.dtype, device=x.device), "u")
            if u.dim() > 1 and tuple(u.shape[:-1]) not in ((x.shape[0],), (1,)):
                raise ValueError(f"`u` must have shape (m,) or (M, m) with M = {x.shape[0]} like `x`; got shape {tuple(u.shape)}")
        tf = self.transform
        if tf is None:
            return self._model_derivative(x, u, return_var)
        return _mean_and_variance(self._model_derivative(tf.states(x), u, return_var), tf.data_derivatives)

    def _model_derivative(self, x: Tensor, u: Tensor | None, return_var: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        kernel = self.covar_module
        prior = (lambda xc: kernel.forward(xc, xc, diag=True)) if return_var else None
        flat_mean, flat_var = self._marginals(x, "derivative", prior)
        mean = flat_mean.view(-1, self.n)
        if self.hamiltonian_mean is not None:
            mean = mean + self.mean_drift(x)
        if u is not None:
            mean = mean + self.structure.input_term(x, u)
        return (mean, flat_var.view(-1, self.n)) if return_var else mean

    @_differentiable_in_x
    def predict_output(self, x: Any, return_var: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        r"""Posterior of the port output :math:`y = G(x)^\top \nabla H(x)` at ``x (M, n)``: mean
        ``(M, m)`` and, with ``return_var``, marginal variances ``(M, m)``."""
        self._check_eval()
        x = self._test_points(x)
        tf = self.transform
        if tf is None:
            return self._model_output(x, return_var)
        return _mean_and_variance(self._model_output(tf.states(x), return_var), tf.data_outputs)

    def _model_output(self, x: Tensor, return_var: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        G = self.structure.input_matrix(x)  # (M, n, m)
        w = self._pseudo_weights()
        means, variances = [], []
        for xc, Gc in zip(torch.split(x, PREDICTION_CHUNK), torch.split(G, PREDICTION_CHUNK)):
            cross = self._pseudo_cross(xc, "gradient")  # (M n, P)
            grad = (cross @ w).view(-1, self.n)
            if self.hamiltonian_mean is not None:
                grad = grad + self.hamiltonian_mean.gradient(xc)
            means.append((Gc.transpose(-1, -2) @ grad.unsqueeze(-1)).squeeze(-1))
            if return_var:
                cov = self.covar_module.gradient_covariance(xc, xc, diag=True) - self._explained_blocks(cross)
                variances.append(torch.einsum("mia,mij,mja->ma", Gc, cov, Gc).clamp_min(0))
        mean = torch.cat(means)
        return (mean, torch.cat(variances)) if return_var else mean

    def relative_energy(self, x: Any) -> Tensor:
        r"""Posterior-mean H at ``x (..., n)`` on the scale of the model's reference states' energies: ``(...)``, 0 at
        the lowest and 1 at the highest energy of the training states (the exact model; the inducing points of the
        variational one), :math:`(\bar H(x) - \min_b \bar H(x_b)) / (\max_b \bar H(x_b) - \min_b \bar H(x_b))`.

        Above 1 the state lies at an energy no training state reached, where H is extrapolated by the GP prior
        (on the generalisation suite, ``experiments/generalisation.py``, the tests inside the training region stay
        near or below 1 and most of those outside it rise well above)."""
        self._check_eval()
        ref = self._reference
        x = check_finite(as_tensor(x, "x", dtype=ref.dtype, device=ref.device), "x")
        if x.dim() == 0 or x.shape[-1] != self.n:
            raise ValueError(f"`x` must have shape (..., {self.n}); got shape {tuple(x.shape)}")
        with torch.no_grad():
            H_ref = self._model_hamiltonian(ref.detach())
            lo, hi = float(H_ref.min()), float(H_ref.max())
            H = self._model_hamiltonian(self._to_model_units(x.reshape(-1, self.n)))
        return ((H - lo) / max(hi - lo, 1e-300)).reshape(x.shape[:-1])

    def training_distance(self, x: Any) -> Tensor:
        r"""The distance of ``x (..., n)`` to the nearest of the model's reference states (the exact model's
        training states; the variational one's inducing points), in standard deviations of those states per
        component: :math:`\min_b \| S^{-1} (x - x_b) \|_2` with S the diagonal of their stds: ``(...)``.

        It catches a state that leaves the region the data cover in any direction (above, below or beside the
        training energies), which :meth:`relative_energy` alone does not."""
        self._check_eval()
        ref = self._reference.detach()
        x = check_finite(as_tensor(x, "x", dtype=ref.dtype, device=ref.device), "x")
        if x.dim() == 0 or x.shape[-1] != self.n:
            raise ValueError(f"`x` must have shape (..., {self.n}); got shape {tuple(x.shape)}")
        scale = ref.std(0) if ref.shape[0] > 1 else torch.ones_like(ref[0])
        scale = torch.where(scale > 0, scale, torch.ones_like(scale))
        z, zr = self._to_model_units(x.reshape(-1, self.n)) / scale, ref / scale
        rows = max(1, PREDICTION_CHUNK * PREDICTION_CHUNK // max(1, zr.shape[0]))
        out = torch.cat([torch.cdist(zc, zr).amin(-1) for zc in torch.split(z, rows)])
        return out.reshape(x.shape[:-1])

    def _to_model_units(self, x: Tensor) -> Tensor:
        return x if self.transform is None else self.transform.states(x)

    def vector_field(self, u: InputSignal = None) -> PHSVectorField:
        """The posterior-mean vector field ``forward(t, x)`` (torchdiffeq form) with input ``u(t)``, in the data's
        states and time."""
        self._check_eval()
        return PHSVectorField(_MeanDrift(self), self.data_structure, u)

    def rollout(self, x0: Any, t: Any, u: InputSignal = None, *, field_hook: Callable[[nn.Module], nn.Module] | None = None,
                **odeint_kwargs: Any) -> Tensor:
        """Trajectories of the posterior-mean model from ``x0 (B, n)`` (or ``(n,)``) on ``t (T,)``:
        ``(T, B, n)`` (or ``(T, n)``). ``odeint_kwargs``: ``method``, ``rtol``, ``atol``, ``options``.

        With a units transform the integration runs in the model's standardised states and time (so that the
        solver's tolerances mean the same in any units) and the trajectories are returned in the data's.
        ``field_hook``: wraps the integrated vector field (e.g. a progress report; it sees the model's time)."""
        self._check_eval()
        ref = self._reference
        x0 = as_tensor(x0, "x0", dtype=ref.dtype, device=ref.device)
        tf = self.transform
        hook = field_hook if field_hook is not None else (lambda field: field)
        with torch.no_grad():
            if tf is None:
                return rollout(hook(self.vector_field(u)), x0, t, n=self.n, **odeint_kwargs)
            if x0.dim() == 0 or x0.shape[-1] != self.n:
                raise ValueError(f"`x0` must have shape (..., {self.n}); got shape {tuple(x0.shape)}")
            t = as_tensor(t, "t", dtype=ref.dtype, device=ref.device)
            field = PHSVectorField(_MeanDrift(self, model_units=True), self.structure,
                                   model_time_signal(u, self.structure.m, tf.T))
            if "options" in odeint_kwargs:
                odeint_kwargs = {**odeint_kwargs, "options": model_time_options(odeint_kwargs["options"], tf.T)}
            out = tf.data_states(rollout(hook(field), tf.states(x0), tf.time(t), n=self.n, **odeint_kwargs))
            out[0] = x0  # the initial state as given (not through the units' round trip)
            return out
