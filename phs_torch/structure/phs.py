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

from typing import Any

import gpytorch
import torch
from torch import Tensor, nn

from ..validation import DEFAULT_DTYPE, as_tensor, check_psd, check_skew_symmetric
from .entries import check_dimension
from .inputs import InputMatrix
from .matrices import ConstantMatrix, DiagonalDissipation, FactorDissipation, SkewSymmetricMatrix

__all__ = ["PHSStructure"]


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
        G: ``(n, m)`` matrix, a callable ``x (..., n) -> (..., n, m)`` or an
            :class:`~phs_torch.structure.InputMatrix` (e.g. with learnable entries: an unknown input
            gain); None means no input.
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
        self.n = check_dimension(n)
        self.J = _as_module(J, "J", n, dtype)
        self.R = _as_module(R, "R", n, dtype)
        self.G = None if G is None else (G if isinstance(G, InputMatrix) else InputMatrix(G, n, dtype=dtype))
        if self.G is not None and self.G.n != self.n:
            raise ValueError(f"`G`: an InputMatrix of {self.G.n} rows (n = {self.G.n}) for a structure of n = {self.n} "
                             f"states; build it as InputMatrix(G, {self.n}) with an ({self.n}, m) G")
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
        if self.G.is_constant:  # (u G^T: G formed once, not expanded to every state)
            return torch.broadcast_to(u @ self.G.matrix().to(x.dtype).T, torch.broadcast_shapes(x.shape, (*u.shape[:-1], self.n)))
        return (self.G(x) @ u.unsqueeze(-1)).squeeze(-1)

    def drift_targets(self, x: Tensor, dx: Tensor, u: Tensor | None) -> Tensor:
        r"""The part of the state derivative the Hamiltonian explains, :math:`\dot x - G(x) u = (J - R) \nabla H`:
        ``(..., n)`` for states and derivatives ``(..., n)`` and inputs ``(..., m)`` (None: no input).
        The regression targets of every GP-PHS model. A zero-width ``u`` ``(..., 0)`` means no input."""
        if u is not None and u.shape[-1] == 0:
            u = None
        return dx - self.input_term(x, u)

    def check(self, x: Tensor) -> None:
        """Check shapes, skew-symmetry of J and PSD-ness of R (on probe states ``x (P, n)`` if state-dependent)."""
        n = self.n
        want = (n, n) if self.is_constant else (*x.shape[:-1], n, n)
        for name, mat, check in (("J", self.skew(x), check_skew_symmetric), ("R", self.dissipation(x), check_psd)):
            if tuple(mat.shape) != want:
                raise ValueError(f"`{name}` must give shape {want}; got {tuple(mat.shape)}")
            check(mat.detach(), name)
        if self.G is not None:
            self.G(x)

    def extra_repr(self) -> str:
        return f"n={self.n}, m={self.m}, constant={self.is_constant}"
