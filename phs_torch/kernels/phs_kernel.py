r"""The GP-PHS kernel: covariance of port-Hamiltonian vector fields under a GP prior on H.

With :math:`H \sim \mathcal{GP}(0, k)` and :math:`f(x) = A(x) \nabla H(x)`, :math:`A = J - R`, the
vector field is a multi-output GP with :math:`n \times n` blocks (Beckers et al., 2022)

.. math::
    k_{phs}(x, x') = A(x)\, \frac{\partial^2 k}{\partial x\, \partial x'^\top}(x, x')\, A(x')^\top .

For the squared exponential :math:`k = s_f^2 \exp(-\tfrac12 (x-x')^\top \Lambda^{-1} (x-x'))`,
with :math:`r = \Lambda^{-1}(x - x')`, the mixed Hessian is :math:`k\,(\Lambda^{-1} - r r^\top)`, so

.. math::
    k_{phs}(x, x') = k\,\big(A(x) \Lambda^{-1} A(x')^\top - (A(x) r)(A(x') r)^\top\big)

(the closed-form fast path). Any other differentiable base kernel gets its mixed Hessian by
autograd. Cross-covariances with H itself (for predicting H and :math:`\nabla H`):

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

__all__ = ["PHSKernel"]

Blocks = Tensor  # (..., N1, N2, n, n) blocks, or (..., N, n, n) in diag mode


def _to_point_major(blocks: Tensor) -> Tensor:
    """(..., N1, N2, n, n) -> (..., N1 n, N2 n) with row index point * n + component."""
    *batch, N1, N2, n1, n2 = blocks.shape
    return blocks.transpose(-3, -2).reshape(*batch, N1 * n1, N2 * n2)


class PHSKernel(Kernel):
    r"""Kernel of the state derivative :math:`f = (J - R) \nabla H` for a GP prior on H.

    Outputs are ordered point-major (row ``b * n + i`` is component i of point b), as
    ``RBFKernelGrad`` orders them; ``num_outputs_per_input`` is n, so ``ExactGP`` slices train/test
    blocks correctly.

    Args:
        structure: the :class:`~phs_torch.structure.PHSStructure` (its learnable J/R entries are
            hyperparameters of this kernel).
        base_kernel: kernel of H. Default ``ScaleKernel(RBFKernel(ard_num_dims=n))`` (closed form);
            any other twice-differentiable gpytorch kernel uses the autograd Hessian.
        use_closed_form: force (True) or forbid (False) the SE closed form; default: when available.

    Shapes:
        ``x1 (..., N1, n)``, ``x2 (..., N2, n)`` -> ``(..., N1 n, N2 n)``; ``diag=True`` ->
        ``(..., N n)``.

    Example:
        >>> structure = PHSStructure(2, J=[[0., 1.], [-1., 0.]], R=DiagonalDissipation(2, [0., .1], [False, True]))
        >>> kernel = PHSKernel(structure)
        >>> K = kernel(torch.randn(10, 2)).to_dense()     # (20, 20)
    """

    has_lengthscale = False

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
        if any(isinstance(m, MaternKernel) for m in base_kernel.modules()):
            raise ValueError(
                "`base_kernel` contains a MaternKernel: its distance sqrt(|x - x'|^2) has no autograd Hessian at "
                "coincident points; use an RBF (default), RQ or another smooth kernel"
            )
        super().__init__(batch_shape=base_kernel.batch_shape, **kwargs)
        self.base_kernel = base_kernel
        self.structure = structure
        closed = self._se_hyperparameters() is not None
        if use_closed_form and not closed:
            raise ValueError("`use_closed_form=True` needs base_kernel = RBFKernel or ScaleKernel(RBFKernel)")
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
    def _se_hyperparameters(self) -> tuple[Tensor, Tensor] | None:
        """(outputscale (*batch), inverse squared lengthscales (*batch, n)) of an SE base kernel, else None."""
        k = self.base_kernel
        scale = None
        if isinstance(k, ScaleKernel):
            scale, k = k.outputscale, k.base_kernel
        if type(k) is not RBFKernel or k.active_dims is not None:
            return None
        inv_lam = k.lengthscale.squeeze(-2).pow(-2)  # (*batch, n)  (a single lengthscale broadcasts)
        inv_lam = inv_lam.expand(*inv_lam.shape[:-1], self.n)
        if scale is None:
            scale = torch.ones(k.batch_shape, dtype=inv_lam.dtype, device=inv_lam.device)
        return scale, inv_lam

    def _check_inputs(self, x1: Tensor, x2: Tensor) -> None:
        if x1.shape[-1] != self.n or x2.shape[-1] != self.n:
            raise ValueError(
                f"PHSKernel inputs must have {self.n} columns (the state dimension); got {tuple(x1.shape)} and "
                f"{tuple(x2.shape)}"
            )

    def _se_terms(self, x1: Tensor, x2: Tensor, diag: bool) -> tuple[Tensor, Tensor, Tensor]:
        """SE pieces: k (..., N1, N2), r = Lambda^{-1}(x1 - x2) (..., N1, N2, n), Lambda^{-1} (..., n)."""
        scale, inv_lam = self._se_hyperparameters()  # type: ignore[misc]
        lam = inv_lam.unsqueeze(-2)  # (*batch, 1, n)
        if diag:
            diff = x1 - x2  # (..., N, n)
            k = scale.unsqueeze(-1) * torch.exp(-0.5 * (diff.pow(2) * lam).sum(-1))
        else:
            diff = x1.unsqueeze(-2) - x2.unsqueeze(-3)  # (..., N1, N2, n)
            lam = lam.unsqueeze(-2)
            k = scale[..., None, None] * torch.exp(-0.5 * (diff.pow(2) * lam).sum(-1))
        return k, diff * lam, inv_lam

    def _pairs(self, x1: Tensor, x2: Tensor, diag: bool) -> tuple[Tensor, Tensor, torch.Size]:
        """Leaf copies (P, *batch, 1, n) of all point pairs, with the (N1, N2) or (N,) pair shape."""
        batch = torch.broadcast_shapes(x1.shape[:-2], x2.shape[:-2], self.batch_shape)
        n = self.n
        if diag:
            a, b = x1.expand(*batch, *x1.shape[-2:]), x2.expand(*batch, *x2.shape[-2:])
            pair_shape = torch.Size([x1.shape[-2]])
            a, b = a.movedim(-2, 0), b.movedim(-2, 0)
        else:
            N1, N2 = x1.shape[-2], x2.shape[-2]
            a = x1.unsqueeze(-2).expand(*batch, N1, N2, n).movedim((-3, -2), (0, 1))
            b = x2.unsqueeze(-3).expand(*batch, N1, N2, n).movedim((-3, -2), (0, 1))
            pair_shape = torch.Size([N1, N2])
        P = pair_shape.numel()
        a = a.reshape(P, *batch, 1, n).detach().clone().requires_grad_(True)
        b = b.reshape(P, *batch, 1, n).detach().clone().requires_grad_(True)
        return a, b, pair_shape

    def _pairwise_base(self, a: Tensor, b: Tensor) -> Tensor:
        k = self.base_kernel.forward(a, b)
        return k.to_dense() if hasattr(k, "to_dense") else k  # (P, *batch, 1, 1)

    def _autograd_terms(self, x1: Tensor, x2: Tensor, diag: bool, hessian: bool) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """Base kernel k and, by autograd, either dk/dx2 (``hessian=False``) or the mixed Hessian
        d2k/dx1 dx2^T (``hessian=True``; the gradient is then None: no caller needs both).

        Returns shapes ``(..., *pairs)``, ``(..., *pairs, n)``, ``(..., *pairs, n, n)``; differentiable
        in the hyperparameters when grad mode is on (``create_graph``).
        """
        create_graph = torch.is_grad_enabled()
        n = self.n
        dk_db = hess = None
        with torch.enable_grad():
            a, b, pair_shape = self._pairs(x1, x2, diag)
            k = self._pairwise_base(a, b)  # (P, *batch, 1, 1)
            if hessian:
                (dk_da,) = torch.autograd.grad(k.sum(), a, create_graph=True)
                rows = [
                    torch.autograd.grad(dk_da[..., i].sum(), b, create_graph=create_graph, retain_graph=True)[0]
                    for i in range(n)
                ]
                hess = torch.stack(rows, dim=-2)  # (P, *batch, 1, n, n): [i, j] = d2k / da_i db_j
            else:
                (dk_db,) = torch.autograd.grad(k.sum(), b, create_graph=create_graph)
        if not create_graph:
            k = k.detach()
            dk_db = dk_db.detach() if dk_db is not None else None
            hess = hess.detach() if hess is not None else None

        k_out = k.reshape(*pair_shape, *k.shape[1:-2])
        k_out = k_out.movedim(tuple(range(len(pair_shape))), tuple(range(-len(pair_shape), 0)))
        dk_out = hess_out = None
        if dk_db is not None:
            dk_out = dk_db.reshape(*pair_shape, *dk_db.shape[1:-2], n)
            dk_out = dk_out.movedim(tuple(range(len(pair_shape))), tuple(range(-len(pair_shape) - 1, -1)))
        if hess is not None:
            hess_out = hess.reshape(*pair_shape, *hess.shape[1:-3], n, n)
            hess_out = hess_out.movedim(tuple(range(len(pair_shape))), tuple(range(-len(pair_shape) - 2, -2)))
        return k_out, dk_out, hess_out

    # ---------------------------------------------------------------- block assembly
    def _interconnection(self, x: Tensor) -> Tensor:
        """A(x): (n, n) when constant, else (..., N, n, n)."""
        return self.structure.interconnection(None if self.structure.is_constant else x)

    def _geometry(self, x1: Tensor, x2: Tensor, diag: bool) -> tuple[Tensor, Tensor, torch.Size]:
        """Hyperparameter-free pair terms: D^2 ``(..., P, n)`` and D D^T ``(..., P, n n)`` with
        D = x1 - x2 over the P pairs, and the pair shape. Cached for the last inputs without grad
        (training evaluates the same X many times)."""
        # inference tensors (torch.inference_mode, as in Lightning's test/predict) carry no version counter
        cacheable = not (x1.requires_grad or x2.requires_grad or x1.is_inference() or x2.is_inference())
        key = (x1.data_ptr(), x1._version, x1.shape, x2.data_ptr(), x2._version, x2.shape, diag, x1.dtype, x1.device) if cacheable else None
        cached = getattr(self, "_geometry_cache", None)
        if cacheable and cached is not None and cached[0] == key:
            return cached[1]
        n = self.n
        if diag:
            D = x1 - x2
            pair_shape = torch.Size([D.shape[-2]])
        else:
            D = x1.unsqueeze(-2) - x2.unsqueeze(-3)
            pair_shape = torch.Size(D.shape[-3:-1])
            D = D.reshape(*D.shape[:-3], -1, n)
        out = (D.pow(2), (D.unsqueeze(-1) * D.unsqueeze(-2)).reshape(*D.shape[:-1], n * n), pair_shape)
        if cacheable:
            self._geometry_cache = (key, out)
        return out

    def _se_constant_blocks(self, x1: Tensor, x2: Tensor, diag: bool, A1: Tensor | None, A2: Tensor | None) -> Blocks:
        r"""SE blocks for constant A as matrix products (fast in both directions):
        :math:`k\,(M_1 A_2^\top - \sum_{pq} D_p D_q (M_1 \otimes M_2)_{ij,pq})` with :math:`M = A \Lambda^{-1}`."""
        n = self.n
        scale, inv_lam = self._se_hyperparameters()  # type: ignore[misc]
        D2, DD, pair_shape = self._geometry(x1, x2, diag)
        k = scale.unsqueeze(-1) * torch.exp(-0.5 * (D2 @ inv_lam.unsqueeze(-1)).squeeze(-1))  # (..., P)
        eye = torch.eye(n, dtype=inv_lam.dtype, device=inv_lam.device)
        B1 = eye if A1 is None else A1
        B2 = eye if A2 is None else A2
        M1 = B1 * inv_lam.unsqueeze(-2)  # A Lambda^{-1}: (*batch, n, n)
        M2 = B2 * inv_lam.unsqueeze(-2)
        P = M1 @ B2.transpose(-1, -2)
        kron = (M1[..., :, None, :, None] * M2[..., None, :, None, :]).reshape(*M1.shape[:-2], n * n, n * n)
        Q = P.reshape(*P.shape[:-2], 1, n * n) - DD @ kron.transpose(-1, -2)
        blocks = k.unsqueeze(-1) * Q
        return blocks.reshape(*blocks.shape[:-2], *pair_shape, n, n)

    def _blocks(self, x1: Tensor, x2: Tensor, diag: bool, left: bool, right: bool) -> Blocks:
        r"""Blocks :math:`L \,\partial^2 k\, R^\top` with L = A(x1) if ``left`` else I, R = A(x2) if ``right`` else I."""
        self._check_inputs(x1, x2)
        const = self.structure.is_constant
        A1 = self._interconnection(x1) if left else None
        A2 = self._interconnection(x2) if right else None
        # broadcast the per-point matrices against the pair axes
        if not const:
            if A1 is not None:
                A1 = A1 if diag else A1.unsqueeze(-3)  # (..., N1, 1, n, n)
            if A2 is not None:
                A2 = A2 if diag else A2.unsqueeze(-4)  # (..., 1, N2, n, n)

        def apply(A: Tensor | None, v: Tensor) -> Tensor:  # A v for v (..., n); no tiny batched matmuls
            if A is None:
                return v
            return v @ A.transpose(-1, -2) if A.dim() == 2 else (A * v.unsqueeze(-2)).sum(-1)

        if self.use_closed_form and const:
            return self._se_constant_blocks(x1, x2, diag, A1, A2)
        if self.use_closed_form:
            k, r, inv_lam = self._se_terms(x1, x2, diag)
            A1r, A2r = apply(A1, r), apply(A2, r)
            lam = torch.diag_embed(inv_lam)  # (*batch, n, n)
            lam = lam.unsqueeze(-3) if diag else lam.unsqueeze(-3).unsqueeze(-3)
            P = lam
            if A1 is not None:
                P = A1 @ P
            if A2 is not None:
                P = P @ A2.transpose(-1, -2)
            return k[..., None, None] * (P - A1r.unsqueeze(-1) * A2r.unsqueeze(-2))
        _, _, hess = self._autograd_terms(x1, x2, diag, hessian=True)
        assert hess is not None
        if A1 is not None:
            hess = A1 @ hess
        if A2 is not None:
            hess = hess @ A2.transpose(-1, -2)
        return hess

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params: Any) -> Tensor:
        if params.get("last_dim_is_batch", False):
            raise ValueError("PHSKernel does not support `last_dim_is_batch=True`")
        blocks = self._blocks(x1, x2, diag, left=True, right=True)
        if diag:
            return blocks.diagonal(dim1=-2, dim2=-1).reshape(*blocks.shape[:-3], -1)  # (..., N n)
        return _to_point_major(blocks)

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
            k, r, _ = self._se_terms(x1, x2, diag=False)
            dk = k.unsqueeze(-1) * r  # d k / d x2 = k Lambda^{-1} (x1 - x2)
        else:
            _, dk, _ = self._autograd_terms(x1, x2, diag=False, hessian=False)
            assert dk is not None
        if not interconnection:
            return dk.reshape(*dk.shape[:-2], -1)
        A2 = self._interconnection(x2)
        if self.structure.is_constant:
            cross = dk @ A2.transpose(-1, -2)  # (..., N1, N2, n)
        else:
            cross = (A2.unsqueeze(-4) * dk.unsqueeze(-2)).sum(-1)
        return cross.reshape(*cross.shape[:-2], -1)

    def gradient_cross_covariance(self, x1: Tensor, x2: Tensor) -> Tensor:
        r"""cov(:math:`\nabla H(x1)`, f(x2)): ``(..., N1 n, N2 n)``."""
        return _to_point_major(self._blocks(x1, x2, diag=False, left=False, right=True))

    def gradient_covariance(self, x1: Tensor, x2: Tensor, diag: bool = False) -> Tensor:
        r"""cov(:math:`\nabla H(x1)`, :math:`\nabla H(x2)`): ``(..., N1 n, N2 n)``; with ``diag`` the
        per-point ``(..., N, n, n)`` blocks at pairs (x1_b, x2_b)."""
        blocks = self._blocks(x1, x2, diag=diag, left=False, right=False)
        return blocks if diag else _to_point_major(blocks)
