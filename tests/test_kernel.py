"""PHSKernel: closed form vs autograd Hessian vs finite differences, PSD, shapes, gpytorch conventions."""

from __future__ import annotations

import unittest

import pytest
import torch
from gpytorch.kernels import MaternKernel, RBFKernel, RQKernel, ScaleKernel
from gpytorch.test.base_kernel_test_case import BaseKernelTestCase
from torch import nn

from phs_torch.kernels import PHSKernel
from phs_torch.structure import DiagonalDissipation, FactorDissipation, PHSStructure, SkewSymmetricMatrix

DT = torch.float64


def magnet_structure(dtype: torch.dtype = DT) -> PHSStructure:
    return PHSStructure(
        2,
        J=SkewSymmetricMatrix(2, [1.0], dtype=dtype),
        R=DiagonalDissipation(2, [0.0, 0.3], [False, True], dtype=dtype),
        dtype=dtype,
    )


def se_kernel(n: int, lengthscale: list[float], outputscale: float, batch_shape: torch.Size = torch.Size()) -> ScaleKernel:
    base = ScaleKernel(RBFKernel(ard_num_dims=n, batch_shape=batch_shape), batch_shape=batch_shape).to(DT)
    base.base_kernel.lengthscale = torch.tensor(lengthscale, dtype=DT)
    base.outputscale = outputscale
    return base


