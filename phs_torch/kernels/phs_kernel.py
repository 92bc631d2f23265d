r"""The GP-PHS kernel: covariance of port-Hamiltonian vector fields under a GP prior on H.

With :math:`H \sim \mathcal{GP}(0, k)` and :math:`f(x) = A(x) \nabla H(x)`, :math:`A = J - R`, the
vector field is a multi-output GP with :math:`n \times n` blocks (Beckers et al., 2022)

.. math::
    k_{phs}(x, x') = A(x)\, \frac{\partial^2 k}{\partial x\, \partial x'^\top}(x, x')\, A(x')^\top .

For the squared exponential :math:`k = s_f^2 \exp(-\tfrac12 (x-x')^\top \Lambda^{-1} (x-x'))`,
with :math:`r = \Lambda^{-1}(x - x')`, the mixed Hessian is :math:`k\,(\Lambda^{-1} - r r^\top)`, so

.. math::
    k_{phs}(x, x') = k\,\big(A(x) \Lambda^{-1} A(x')^\top - (A(x) r)(A(x') r)^\top\big)

(the closed-form fast path: Kronecker products for constant A, :mod:`.state_dependent`'s GEMM
form for a state-dependent A(x), so that its cost stays within a small factor of the constant one).
The Matern-5/2 base kernel has the same form with two radial coefficients
(:mod:`.closed_form`). Any other differentiable base kernel gets its mixed Hessian by autograd. Cross-covariances with H itself (for predicting H and :math:`\nabla H`):

.. math::
    \mathrm{cov}(H(x), f(x')) = \frac{\partial k}{\partial x'}^\top A(x')^\top = k\, r^\top A(x')^\top, \qquad
    \mathrm{cov}(\nabla H(x), f(x')) = \frac{\partial^2 k}{\partial x \partial x'^\top} A(x')^\top .
"""

from __future__ import annotations

from typing import Any

import torch
from gpytorch.kernels import Kernel, MaternKernel, RBFKernel, ScaleKernel
from torch import Tensor

from ..structure import PHSStructure
from .autograd import autograd_terms
from .closed_form import (RadialKind, constant_blocks, constant_matrix, radial_hyperparameters, radial_terms,
                          to_point_major)
from .state_dependent import state_dependent_blocks, state_dependent_matrix

__all__ = ["PHSKernel"]

Blocks = Tensor  # (..., N1, N2, n, n) blocks, or (..., N, n, n) in diag mode

