r"""Port-Hamiltonian structure: interconnection J, dissipation R and input matrix G.

A port-Hamiltonian system with state :math:`x \in \mathbb{R}^n` and input :math:`u \in \mathbb{R}^m`

.. math::
    \dot x = (J(x) - R(x)) \nabla H(x) + G(x) u, \qquad y = G(x)^\top \nabla H(x)

needs :math:`J = -J^\top` and :math:`R = R^\top \succeq 0`. The modules here guarantee both *by
construction* (J from an upper triangle, R as a non-negative diagonal or as a factor product
:math:`L L^\top`), so that every learned model dissipates energy and never creates it. Entries may be
fixed or learned (by the marginal likelihood, as kernel hyperparameters of the PHS kernel).

J and R may also be any ``nn.Module`` mapping states ``(..., n)`` to matrices ``(..., n, n)``
(state-dependent structure); :class:`PHSStructure` checks such modules on probe states.
"""

from __future__ import annotations

import operator

from collections.abc import Callable, Sequence
from typing import Any

import gpytorch
import torch
from gpytorch.constraints import Interval, Positive
from torch import Tensor, nn

from ._validation import DEFAULT_DTYPE, as_tensor, check_finite, check_psd, check_skew_symmetric

__all__ = [
    "SkewSymmetricMatrix",
    "DiagonalDissipation",
    "FactorDissipation",
    "ConstantMatrix",
    "InputMatrix",
    "PHSStructure",
]

MaskLike = bool | Sequence[bool] | Tensor


def _check_dimension(n: Any) -> int:
    try:
        dim = operator.index(n)  # ints and integer scalars such as numpy.int64; not floats or tensors of floats
    except TypeError:
        dim = None
    if isinstance(n, bool) or dim is None or dim < 1:
        raise ValueError(f"`n` must be a positive int (the state dimension); got {n!r}")
    return int(dim)


def _mask(learnable: MaskLike, size: int, name: str) -> Tensor:
    mask = torch.as_tensor(learnable, dtype=torch.bool)
    if mask.dim() == 0:
        mask = mask.expand(size).clone()
    if mask.shape != (size,):
        raise ValueError(f"`{name}` must be a bool or {size} bools; got shape {tuple(mask.shape)}")
    return mask


class _MaskedEntries(gpytorch.Module):
    """A vector whose entries are partly fixed (buffer) and partly learned (constrained parameter)."""

    def __init__(self, values: Tensor, learnable: Tensor, constraint: Interval | None) -> None:
        super().__init__()
        self.register_buffer("fixed_values", values.clone())
        self.register_buffer("learnable_mask", learnable.clone())
        k = int(learnable.sum())
        self.register_parameter("raw_learned", nn.Parameter(torch.zeros(k, dtype=values.dtype)))
        if constraint is not None:
            self.register_constraint("raw_learned", constraint)
        if k:
            self.learned = values[learnable]

    @property
    def learned(self) -> Tensor:
        if hasattr(self, "raw_learned_constraint"):
            return self.raw_learned_constraint.transform(self.raw_learned)
        return self.raw_learned

    @learned.setter
    def learned(self, value: Any) -> None:
        value = torch.as_tensor(value, dtype=self.raw_learned.dtype, device=self.raw_learned.device)
        value = value.expand_as(self.raw_learned)
        if hasattr(self, "raw_learned_constraint"):
            constraint = self.raw_learned_constraint
            lower = float(constraint.lower_bound)
            if bool((value <= lower).any()):
                value = value.clamp_min(lower + 1e-12)
            value = constraint.inverse_transform(value)
        with torch.no_grad():
            self.raw_learned.copy_(value)

    def values(self) -> Tensor:
        out = self.fixed_values.clone()
        if self.raw_learned.numel():
            out = out.masked_scatter(self.learnable_mask, self.learned.to(out.dtype))
        return out


