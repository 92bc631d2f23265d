r"""Posterior sample paths of the Hamiltonian: a prior path plus update paths (pathwise conditioning,
Wilson et al., 2020/2021), composed as botorch's ``sampling.pathwise`` composes them.

Each sample :math:`H_s = m + H^0_s + \sum_i U^{(i)}_s` is a deterministic, differentiable function
(:mod:`~phs_torch.sampling.fourier` for :math:`H^0`, :mod:`~phs_torch.sampling.updates` for U,
:mod:`~phs_torch.sampling.mean` for the prior mean m of H, when the model has one). Since
:math:`f_s = A_s \nabla H_s + G u` is a port-Hamiltonian vector field for every s, each sample obeys
the power balance :math:`\dot H_s = -\nabla H_s^\top R_s \nabla H_s + y^\top u` exactly.

Samples of a model with a units transform (:class:`~phs_torch.structure.Standardisation`) keep it: their values,
gradients, matrices, input terms and vector fields are in the data's units and time (a congruence, so each
sample stays a port-Hamiltonian system with the same power balance), while the paths themselves live in the
model's units.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import torch
from torch import Tensor, nn

from ..dynamics import InputSignal, as_input_signal
from ..structure import PHSStructure, Standardisation
from .fourier import FourierPrior
from .mean import BasisWeightPath, MeanPath
from .updates import UpdatePath

__all__ = ["GradientMethod", "HamiltonianSamples", "SampleVectorField", "SampledPHS"]

GradientMethod = Literal["closed_form", "autograd"]

#: bound on the elements of the (S, M, N) kernel blocks built at once when evaluating samples (2^21 doubles =
#: 16 MB: larger chunks were slower and, through the allocator's retention, grew the peak RSS)
_CHUNK_ELEMENTS = 2**21


def _rows_per_chunk(M: int, per_row: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(1, per_row)) if M else 1


def _chunked(fn: Callable[[Tensor], Tensor], x: Tensor, rows: int, dim: int) -> Tensor:
    """``fn`` over chunks of ``rows`` along ``dim`` of ``x``, written into one preallocated result (a list
    of small results between large temporaries fragments the allocator)."""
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


class SampledPHS(nn.Module):
    r"""S sampled port-Hamiltonian systems on a shared state space, each
    :math:`\dot x = (J_s(x) - R_s(x)) \nabla H_s(x) + G_s(x) u`, :math:`y_s = G_s(x)^\top \nabla H_s(x)`: the
    interface that rollouts and bands (:func:`~phs_torch.bands.sample_rollout`) integrate.

    A subclass provides ``n``, ``m``, ``num_samples``, ``reference`` (a tensor fixing dtype and device),
    ``evaluate``, ``gradient``, ``matrices`` and ``input_matrix`` at per-sample states ``x (S, ..., n)``; the
    interconnection, drift, input term, outputs, power balance and vector field follow from them.
    :class:`HamiltonianSamples` (posterior samples of a GP-PHS) is one; the composite of several
    (:mod:`phs_torch.composition`) is another. ``transform`` is None when the values are in the data's units.
    """

    transform: Standardisation | None  # (set by every subclass: a class-level default would hide a registered module)

    @property
    def n(self) -> int:
        raise NotImplementedError

    @property
    def m(self) -> int:
        """Input dimension (0 without input)."""
        raise NotImplementedError

    @property
    def num_samples(self) -> int:
        raise NotImplementedError

    @property
    def reference(self) -> Tensor:
        """A tensor fixing dtype and device."""
        raise NotImplementedError

    def evaluate(self, x: Tensor) -> Tensor:
        """:math:`H_s` at per-sample states ``x (S, ..., n)``: ``(S, ...)``."""
        raise NotImplementedError

    def gradient(self, x: Tensor, method: GradientMethod = "closed_form") -> Tensor:
        r""":math:`\nabla H_s` at per-sample states ``x (S, ..., n)``: ``(S, ..., n)``."""
        raise NotImplementedError

    def matrices(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(J_s, R_s)`` at per-sample states ``x (S, ..., n)``, broadcastable to ``(S, ..., n, n)``."""
        raise NotImplementedError

    def input_matrix(self, x: Tensor) -> Tensor:
        """:math:`G_s(x)` at per-sample states ``x (S, ..., n)``: ``(S, ..., n, m)`` (m = 0 without input)."""
        raise NotImplementedError

    def input_term(self, x: Tensor, u: Tensor | None) -> Tensor:
        """G(x) u at per-sample states ``x (S, ..., n)`` with ``u`` broadcastable to ``(S, ..., m)`` (zeros for u None)."""
        if u is None:
            return torch.zeros_like(x)
        u = torch.as_tensor(u, dtype=x.dtype, device=x.device)
        if u.shape[-1:] != (self.m,):
            raise ValueError(f"input `u` must have {self.m} entries in its last axis (m); got shape {tuple(u.shape)}")
        return (self.input_matrix(x) @ u.unsqueeze(-1)).squeeze(-1)

    def outputs(self, x: Tensor, method: GradientMethod = "closed_form") -> Tensor:
        r"""The port outputs :math:`y_s = G_s(x)^\top \nabla H_s(x)` at per-sample states ``x (S, ..., n)``: ``(S, ..., m)``."""
        grad = self.gradient(x, method)
        return (self.input_matrix(x).transpose(-1, -2) @ grad.unsqueeze(-1)).squeeze(-1)

    def interconnection(self, x: Tensor) -> Tensor:
        """A_s = J_s - R_s at per-sample states ``x (S, ..., n)``: broadcastable to ``(S, ..., n, n)``."""
        J, R = self.matrices(x)
        return J - R

    def drift(self, x: Tensor, method: GradientMethod = "closed_form") -> Tensor:
        r""":math:`A_s(x) \nabla H_s(x)` for per-sample states ``x (S, ..., n)``: ``(S, ..., n)``."""
        grad = self.gradient(x, method)
        return (self.interconnection(x) @ grad.unsqueeze(-1)).squeeze(-1)

    def power_balance(self, x: Tensor, u: Tensor | None = None, method: GradientMethod = "closed_form") -> Tensor:
        r"""The right-hand side :math:`-\nabla H_s^\top R_s \nabla H_s + y^\top u` at ``x (S, ..., n)``
        with inputs ``u`` broadcastable to ``(S, ..., m)`` (None: no input): ``(S, ...)``."""
        grad = self.gradient(x, method)
        _, R = self.matrices(x)
        out = -(grad.unsqueeze(-2) @ R @ grad.unsqueeze(-1)).squeeze(-1).squeeze(-1)
        if u is not None and self.m:
            out = out + (grad * self.input_term(x, u)).sum(-1)
        return out

    def vector_field(self, u: InputSignal = None, method: GradientMethod = "closed_form") -> "SampleVectorField":
        """The S sampled vector fields in torchdiffeq's ``forward(t, x)`` form (see :class:`SampleVectorField`)."""
        return SampleVectorField(self, u, method)