class StateDependentJ(nn.Module):
    """J(x) = [[0, 1 + x1^2/2], [-(1 + x1^2/2), 0]]: a state-dependent skew matrix."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = 1.0 + 0.5 * x[..., 0] ** 2
        zero = torch.zeros_like(a)
        return torch.stack([torch.stack([zero, a], -1), torch.stack([-a, zero], -1)], -2)


class StateDependentR(nn.Module):
    """R(x) = diag(0, r (1 + x2^2)), PSD for r >= 0."""

    def __init__(self) -> None:
        super().__init__()
        self.r = nn.Parameter(torch.tensor(0.2, dtype=DT))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = torch.stack([torch.zeros_like(x[..., 0]), self.r * (1 + x[..., 1] ** 2)], -1)
        return torch.diag_embed(d)


def finite_difference_phs(kernel: PHSKernel, x1: torch.Tensor, x2: torch.Tensor, h: float = 1e-4) -> torch.Tensor:
    """A(x1) [d2 k / dx dx'] A(x2)^T by central differences of the base kernel, point-major."""
    n = x1.shape[-1]
    base = lambda a, b: kernel.base_kernel(a, b).to_dense()  # noqa: E731
    N1, N2 = x1.shape[0], x2.shape[0]
    hess = torch.zeros(N1, N2, n, n, dtype=DT)
    eye = torch.eye(n, dtype=DT) * h
    for p in range(n):
        for q in range(n):
            hess[..., p, q] = (
                base(x1 + eye[p], x2 + eye[q]) - base(x1 + eye[p], x2 - eye[q])
                - base(x1 - eye[p], x2 + eye[q]) + base(x1 - eye[p], x2 - eye[q])
            ) / (4 * h * h)
    s = kernel.structure
    A1 = s.interconnection(x1) if not s.is_constant else s.interconnection().expand(N1, n, n)
    A2 = s.interconnection(x2) if not s.is_constant else s.interconnection().expand(N2, n, n)
    blocks = torch.einsum("aij,abjk,blk->abil", A1, hess, A2)
    return blocks.transpose(1, 2).reshape(N1 * n, N2 * n)


@pytest.fixture
def points() -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    return torch.randn(7, 2, generator=gen, dtype=DT), torch.randn(5, 2, generator=gen, dtype=DT)


def test_closed_form_matches_autograd_and_finite_differences(points):
    x1, x2 = points
    base = se_kernel(2, [0.7, 1.3], 2.0)
    closed = PHSKernel(magnet_structure(), base)
    auto = PHSKernel(magnet_structure(), base, use_closed_form=False)
    assert closed.use_closed_form and not auto.use_closed_form
    K_closed = closed(x1, x2).to_dense()
    K_auto = auto(x1, x2).to_dense()
    assert K_closed.shape == (14, 10)
    torch.testing.assert_close(K_closed, K_auto, rtol=0, atol=1e-12)
    torch.testing.assert_close(K_closed, finite_difference_phs(closed, x1, x2), rtol=0, atol=1e-6)


def test_point_major_order_matches_blockwise_formula(points):
    x1, x2 = points
    kernel = PHSKernel(magnet_structure(), se_kernel(2, [0.7, 1.3], 2.0))
    K = kernel(x1, x2).to_dense()
    A = kernel.structure.interconnection().detach()
    lam = torch.diag(torch.tensor([0.7, 1.3], dtype=DT) ** -2)
    a, b = 3, 4
    r = lam @ (x1[a] - x2[b])
    k = 2.0 * torch.exp(-0.5 * (x1[a] - x2[b]) @ lam @ (x1[a] - x2[b]))
    block = A @ (k * (lam - torch.outer(r, r))) @ A.T
    torch.testing.assert_close(K[a * 2 : a * 2 + 2, b * 2 : b * 2 + 2], block.detach(), rtol=0, atol=1e-13)


@pytest.mark.parametrize("n", [1, 3, 4])
def test_any_state_dimension_and_full_dissipation(n):
    gen = torch.Generator().manual_seed(n)
    upper = torch.randn(n * (n - 1) // 2, generator=gen, dtype=DT)
    M = torch.randn(n, n, generator=gen, dtype=DT)
    structure = PHSStructure(n, J=SkewSymmetricMatrix(n, upper, True), R=FactorDissipation(n, M @ M.T))
    base = se_kernel(n, list(torch.linspace(0.5, 1.5, n).tolist()), 1.5)
    x1, x2 = torch.randn(4, n, generator=gen, dtype=DT), torch.randn(3, n, generator=gen, dtype=DT)
    closed = PHSKernel(structure, base)
    auto = PHSKernel(structure, base, use_closed_form=False)
    torch.testing.assert_close(closed(x1, x2).to_dense(), auto(x1, x2).to_dense(), rtol=0, atol=1e-12)
    torch.testing.assert_close(closed(x1, x2).to_dense(), finite_difference_phs(closed, x1, x2), rtol=0, atol=1e-6)


def test_state_dependent_structure_closed_form_autograd_fd(points):
    x1, x2 = points
    structure = PHSStructure(2, J=StateDependentJ(), R=StateDependentR())
    assert not structure.is_constant
    base = se_kernel(2, [0.9, 1.1], 1.3)
    closed = PHSKernel(structure, base)
    auto = PHSKernel(structure, base, use_closed_form=False)
    K = closed(x1, x2).to_dense()
    torch.testing.assert_close(K, auto(x1, x2).to_dense(), rtol=0, atol=1e-12)
    torch.testing.assert_close(K, finite_difference_phs(closed, x1, x2), rtol=0, atol=1e-6)
    torch.testing.assert_close(closed(x1, diag=True), closed(x1).to_dense().diagonal(), rtol=0, atol=1e-13)


def test_rational_quadratic_base_kernel_by_autograd(points):
    x1, x2 = points
    base = ScaleKernel(RQKernel(ard_num_dims=2)).to(DT)
    base.base_kernel.lengthscale = torch.tensor([0.8, 1.2], dtype=DT)
    kernel = PHSKernel(magnet_structure(), base)
    assert not kernel.use_closed_form
    torch.testing.assert_close(kernel(x1, x2).to_dense(), finite_difference_phs(kernel, x1, x2), rtol=0, atol=1e-6)


def test_kernel_matrix_is_psd_and_symmetric():
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(60, 2, generator=gen, dtype=DT)
    for kernel in (PHSKernel(magnet_structure(), se_kernel(2, [0.7, 1.3], 2.0)),
                   PHSKernel(PHSStructure(2, J=StateDependentJ(), R=StateDependentR()), se_kernel(2, [1.0, 1.0], 1.0))):
        K = kernel(x).to_dense().detach()
        torch.testing.assert_close(K, K.T, rtol=0, atol=1e-12)
        eig = torch.linalg.eigvalsh(K)
        assert eig.min() > -1e-9 * eig.max()


def test_diag_mode_and_batches(points):
    x1, _ = points
    kernel = PHSKernel(magnet_structure(), se_kernel(2, [0.7, 1.3], 2.0))
    torch.testing.assert_close(kernel(x1, diag=True), kernel(x1).to_dense().diagonal(), rtol=0, atol=1e-13)
    xb = torch.randn(3, 4, 2, dtype=DT)
    Kb = kernel(xb).to_dense()
    assert Kb.shape == (3, 8, 8)
    torch.testing.assert_close(Kb[1], kernel(xb[1]).to_dense(), rtol=0, atol=1e-13)
    batch_kernel = PHSKernel(magnet_structure(), se_kernel(2, [0.7, 1.3], 2.0, torch.Size([3])))
    assert batch_kernel(x1).shape == (3, 14, 14)
    assert batch_kernel(x1, diag=True).shape == (3, 14)


def test_cross_covariances_with_h_by_finite_differences(points):
    x1, x2 = points
    for closed in (True, False):
        kernel = PHSKernel(magnet_structure(), se_kernel(2, [0.7, 1.3], 2.0), use_closed_form=closed)
        A = kernel.structure.interconnection().detach()
        h = 1e-5
        base = lambda a, b: kernel.base_kernel(a, b).to_dense().detach()  # noqa: E731
        dk = torch.stack([(base(x1, x2 + h * e) - base(x1, x2 - h * e)) / (2 * h) for e in torch.eye(2, dtype=DT)], -1)
        expected = (dk @ A.T).reshape(7, 10)
        torch.testing.assert_close(kernel.hamiltonian_cross_covariance(x1, x2).detach(), expected, rtol=0, atol=1e-8)
        # cov(grad H(x1), f(x2)) = d/dx1 cov(H(x1), f(x2))
        cross = lambda a: kernel.hamiltonian_cross_covariance(a, x2).detach()  # noqa: E731
        dcross = torch.stack([(cross(x1 + h * e) - cross(x1 - h * e)) / (2 * h) for e in torch.eye(2, dtype=DT)], 1)
        torch.testing.assert_close(
            kernel.gradient_cross_covariance(x1, x2).detach(), dcross.reshape(14, 10), rtol=0, atol=1e-7
        )


def test_hyperparameter_gradients_match_between_paths(points):
    x1, _ = points
    grads = []
    for closed in (True, False):
        structure = magnet_structure()
        kernel = PHSKernel(structure, se_kernel(2, [0.7, 1.3], 2.0), use_closed_form=closed)
        W = torch.randn(14, 14, generator=torch.Generator().manual_seed(1), dtype=DT)
        (kernel(x1).to_dense() * W).sum().backward()
        grads.append(torch.cat([p.grad.reshape(-1) for p in kernel.parameters() if p.numel()]))
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-10, atol=1e-12)


def test_bad_input_is_refused():
    kernel = PHSKernel(magnet_structure())
    with pytest.raises(ValueError, match="2 columns"):
        kernel(torch.randn(4, 3, dtype=DT)).to_dense()
    with pytest.raises(ValueError, match="MaternKernel"):
        PHSKernel(magnet_structure(), ScaleKernel(MaternKernel(nu=1.5)))
    with pytest.raises(ValueError, match="active_dims"):
        PHSKernel(magnet_structure(), active_dims=[0, 1])
    with pytest.raises(ValueError, match="use_closed_form"):
        PHSKernel(magnet_structure(), ScaleKernel(RQKernel()).to(DT), use_closed_form=True)
    with pytest.raises(TypeError, match="structure"):
        PHSKernel(torch.eye(2))
    with pytest.raises(ValueError, match="last_dim_is_batch"):
        kernel.forward(torch.randn(3, 2, dtype=DT), torch.randn(3, 2, dtype=DT), last_dim_is_batch=True)


@unittest.skipUnless(torch.cuda.is_available(), "CUDA is not available")
class TestCuda(unittest.TestCase):
    def test_kernel_on_cuda(self):
        kernel = PHSKernel(magnet_structure(), se_kernel(2, [0.7, 1.3], 2.0))
        x = torch.randn(6, 2, dtype=DT)
        expected = kernel(x).to_dense().detach()
        kernel = kernel.to("cuda")
        torch.testing.assert_close(kernel(x.cuda()).to_dense().detach().cpu(), expected)


class TestPHSKernelGPyTorchConventions(BaseKernelTestCase, unittest.TestCase):
    """gpytorch's own kernel test suite (batches, diag, getitem, pickling, dtype/device)."""

    def create_kernel_no_ard(self, **kwargs):
        batch_shape = kwargs.pop("batch_shape", torch.Size())
        dtype = torch.get_default_dtype()
        structure = magnet_structure(dtype)
        base = ScaleKernel(RBFKernel(batch_shape=batch_shape), batch_shape=batch_shape)
        return PHSKernel(structure, base, **kwargs)

    def create_kernel_ard(self, num_dims, **kwargs):
        batch_shape = kwargs.pop("batch_shape", torch.Size())
        dtype = torch.get_default_dtype()
        base = ScaleKernel(RBFKernel(ard_num_dims=num_dims, batch_shape=batch_shape), batch_shape=batch_shape)
        return PHSKernel(magnet_structure(dtype), base, **kwargs)

    # H depends on the whole state: PHSKernel refuses active_dims (tested above)
    def test_active_dims_list(self):
        pytest.skip("PHSKernel refuses active_dims")

    def test_active_dims_range(self):
        pytest.skip("PHSKernel refuses active_dims")


def test_new_inputs_at_a_freed_address_are_not_served_from_the_cache():
    """The pair-geometry cache is keyed by the inputs' address, shape and version: temporaries created and
    freed in a loop often reuse one address, and each must still get its own blocks (against the uncached path,
    inputs that require grad)."""
    kernel = PHSKernel(magnet_structure(), se_kernel(2, [0.8, 1.3], 1.5))
    gen = torch.Generator().manual_seed(3)
    base = torch.randn(40, 2, generator=gen, dtype=DT)
    got = []
    with torch.no_grad():
        for k in range(20):
            x1 = (base * (1.0 + 0.1 * k)).repeat(3, 1)  # a temporary, freed before the next one is made
            got.append(kernel.paired_blocks(x1, x1.flip(0)))
            del x1
    for k in range(20):
        x1 = (base * (1.0 + 0.1 * k)).repeat(3, 1).requires_grad_()
        want = kernel.paired_blocks(x1, x1.flip(0)).detach()
        torch.testing.assert_close(got[k], want, rtol=1e-12, atol=1e-14)