class SkewSymmetricMatrix(gpytorch.Module):
    r"""Constant skew-symmetric interconnection :math:`J = U - U^\top`, U strictly upper triangular.

    Args:
        n: state dimension.
        values: the strict upper triangle, row-major (``n(n-1)/2`` numbers), or a full skew ``(n, n)``
            matrix. Default: zeros.
        learnable: which upper-triangle entries are learned (a bool for all, or one per entry).

    ``forward(x=None)`` returns ``(n, n)``.

    Example:
        >>> J = SkewSymmetricMatrix(2, values=[1.0])     # [[0, 1], [-1, 0]]
    """

    def __init__(self, n: int, values: Any = None, learnable: MaskLike = False, dtype: torch.dtype = DEFAULT_DTYPE):
        super().__init__()
        self.n = _check_dimension(n)
        num = n * (n - 1) // 2
        if values is None:
            upper = torch.zeros(num, dtype=dtype)
        else:
            v = as_tensor(values, "J values", dtype=dtype)
            if v.shape == (n, n):
                check_skew_symmetric(v, "J")
                upper = v[tuple(torch.triu_indices(n, n, offset=1))]
            elif v.numel() == num and v.dim() <= 1:
                upper = check_finite(v.reshape(num), "J values")
            else:
                raise ValueError(
                    f"`values` of J must be a skew (n, n) = ({n}, {n}) matrix or the {num} strict upper-triangle "
                    f"entries; got shape {tuple(v.shape)}"
                )
        self.register_buffer("_rows", torch.triu_indices(n, n, offset=1)[0])
        self.register_buffer("_cols", torch.triu_indices(n, n, offset=1)[1])
        self.entries = _MaskedEntries(upper, _mask(learnable, num, "learnable"), None)

    def forward(self, x: Tensor | None = None) -> Tensor:
        upper = self.entries.values()
        U = upper.new_zeros(self.n, self.n).index_put((self._rows, self._cols), upper)
        return U - U.T


class DiagonalDissipation(gpytorch.Module):
    r"""Constant diagonal dissipation :math:`R = \mathrm{diag}(r)`, :math:`r \ge 0`.

    Learned entries go through a ``Positive`` (softplus) constraint, so R stays PSD during training.

    Args:
        n: state dimension.
        values: the diagonal ``(n,)``, all >= 0 (default zeros: no dissipation).
        learnable: which diagonal entries are learned.

    Example:
        >>> R = DiagonalDissipation(2, values=[0.0, 1.0], learnable=[False, True])   # diag(0, r)
    """

    def __init__(
        self,
        n: int,
        values: Any = None,
        learnable: MaskLike = False,
        constraint: Interval | None = None,
        dtype: torch.dtype = DEFAULT_DTYPE,
    ):
        super().__init__()
        self.n = _check_dimension(n)
        diag = torch.zeros(n, dtype=dtype) if values is None else as_tensor(values, "R values", dtype=dtype)
        if diag.shape != (n,):
            raise ValueError(f"`values` of a diagonal R must have shape ({n},); got {tuple(diag.shape)}")
        check_finite(diag, "R values")
        if bool((diag < 0).any()):
            raise ValueError(f"R must be positive semi-definite: its diagonal `values` must be >= 0; got {diag.tolist()}")
        mask = _mask(learnable, n, "learnable")
        self.entries = _MaskedEntries(diag, mask, constraint if constraint is not None else Positive())

    def forward(self, x: Tensor | None = None) -> Tensor:
        return torch.diag(self.entries.values())


class FactorDissipation(gpytorch.Module):
    r"""Constant full dissipation :math:`R = L L^\top`, L lower triangular and learned (PSD by construction).

    Args:
        n: state dimension.
        value: initial R ``(n, n)`` (symmetric PSD; factored by a jittered Cholesky) or None for
            ``0.1 I``.
    """

    def __init__(self, n: int, value: Any = None, dtype: torch.dtype = DEFAULT_DTYPE):
        super().__init__()
        self.n = _check_dimension(n)
        R0 = 0.1 * torch.eye(n, dtype=dtype) if value is None else as_tensor(value, "R", dtype=dtype)
        if R0.shape != (n, n):
            raise ValueError(f"`value` of R must have shape ({n}, {n}); got {tuple(R0.shape)}")
        check_psd(R0, "R")
        L = torch.linalg.cholesky(R0 + 1e-10 * torch.eye(n, dtype=dtype))
        self.register_buffer("_rows", torch.tril_indices(n, n)[0])
        self.register_buffer("_cols", torch.tril_indices(n, n)[1])
        self.factor_entries = nn.Parameter(L[self._rows, self._cols].clone())

    def factor(self) -> Tensor:
        return self.factor_entries.new_zeros(self.n, self.n).index_put((self._rows, self._cols), self.factor_entries)

    def forward(self, x: Tensor | None = None) -> Tensor:
        L = self.factor()
        return L @ L.T


