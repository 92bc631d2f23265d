"""The GEMM path of PHSKernel for a state-dependent A(x) = J(x) - R(x): equal to the per-pair block form
and to the autograd Hessian, in every layout (cross, same inputs, diag, batches, gradients of H)."""

from __future__ import annotations

import pytest
import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from torch import nn
from torch.func import functional_call

from phs_torch.kernels import PHSKernel
from phs_torch.kernels.closed_form import to_point_major
from phs_torch.kernels.state_dependent import (
    state_dependent_blocks,
    state_dependent_matrix,
)
from phs_torch.structure import DiagonalDissipation, PHSStructure, SkewSymmetricMatrix

DT = torch.float64
TOL = {"rtol": 0, "atol": 1e-12}


class SkewJ(nn.Module):
    """J(x) = S0 + sin(x_0) S1 with learnable skew parts (S = B - B^T)."""

    def __init__(self, n: int, gen: torch.Generator) -> None:
        super().__init__()
        self.B0 = nn.Parameter(torch.randn(n, n, generator=gen, dtype=DT))
        self.B1 = nn.Parameter(0.5 * torch.randn(n, n, generator=gen, dtype=DT))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        S0, S1 = self.B0 - self.B0.T, self.B1 - self.B1.T
        return S0 + torch.sin(x[..., 0])[..., None, None] * S1


class FactorR(nn.Module):
    """R(x) = L(x) L(x)^T with L(x) = L0 (1 + c x_{n-1}^2): PSD for every x."""

    def __init__(self, n: int, gen: torch.Generator) -> None:
        super().__init__()
        self.L0 = nn.Parameter(0.5 * torch.randn(n, n, generator=gen, dtype=DT))
        self.c = nn.Parameter(torch.tensor(0.3, dtype=DT))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        L = self.L0 * (1 + self.c * x[..., -1] ** 2)[..., None, None]
        return L @ L.transpose(-1, -2)


def kernels(n: int, seed: int = 0, batch_shape: torch.Size | None = None) -> tuple[PHSKernel, PHSKernel, PHSKernel]:
    """(GEMM, per-pair blocks, autograd) kernels sharing one state-dependent structure and base kernel."""
    gen = torch.Generator().manual_seed(seed)
    structure = PHSStructure(n, J=SkewJ(n, gen), R=FactorR(n, gen), dtype=DT)
    batch_shape = torch.Size() if batch_shape is None else batch_shape
    base = ScaleKernel(RBFKernel(ard_num_dims=n, batch_shape=batch_shape), batch_shape=batch_shape).to(DT)
    base.base_kernel.lengthscale = torch.linspace(0.8, 1.6, n, dtype=DT)
    base.outputscale = 1.7
    new, old = PHSKernel(structure, base), PHSKernel(structure, base)
    old.state_dependent_gemm = False
    auto = PHSKernel(structure, base, use_closed_form=False)
    assert not structure.is_constant and new.use_closed_form and new.state_dependent_gemm
    return new, old, auto


def states(n: int, *shape: int, seed: int = 1) -> torch.Tensor:
    return torch.randn(*shape, n, generator=torch.Generator().manual_seed(seed), dtype=DT)


@pytest.mark.parametrize("n", [2, 3, 6])
def test_gemm_equals_blocks_and_autograd(n):
    new, old, auto = kernels(n)
    x1, x2 = states(n, 7, seed=1), states(n, 5, seed=2)
    with torch.no_grad():
        for a, b in ((x1, x2), (x1, x1), (x2, x1)):
            K = new(a, b).to_dense()
            assert K.shape == (a.shape[0] * n, b.shape[0] * n)
            torch.testing.assert_close(K, old(a, b).to_dense(), **TOL)
            torch.testing.assert_close(K, auto(a, b).to_dense(), **TOL)
            for kernel in (old, auto):  # the covariances with grad H (no A on the left, on both sides)
                torch.testing.assert_close(new.gradient_cross_covariance(a, b), kernel.gradient_cross_covariance(a, b), **TOL)
                torch.testing.assert_close(new.gradient_covariance(a, b), kernel.gradient_covariance(a, b), **TOL)
        K = new(x1).to_dense()
        torch.testing.assert_close(K, K.T, **TOL)
        assert float(torch.linalg.eigvalsh(K).min()) > -1e-10
        torch.testing.assert_close(new(x1, diag=True), K.diagonal(), **TOL)
        torch.testing.assert_close(new(x1, diag=True), auto(x1, diag=True), **TOL)
        torch.testing.assert_close(new.gradient_covariance(x1, x1, diag=True), auto.gradient_covariance(x1, x1, diag=True), **TOL)