class HamiltonianSamples(SampledPHS):
    r"""S posterior sample paths :math:`H_s` of the Hamiltonian; build them with
    :func:`~phs_torch.sampling.sample_hamiltonians`. Everything is in buffers: ``.to()`` moves them.

    Args:
        prior: the prior paths.
        updates: the update paths (one per kind of data), and the per-sample weights of a polynomial mean
            (:class:`~phs_torch.sampling.mean.BasisWeightPath`) when it has a weight posterior.
        structure: a frozen copy of the model's structure (G, and J(x), R(x) when state-dependent).
        skew, dissipation: ``(S, n, n)`` J_s and R_s of a constant structure (one per sample, e.g.
            drawn from a Laplace approximation), None for a state-dependent one.
        mean: the mean path (the model's prior mean of H), or None.
        transform: the model's units transform, or None (the paths are then in the data's units already).

    Shapes:
        * ``samples(x)``: shared states ``x (..., n)`` -> ``(S, ...)``.
        * ``samples.evaluate(x)``: per-sample states ``x (S, ..., n)`` -> ``(S, ...)`` (sample s at
          ``x[s]``; what a rollout needs).
        * ``samples.gradient(x)``: per-sample states ``(S, ..., n)`` -> :math:`\nabla H_s` ``(S, ..., n)``.
    """

    def __init__(self, prior: FourierPrior, updates: Sequence[UpdatePath | BasisWeightPath], structure: PHSStructure,
                 skew: Tensor | None, dissipation: Tensor | None, mean: MeanPath | None = None,
                 transform: Standardisation | None = None) -> None:
        super().__init__()
        self.transform = transform
        self.prior_path = prior
        self.updates = nn.ModuleList(updates)
        self.mean_path = mean
        self.structure = structure
        self.register_buffer("skew", skew)
        self.register_buffer("dissipation", dissipation)

    def in_model_units(self) -> "HamiltonianSamples":
        """The same paths without the units transform (values, gradients and fields in the model's units; shares
        this object's buffers)."""
        if self.transform is None:
            return self
        return HamiltonianSamples(self.prior_path, list(self.updates), self.structure, self.skew, self.dissipation,
                                  self.mean_path)

    # ------------------------------------------------------------------ sizes
    @property
    def num_samples(self) -> int:
        return self.prior_path.num_samples

    @property
    def num_features(self) -> int:
        return self.prior_path.num_features

    @property
    def n(self) -> int:
        return self.prior_path.frequencies.shape[-1]

    @property
    def frequencies(self) -> Tensor:
        """The prior's frequencies ``(F/2, n)``."""
        return self.prior_path.frequencies

    def extra_repr(self) -> str:
        points = sum(u.num_points for u in self.updates)
        return f"num_samples={self.num_samples}, num_features={self.num_features}, n={self.n}, update_points={points}"

    def _check(self, x: Tensor, paired: bool) -> None:
        if not isinstance(x, Tensor):
            raise TypeError(f"`x` must be a tensor; got {type(x).__name__}")
        if x.dim() < (2 if paired else 1) or x.shape[-1] != self.n:
            want = f"(S, ..., {self.n})" if paired else f"(..., {self.n})"
            raise ValueError(f"`x` must have shape {want}; got shape {tuple(x.shape)}")
        if paired and x.shape[0] != self.num_samples:
            raise ValueError(f"`x` must have the {self.num_samples} samples in its first axis; got shape {tuple(x.shape)}")

    def _per_row(self) -> int:
        return self.num_samples * (sum(u.num_points for u in self.updates) + self.frequencies.shape[0])

    # ------------------------------------------------------------------ shared states
    def features(self, x: Tensor) -> Tensor:
        r"""Fourier features :math:`\phi(x)` of the prior for ``x (..., n)``: ``(..., F)``."""
        self._check(x, paired=False)
        return self.prior_path.features(x)

    def prior(self, x: Tensor) -> Tensor:
        """The prior paths :math:`H^0_s` alone at shared states ``x (..., n)``: ``(S, ...)``."""
        self._check(x, paired=False)
        flat = x.reshape(-1, self.n)
        out = _chunked(self.prior_path.shared, flat, _rows_per_chunk(flat.shape[0], self.num_samples + self.num_features), 0)
        return out.T.reshape(self.num_samples, *x.shape[:-1])

    def forward(self, x: Tensor) -> Tensor:
        """All S samples at shared states ``x (..., n)``: ``(S, ...)``."""
        self._check(x, paired=False)
        tf = self.transform
        flat = (x if tf is None else tf.states(x)).reshape(-1, self.n)

        def chunk(xc: Tensor) -> Tensor:
            out = self.prior_path.shared(xc)
            for update in self.updates:
                out = out + update.shared(xc)
            return out if self.mean_path is None else out + self.mean_path.shared(xc)  # (M, S)

        per_row = sum(u.num_points for u in self.updates) + self.num_samples * (self.n + 1) + self.num_features
        out = _chunked(chunk, flat, _rows_per_chunk(flat.shape[0], per_row), 0).T.reshape(self.num_samples, *x.shape[:-1])
        return out if tf is None else tf.data_energy(out)

    # ------------------------------------------------------------------ per-sample states
    def evaluate(self, x: Tensor) -> Tensor:
        """Sample s at its own states ``x[s]``: ``x (S, ..., n)`` -> ``(S, ...)`` (differentiable in x)."""
        self._check(x, paired=True)
        tf = self.transform
        flat = (x if tf is None else tf.states(x)).reshape(self.num_samples, -1, self.n)

        def chunk(xc: Tensor) -> Tensor:
            out = self.prior_path.paired_values(xc)
            for update in self.updates:
                out = out + update.paired_values(xc)
            return out if self.mean_path is None else out + self.mean_path.paired_values(xc)

        out = _chunked(chunk, flat, _rows_per_chunk(flat.shape[1], self._per_row()), 1).reshape(x.shape[:-1])
        return out if tf is None else tf.data_energy(out)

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
        tf = self.transform
        flat = (x if tf is None else tf.states(x)).reshape(self.num_samples, -1, self.n)

        def chunk(xc: Tensor) -> Tensor:
            out = self.prior_path.paired_gradients(xc)
            for update in self.updates:
                out = out + update.paired(xc)[1]
            return out if self.mean_path is None else out + self.mean_path.paired_gradients(xc)

        out = _chunked(chunk, flat, _rows_per_chunk(flat.shape[1], self._per_row()), 1).reshape(x.shape)
        return out if tf is None else tf.data_gradient(out)

    # ------------------------------------------------------------------ structure per sample
    @property
    def m(self) -> int:
        return self.structure.m

    @property
    def reference(self) -> Tensor:
        return self.prior_path.frequencies

    def matrices(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """J and R for per-sample states ``x (S, ..., n)``, broadcastable to ``(S, ..., n, n)``."""
        tf = self.transform
        if self.skew is not None:
            shape = (self.num_samples,) + (1,) * (x.dim() - 2) + (self.n, self.n)
            J, R = self.skew.reshape(shape), self.dissipation.reshape(shape)
        else:
            z = x if tf is None else tf.states(x)
            J, R = self.structure.skew(z), self.structure.dissipation(z)
        return (J, R) if tf is None else (tf.data_matrix(J), tf.data_matrix(R))

    def input_matrix(self, x: Tensor) -> Tensor:
        """G(x) at per-sample states ``x (S, ..., n)``: ``(S, ..., n, m)`` (in the data's units)."""
        if self.structure.G is None:
            return x.new_zeros(*x.shape, 0)
        tf = self.transform
        if tf is None:
            return self.structure.input_matrix(x)
        return self.structure.input_matrix(tf.states(x)) / tf.derivative_scale().to(x).unsqueeze(-1)

    def input_term(self, x: Tensor, u: Tensor | None) -> Tensor:
        """G(x) u at per-sample states ``x (S, ..., n)`` (zeros for u None)."""
        tf = self.transform
        if tf is None or u is None:
            return self.structure.input_term(x, u)
        return tf.data_derivatives(self.structure.input_term(tf.states(x), u))


class SampleVectorField(nn.Module):
    r"""``forward(t, x)``: :math:`A_s(x) \nabla H_s(x) + G(x) u(t)` for ``x (S, B, n)`` (any ``(S, ..., n)``).

    Args:
        samples: the :class:`HamiltonianSamples` (any :class:`SampledPHS`).
        u: input signal ``u(t)`` (a callable of the scalar time tensor, or a constant), None for none.
        method: ``"closed_form"`` (default) or ``"autograd"`` gradients of :math:`H_s`.
    """

    def __init__(self, samples: SampledPHS, u: InputSignal = None, method: GradientMethod = "closed_form") -> None:
        super().__init__()
        if method not in ("closed_form", "autograd"):
            raise ValueError(f"`method` must be 'closed_form' or 'autograd'; got {method!r}")
        self.samples = samples
        self.method: GradientMethod = method
        self.u = as_input_signal(u, samples.m)

    @property
    def input_signal(self) -> Callable[[Tensor], Tensor] | None:
        """The input u(t) (None without input): a rollout checks that a recorded one covers its times."""
        return self.u

    def with_gradient(self, t: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
        r"""``(dx/dt, \nabla H_s)`` at per-sample states ``x (S, ..., n)``, each ``(S, ..., n)``."""
        grad = self.samples.gradient(x, self.method)
        dx = (self.samples.interconnection(x) @ grad.unsqueeze(-1)).squeeze(-1)
        if self.u is not None:
            dx = dx + self.samples.input_term(x, self.u(t))
        return dx, grad

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        return self.with_gradient(t, x)[0]