class ConstantMatrix(gpytorch.Module):
    """A fixed matrix (a known J, R or G), stored as a buffer so it follows ``.to()``."""

    def __init__(self, value: Any, name: str = "matrix", dtype: torch.dtype = DEFAULT_DTYPE):
        super().__init__()
        v = check_finite(as_tensor(value, name, dtype=dtype), name)
        if v.dim() != 2:
            raise ValueError(f"`{name}` must be a 2-D matrix; got shape {tuple(v.shape)}")
        self.register_buffer("value", v.clone())

    def forward(self, x: Tensor | None = None) -> Tensor:
        return self.value


class InputMatrix(nn.Module):
    """Known input matrix G: a constant ``(n, m)`` matrix or a callable ``x (..., n) -> (..., n, m)``.

    A callable returning ``(..., n)`` (one input, m = 1) is accepted and given a trailing axis.
    """

    def __init__(self, G: Any, n: int, dtype: torch.dtype = DEFAULT_DTYPE):
        super().__init__()
        self.n = _check_dimension(n)
        self.fn: Callable[[Tensor], Tensor] | None = None
        if callable(G) and not isinstance(G, Tensor):
            self.fn = G
            probe = torch.zeros(1, n, dtype=dtype)
            out = self._call_fn(probe)
            self.m = out.shape[-1]
            self.register_buffer("value", None)
        else:
            v = check_finite(as_tensor(G, "G", dtype=dtype), "G")
            if v.dim() == 1:
                v = v.unsqueeze(-1)
            if v.dim() != 2 or v.shape[0] != n:
                raise ValueError(f"`G` must have shape (n, m) = ({n}, m); got shape {tuple(v.shape)}")
            self.register_buffer("value", v.clone())
            self.m = v.shape[1]

    def _call_fn(self, x: Tensor) -> Tensor:
        assert self.fn is not None
        out = self.fn(x)
        if not isinstance(out, Tensor):
            out = torch.as_tensor(out, dtype=x.dtype, device=x.device)
        if out.shape == x.shape:  # (..., n): a single input
            out = out.unsqueeze(-1)
        if out.shape[:-1] != x.shape:
            raise ValueError(
                f"`G(x)` must map states (..., {self.n}) to (..., {self.n}, m); for x of shape {tuple(x.shape)} "
                f"it returned shape {tuple(out.shape)}"
            )
        return out

    @property
    def is_constant(self) -> bool:
        return self.fn is None

    def forward(self, x: Tensor) -> Tensor:
        """``x (..., n) -> G(x) (..., n, m)``."""
        if self.fn is None:
            return self.value.to(x.dtype).expand(*x.shape[:-1], self.n, self.m)
        return self._call_fn(x)


def _as_module(value: Any, name: str, n: int, dtype: torch.dtype) -> nn.Module:
    if isinstance(value, nn.Module):
        return value
    if value is None:
        return ConstantMatrix(torch.zeros(n, n, dtype=dtype), name, dtype)
    v = as_tensor(value, name, dtype=dtype)
    if v.shape != (n, n):
        raise ValueError(f"`{name}` must have shape ({n}, {n}); got shape {tuple(v.shape)}")
    (check_skew_symmetric if name == "J" else check_psd)(v, name)
    return ConstantMatrix(v, name, dtype)