def test_matrix_function_matches_blocks_directly():
    n = 3
    new, _, _ = kernels(n)
    x1, x2 = states(n, 6, seed=3), states(n, 4, seed=4)
    kind, scale, inv_lam = new.radial_hyperparameters()
    A1, A2 = new.interconnection(x1), new.interconnection(x2)
    D2 = (x1.unsqueeze(-2) - x2.unsqueeze(-3)).pow(2).reshape(-1, n)
    for L, R in ((A1, A2), (None, A2), (A1, None), (None, None)):
        K = state_dependent_matrix(x1, x2, D2, kind, scale, inv_lam, L, R)
        expected = to_point_major(state_dependent_blocks(x1, x2, False, kind, scale, inv_lam, L, R))
        torch.testing.assert_close(K, expected, **TOL)


def test_batched_inputs_and_batched_kernel():
    n = 3
    new, old, _ = kernels(n)
    xb = states(n, 2, 4, seed=5)
    with torch.no_grad():
        Kb = new(xb).to_dense()
        assert Kb.shape == (2, 12, 12)
        torch.testing.assert_close(Kb, old(xb).to_dense(), **TOL)
        torch.testing.assert_close(Kb[1], new(xb[1]).to_dense(), **TOL)
    bnew, bold, _ = kernels(n, batch_shape=torch.Size([3]))
    x1, x2 = states(n, 5, seed=6), states(n, 4, seed=7)
    with torch.no_grad():
        K = bnew(x1, x2).to_dense()
        assert K.shape == (3, 15, 12)
        torch.testing.assert_close(K, bold(x1, x2).to_dense(), **TOL)
        assert bnew(x1, diag=True).shape == (3, 15)


@pytest.mark.parametrize("n", [2, 3])
def test_parameter_gradients_match_blocks_and_autograd(n):
    x1, x2 = states(n, 6, seed=8), states(n, 4, seed=9)
    for a, b in ((x1, x1), (x1, x2)):
        W = torch.randn(a.shape[0] * n, b.shape[0] * n, generator=torch.Generator().manual_seed(2), dtype=DT)
        grads = []
        for kernel in kernels(n):
            kernel.zero_grad()
            (kernel(a, b).to_dense() * W).sum().backward()
            grads.append(torch.cat([p.grad.reshape(-1) for p in kernel.parameters()]))
        torch.testing.assert_close(grads[0], grads[1], rtol=1e-11, atol=1e-12)
        torch.testing.assert_close(grads[0], grads[2], rtol=1e-11, atol=1e-12)


def test_gradcheck_in_hyperparameters_structure_and_states():
    n = 2
    new, _, _ = kernels(n)
    names = [name for name, _ in new.named_parameters()]
    assert any("raw_lengthscale" in s for s in names) and any("raw_outputscale" in s for s in names)
    assert any("structure.J" in s for s in names) and any("structure.R" in s for s in names)
    values = tuple(p.detach().clone().requires_grad_(True) for p in new.parameters())
    x1 = states(n, 3, seed=10).requires_grad_(True)
    x2 = states(n, 2, seed=11)

    def cross(x1: torch.Tensor, *params: torch.Tensor) -> torch.Tensor:
        return functional_call(new, dict(zip(names, params)), (x1, x2)).to_dense()

    def same(*params: torch.Tensor) -> torch.Tensor:
        return functional_call(new, dict(zip(names, params)), (x2, x2)).to_dense()

    assert torch.autograd.gradcheck(cross, (x1, *values))
    assert torch.autograd.gradcheck(same, values)


def test_constant_structure_path_is_unchanged():
    """The constant path still uses the Kronecker form (the GEMM form is only for state-dependent A)."""
    structure = PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0], dtype=DT),
                             R=DiagonalDissipation(2, [0.0, 0.3], [False, True], dtype=DT), dtype=DT)
    kernel = PHSKernel(structure)
    x = states(2, 5, seed=12)
    A = structure.interconnection().detach().expand(5, 2, 2)
    kind, scale, inv_lam = kernel.radial_hyperparameters()
    D2 = (x.unsqueeze(-2) - x.unsqueeze(-3)).pow(2).reshape(-1, 2)
    with torch.no_grad():
        torch.testing.assert_close(kernel(x).to_dense(), state_dependent_matrix(x, x, D2, kind, scale, inv_lam, A, A), **TOL)