class PHSKernel(Kernel):
    r"""Kernel of the state derivative :math:`f = (J - R) \nabla H` for a GP prior on H.

    Outputs are ordered point-major (row ``b * n + i`` is component i of point b), as
    ``RBFKernelGrad`` orders them; ``num_outputs_per_input`` is n, so ``ExactGP`` slices train/test
    blocks correctly.

    Args:
        structure: the :class:`~phs_torch.structure.PHSStructure` (its learnable J/R entries are
            hyperparameters of this kernel).
        base_kernel: kernel of H. Default ``ScaleKernel(RBFKernel(ard_num_dims=n))``; it and
            ``MaternKernel(nu=2.5)`` (optionally in a ``ScaleKernel``) have a closed form,
            any other twice-differentiable gpytorch kernel uses the autograd Hessian.
        use_closed_form: force (True) or forbid (False) the closed form; default: when available.

    Shapes:
        ``x1 (..., N1, n)``, ``x2 (..., N2, n)`` -> ``(..., N1 n, N2 n)``; ``diag=True`` ->
        ``(..., N n)``.

    Example:
        >>> structure = PHSStructure(2, J=[[0., 1.], [-1., 0.]], R=DiagonalDissipation(2, [0., .1], [False, True]))
        >>> kernel = PHSKernel(structure)
        >>> K = kernel(torch.randn(10, 2)).to_dense()     # (20, 20)
    """

    has_lengthscale = False
    #: state-dependent A with a closed-form base kernel: the GEMM form (True) or the per-pair ``(N1, N2, n, n)``
    #: blocks (False; the earlier path, kept as a reference and for benchmarks). Equal to rounding.
    state_dependent_gemm = True

    def __init__(
        self,
        structure: PHSStructure,
        base_kernel: Kernel | None = None,
        use_closed_form: bool | None = None,
        **kwargs: Any,
    ) -> None:
        if kwargs.get("active_dims") is not None:
            raise ValueError("`active_dims` is not supported by PHSKernel: H depends on the whole state")
        if not isinstance(structure, PHSStructure):
            raise TypeError(f"`structure` must be a PHSStructure; got {type(structure).__name__}")
        n = structure.n
        if base_kernel is None:
            base_kernel = ScaleKernel(RBFKernel(ard_num_dims=n))
            base_kernel.to(dtype=torch.float64)
        if not isinstance(base_kernel, Kernel):
            raise TypeError(f"`base_kernel` must be a gpytorch Kernel; got {type(base_kernel).__name__}")
        super().__init__(batch_shape=base_kernel.batch_shape, **kwargs)
        self.base_kernel = base_kernel
        self.structure = structure
        closed = self.radial_hyperparameters() is not None
        materns = [m for m in base_kernel.modules() if isinstance(m, MaternKernel)]
        if materns and (not closed or use_closed_form is False):
            raise ValueError(
                f"`base_kernel` contains a MaternKernel (nu = {materns[0].nu}): grad H exists for nu > 2, and "
                "its distance sqrt(|x - x'|^2) has no autograd Hessian at coincident points; use "
                "[ScaleKernel(]MaternKernel(nu=2.5)[)] (closed form), an RBF (default), RQ or another smooth kernel"
            )
        if use_closed_form and not closed:
            raise ValueError("`use_closed_form=True` needs base_kernel = RBFKernel or MaternKernel(nu=2.5), "
                             "optionally in a ScaleKernel")
        self.use_closed_form = closed if use_closed_form is None else bool(use_closed_form)

    @property
    def n(self) -> int:
        return self.structure.n

    @property
    def batch_shape(self) -> torch.Size:
        """The base kernel's batch shape (so indexing and expanding the base kernel carry over)."""
        base = self._modules.get("base_kernel")
        return base.batch_shape if base is not None else self._batch_shape

    @batch_shape.setter
    def batch_shape(self, value: torch.Size) -> None:
        self._batch_shape = value

    def num_outputs_per_input(self, x1: Tensor, x2: Tensor) -> int:
        return self.n

    # ---------------------------------------------------------------- base kernel derivatives
    def radial_hyperparameters(self) -> tuple[RadialKind, Tensor, Tensor] | None:
        """(kind, outputscale (*batch), inverse squared lengthscales (*batch, n)) of a base kernel with a
        closed form (SE, Matern-5/2; :mod:`.closed_form`), else None."""
        return radial_hyperparameters(self.base_kernel, self.n)

    def _check_inputs(self, x1: Tensor, x2: Tensor) -> None:
        if x1.shape[-1] != self.n or x2.shape[-1] != self.n:
            raise ValueError(
                f"PHSKernel inputs must have {self.n} columns (the state dimension); got {tuple(x1.shape)} and "
                f"{tuple(x2.shape)}"
            )

    # ---------------------------------------------------------------- block assembly
    def interconnection(self, x: Tensor) -> Tensor:
        """A(x): (n, n) when constant, else (..., N, n, n)."""
        return self.structure.interconnection(None if self.structure.is_constant else x)

    def _geometry(self, x1: Tensor, x2: Tensor, diag: bool, layout: str = "pairs") -> tuple[Tensor, Tensor, torch.Size]:
        """Hyperparameter-free pair terms over the P pairs of the pair shape (also returned): with ``layout="pairs"``
        D^2 ``(..., P, n)`` and D D^T ``(..., P, n n)`` for D = x1 - x2, with ``"components"`` (not ``diag``) D and
        D^2 component-major, ``(..., n, P)`` each. Cached for the last inputs without grad (training evaluates the
        same X many times); the cache holds the inputs, so that their memory cannot be reused by other tensors with
        the same address and shape while their key is kept."""
        # inference tensors (torch.inference_mode, as in Lightning's test/predict) carry no version counter
        cacheable = not (x1.requires_grad or x2.requires_grad or x1.is_inference() or x2.is_inference())
        key = ((x1.data_ptr(), x1._version, x1.shape, x1.stride(), x2.data_ptr(), x2._version, x2.shape, x2.stride(),
                diag, layout, x1.dtype, x1.device) if cacheable else None)
        cached = getattr(self, "_geometry_cache", None)
        if cacheable and cached is not None and cached[0] == key:
            return cached[1]
        n = self.n
        if layout == "components":
            D = x1.transpose(-1, -2).unsqueeze(-1) - x2.transpose(-1, -2).unsqueeze(-2)  # (..., n, N1, N2)
            pair_shape = torch.Size(D.shape[-2:])
            D = D.reshape(*D.shape[:-2], -1)
            out = (D, D.pow(2), pair_shape)
        else:
            if diag:
                D = x1 - x2
                pair_shape = torch.Size([D.shape[-2]])
            else:
                D = x1.unsqueeze(-2) - x2.unsqueeze(-3)
                pair_shape = torch.Size(D.shape[-3:-1])
                D = D.reshape(*D.shape[:-3], -1, n)
            out = (D.pow(2), (D.unsqueeze(-1) * D.unsqueeze(-2)).reshape(*D.shape[:-1], n * n), pair_shape)
        if cacheable:
            self._geometry_cache = (key, out, (x1, x2))
        return out

    def constant_blocks(self, x1: Tensor, x2: Tensor, diag: bool, A1: Tensor | None, A2: Tensor | None) -> Blocks:
        r"""Closed-form blocks :math:`A_1 \partial^2 k A_2^\top` for constant ``A1``, ``A2`` ``(*batch, n, n)`` (None: I)."""
        kind, scale, inv_lam = self.radial_hyperparameters()  # type: ignore[misc]
        D2, DD, pair_shape = self._geometry(x1, x2, diag)
        return constant_blocks(D2, DD, pair_shape, kind, scale, inv_lam, A1, A2)

    def constant_matrix(self, x1: Tensor, x2: Tensor, A1: Tensor | None, A2: Tensor | None) -> Tensor:
        r"""The point-major ``(..., N1 n, N2 n)`` matrix of :meth:`constant_blocks` (not ``diag``), assembled per pair
        of components (:func:`~phs_torch.kernels.closed_form.constant_matrix`)."""
        kind, scale, inv_lam = self.radial_hyperparameters()  # type: ignore[misc]
        D, D2, pair_shape = self._geometry(x1, x2, False, layout="components")
        return constant_matrix(D, D2, pair_shape, kind, scale, inv_lam, A1, A2)

    def _interconnections(self, x1: Tensor, x2: Tensor, left: bool, right: bool) -> tuple[Tensor | None, Tensor | None]:
        """A(x1) if ``left`` and A(x2) if ``right`` (else None: the identity); A(x) once when x2 is x1."""
        A1 = self.interconnection(x1) if left else None
        if not right:
            return A1, None
        return A1, (A1 if A1 is not None and x2 is x1 else self.interconnection(x2))

    def _blocks(self, x1: Tensor, x2: Tensor, diag: bool, left: bool, right: bool) -> Blocks:
        r"""Blocks :math:`L \,\partial^2 k\, R^\top` with L = A(x1) if ``left`` else I, R = A(x2) if ``right`` else I."""
        self._check_inputs(x1, x2)
        A1, A2 = self._interconnections(x1, x2, left, right)
        const = self.structure.is_constant
        if self.use_closed_form and const:
            return self.constant_blocks(x1, x2, diag, A1, A2)
        if self.use_closed_form:
            return state_dependent_blocks(x1, x2, diag, *self.radial_hyperparameters(), A1, A2)  # type: ignore[misc]
        _, _, hess = autograd_terms(self.base_kernel, x1, x2, diag, hessian=True)
        assert hess is not None
        if A1 is not None:  # per-point A against the pair axes
            hess = A1 @ hess if const or diag else A1.unsqueeze(-3) @ hess
        if A2 is not None:
            hess = hess @ (A2 if const or diag else A2.unsqueeze(-4)).transpose(-1, -2)
        return hess

    def _matrix(self, x1: Tensor, x2: Tensor, left: bool, right: bool) -> Tensor:
        """Point-major ``(..., N1 n, N2 n)`` form of :meth:`_blocks`: for a constant A with a closed-form base kernel
        per pair of components (:meth:`constant_matrix`), for a state-dependent A with the SE closed-form base kernel
        as GEMMs (:func:`~phs_torch.kernels.state_dependent.state_dependent_matrix`)."""
        if self.use_closed_form and self.structure.is_constant:
            self._check_inputs(x1, x2)
            return self.constant_matrix(x1, x2, *self._interconnections(x1, x2, left, right))
        if not (self.use_closed_form and self.state_dependent_gemm and (left or right)):
            return to_point_major(self._blocks(x1, x2, False, left, right))
        self._check_inputs(x1, x2)
        A1, A2 = self._interconnections(x1, x2, left, right)
        kind, scale, inv_lam = self.radial_hyperparameters()  # type: ignore[misc]
        D2 = self._geometry(x1, x2, False)[0]
        return state_dependent_matrix(x1, x2, D2, kind, scale, inv_lam, A1, A2)

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params: Any) -> Tensor:
        if params.get("last_dim_is_batch", False):
            raise ValueError("PHSKernel does not support `last_dim_is_batch=True`")
        if not diag:
            return self._matrix(x1, x2, left=True, right=True)
        blocks = self._blocks(x1, x2, diag, left=True, right=True)
        return blocks.diagonal(dim1=-2, dim2=-1).reshape(*blocks.shape[:-3], -1)  # (..., N n)

    def paired_blocks(self, x1: Tensor, x2: Tensor) -> Tensor:
        """cov(f(x1_b), f(x2_b)) at paired states ``x1, x2 (..., B, n)``: ``(..., B, n, n)`` blocks."""
        return self._blocks(x1, x2, diag=True, left=True, right=True)

    # ---------------------------------------------------------------- covariances involving H
    def hamiltonian_covariance(self, x1: Tensor, x2: Tensor, diag: bool = False) -> Tensor:
        """cov(H(x1), H(x2)) = k(x1, x2): ``(..., N1, N2)``, or ``(..., N)`` with ``diag``."""
        k = self.base_kernel(x1, x2, diag=diag)
        return k.to_dense() if hasattr(k, "to_dense") else k

    def hamiltonian_cross_covariance(self, x1: Tensor, x2: Tensor, interconnection: bool = True) -> Tensor:
        r"""cov(H(x1), f(x2)) = :math:`\partial_{x'} k^\top A(x')^\top`: ``(..., N1, N2 n)``.

        With ``interconnection=False``: cov(H(x1), :math:`\nabla H(x2)`) (no A). The transpose of either
        is the covariance of f (or grad H) at x2 with H at x1, e.g. with inducing values H(Z).
        """
        self._check_inputs(x1, x2)
        if self.use_closed_form:
            c1, _, r = radial_terms(x1, x2, False, *self.radial_hyperparameters())  # type: ignore[misc]
            dk = c1.unsqueeze(-1) * r  # d k / d x2 = c1 Lambda^{-1} (x1 - x2)
        else:
            _, dk, _ = autograd_terms(self.base_kernel, x1, x2, diag=False, hessian=False)
            assert dk is not None
        if not interconnection:
            return dk.reshape(*dk.shape[:-2], -1)
        A2 = self.interconnection(x2)
        if self.structure.is_constant:
            cross = dk @ A2.transpose(-1, -2)  # (..., N1, N2, n)
        else:
            cross = (A2.unsqueeze(-4) * dk.unsqueeze(-2)).sum(-1)
        return cross.reshape(*cross.shape[:-2], -1)

    def gradient_cross_covariance(self, x1: Tensor, x2: Tensor) -> Tensor:
        r"""cov(:math:`\nabla H(x1)`, f(x2)): ``(..., N1 n, N2 n)``."""
        return self._matrix(x1, x2, left=False, right=True)

    def gradient_covariance(self, x1: Tensor, x2: Tensor, diag: bool = False) -> Tensor:
        r"""cov(:math:`\nabla H(x1)`, :math:`\nabla H(x2)`): ``(..., N1 n, N2 n)``; with ``diag`` the
        per-point ``(..., N, n, n)`` blocks at pairs (x1_b, x2_b)."""
        return self._blocks(x1, x2, diag=True, left=False, right=False) if diag else self._matrix(x1, x2, False, False)