class PHSStructure(gpytorch.Module):
    r"""The known and learnable structure :math:`(J, R, G)` of a port-Hamiltonian system.

    Args:
        n: state dimension.
        J: skew ``(n, n)`` tensor, or a module (``SkewSymmetricMatrix`` or a state-dependent
            ``nn.Module`` mapping ``(..., n) -> (..., n, n)``). Default zeros.
        R: PSD ``(n, n)`` tensor or a module (``DiagonalDissipation``, ``FactorDissipation``,
            state-dependent). Default zeros.
        G: ``(n, m)`` matrix or a callable ``x (..., n) -> (..., n, m)``; None means no input.
        constant: whether J and R do not depend on the state. Inferred: True when both are the
            constant modules of this file or tensors; a custom module is treated as state-dependent.
        probe: states ``(P, n)`` on which state-dependent J/R are checked (skew / PSD, shapes).

    ``interconnection(x)`` returns :math:`A = J - R`: ``(n, n)`` when constant, else ``(..., n, n)``.
    """

    _CONSTANT_TYPES = (SkewSymmetricMatrix, DiagonalDissipation, FactorDissipation, ConstantMatrix)

    def __init__(
        self,
        n: int,
        J: Any = None,
        R: Any = None,
        G: Any = None,
        constant: bool | None = None,
        probe: Tensor | None = None,
        dtype: torch.dtype = DEFAULT_DTYPE,
    ):
        super().__init__()
        self.n = _check_dimension(n)
        self.J = _as_module(J, "J", n, dtype)
        self.R = _as_module(R, "R", n, dtype)
        self.G = None if G is None else InputMatrix(G, n, dtype)
        if constant is None:
            constant = isinstance(self.J, self._CONSTANT_TYPES) and isinstance(self.R, self._CONSTANT_TYPES)
        self.is_constant = bool(constant)
        self.check(probe if probe is not None else torch.randn(16, n, dtype=dtype, generator=torch.Generator().manual_seed(0)))

    @property
    def m(self) -> int:
        """Input dimension (0 without input)."""
        return 0 if self.G is None else self.G.m

    def _matrix(self, module: nn.Module, x: Tensor | None) -> Tensor:
        if isinstance(module, self._CONSTANT_TYPES):
            out = module(None)
            return out if self.is_constant or x is None else out.expand(*x.shape[:-1], self.n, self.n)
        return module(x)

    def skew(self, x: Tensor | None = None) -> Tensor:
        """J: ``(n, n)`` when constant, else ``(..., n, n)`` for x ``(..., n)``."""
        return self._matrix(self.J, x)

    def dissipation(self, x: Tensor | None = None) -> Tensor:
        """R: ``(n, n)`` when constant, else ``(..., n, n)`` for x ``(..., n)``."""
        return self._matrix(self.R, x)

    def interconnection(self, x: Tensor | None = None) -> Tensor:
        """A = J - R: ``(n, n)`` when constant, else ``(..., n, n)`` for x ``(..., n)``."""
        if not self.is_constant and x is None:
            raise ValueError("this structure is state-dependent: `interconnection` needs the states x (..., n)")
        return self.skew(x) - self.dissipation(x)

    def input_matrix(self, x: Tensor) -> Tensor:
        """G(x): ``(..., n, m)``; raises when the system has no input."""
        if self.G is None:
            raise ValueError("this structure has no input matrix G (it was built with G=None)")
        return self.G(x)

    def input_term(self, x: Tensor, u: Tensor | None) -> Tensor:
        """G(x) u for x ``(..., n)`` and u ``(..., m)`` (broadcast); zeros when u is None. An input
        given to a structure without G is refused (it would otherwise be ignored)."""
        if u is None:
            return torch.zeros_like(x)
        if self.G is None:
            raise ValueError("an input `u` was given but the structure has no input matrix G (it was built with G=None)")
        u = torch.as_tensor(u, dtype=x.dtype, device=x.device)
        if u.dim() == 0:
            u = u.reshape(1)
        if u.shape[-1] != self.m:
            raise ValueError(f"input `u` must have {self.m} entries in its last axis (m); got shape {tuple(u.shape)}")
        return (self.G(x) @ u.unsqueeze(-1)).squeeze(-1)

    def check(self, x: Tensor) -> None:
        """Check shapes, skew-symmetry of J and PSD-ness of R (on probe states ``x (P, n)`` if state-dependent)."""
        n = self.n
        want = (n, n) if self.is_constant else (*x.shape[:-1], n, n)
        for name, mat, check in (("J", self.skew(x), check_skew_symmetric), ("R", self.dissipation(x), check_psd)):
            if tuple(mat.shape) != want:
                raise ValueError(f"`{name}` must give shape {want}; got {tuple(mat.shape)}")
            check(mat.detach(), name, atol=1e-8)
        if self.G is not None:
            self.G(x)

    def extra_repr(self) -> str:
        return f"n={self.n}, m={self.m}, constant={self.is_constant}"
