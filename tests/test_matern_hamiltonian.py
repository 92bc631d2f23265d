"""A Matern-5/2 prior on H: the closed-form PHS kernel against autograd of an independent Matern
formula and gpytorch's kernel values, in the constant and state-dependent forms; finite hyperparameter
gradients at coincident points; the posterior gradient against autograd of the posterior mean; a fit that
identifies the damping; and sampling's refusal."""

from __future__ import annotations

import math

import pytest
import torch
from gpytorch.kernels import MaternKernel, ScaleKernel
from torch import nn

from phs_torch.kernels import PHSKernel
from phs_torch.models import ExactPHSModel, VariationalPHSModel
from phs_torch.sampling import sample_hamiltonians
from phs_torch.structure import DiagonalDissipation, PHSStructure, SkewSymmetricMatrix
from phs_torch.systems import magnet_oscillator
from phs_torch.training import fit_exact

DT = torch.float64
NUS = [2.5]


def matern(nu: float, lengthscale: list[float], outputscale: float) -> ScaleKernel:
    base = ScaleKernel(MaternKernel(nu=nu, ard_num_dims=len(lengthscale))).to(DT)
    base.outputscale = torch.tensor(outputscale, dtype=DT)
    base.base_kernel.lengthscale = torch.tensor(lengthscale, dtype=DT)
    return base


def reference_k(nu: float, x: torch.Tensor, y: torch.Tensor, ls: torch.Tensor, sf2: float) -> torch.Tensor:
    """Matern k(x, y) for single points, written independently of the library (Rasmussen & Williams Eq. 4.17)."""
    r = torch.sqrt((((x - y) / ls) ** 2).sum())
    assert nu == 2.5
    u = math.sqrt(5) * r
    return sf2 * (1 + u + u**2 / 3) * torch.exp(-u)


class DampingR(nn.Module):
    """R(x) = diag(0, c0 + x_1^2): PSD for every x."""

    def __init__(self) -> None:
        super().__init__()
        self.c0 = nn.Parameter(torch.tensor(0.2, dtype=DT))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.diag_embed(torch.stack([0 * x[..., 0], self.c0 + x[..., 1] ** 2], -1))


def structure(r: float = 0.3, state_dependent: bool = False) -> PHSStructure:
    if state_dependent:
        return PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DampingR(), dtype=DT)
    return PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0]), R=DiagonalDissipation(2, [0.0, r], [False, True]), G=[[0.0], [1.0]])


@pytest.mark.parametrize("nu", NUS)
def test_closed_form_derivatives_match_autograd_of_an_independent_matern(nu: float) -> None:
    ls, sf2 = torch.tensor([0.8, 1.4], dtype=DT), 2.5
    kernel = PHSKernel(structure(), matern(nu, ls.tolist(), sf2))
    assert kernel.use_closed_form and kernel.radial_hyperparameters()[0] == "matern52"
    gen = torch.Generator().manual_seed(0)
    x1, x2 = torch.randn(4, 2, generator=gen, dtype=DT), torch.randn(3, 2, generator=gen, dtype=DT)
    with torch.no_grad():
        grad_cov = kernel.gradient_covariance(x1, x2).reshape(4, 2, 3, 2)
        cross = kernel.hamiltonian_cross_covariance(x1, x2, interconnection=False).reshape(4, 3, 2)
        k = kernel.hamiltonian_covariance(x1, x2)
    for a in range(4):
        for b in range(3):
            assert float(k[a, b]) == pytest.approx(float(reference_k(nu, x1[a], x2[b], ls, sf2)), rel=1e-12)
            hess = torch.autograd.functional.jacobian(
                lambda p: torch.autograd.functional.jacobian(lambda q: reference_k(nu, p, q, ls, sf2), x2[b], create_graph=True),
                x1[a])  # [j, i] = d2 k / dx'_j dx_i
            torch.testing.assert_close(grad_cov[a, :, b, :], hess.T, rtol=1e-10, atol=1e-12)
            dk = torch.autograd.functional.jacobian(lambda q: reference_k(nu, x1[a], q, ls, sf2), x2[b])
            torch.testing.assert_close(cross[a, b], dk, rtol=1e-10, atol=1e-12)
    # coincident points: the derivative's variance is sf^2 nu / ((nu - 1) l^2), and nothing is NaN
    with torch.no_grad():
        same = kernel.gradient_covariance(x1, x1, diag=True)  # (4, 2, 2)
    torch.testing.assert_close(same, torch.diag(sf2 * nu / (nu - 1) / ls**2).expand(4, 2, 2), rtol=1e-12, atol=0)


@pytest.mark.parametrize("nu", NUS)
def test_state_dependent_and_constant_paths_match_the_autograd_hessian(nu: float) -> None:
    """The GEMM and per-pair forms with A(x), and the Kronecker form with constant A, against A(x) H A(x')^T."""
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(5, 2, generator=gen, dtype=DT)
    for s in (structure(), structure(state_dependent=True)):
        base = matern(nu, [0.9, 1.2], 1.7)
        kernel = PHSKernel(s, base)
        with torch.no_grad():
            K = kernel(x).to_dense()
            H = kernel.gradient_covariance(x, x).reshape(5, 2, 5, 2)
            A = s.interconnection(x) if not s.is_constant else s.interconnection().expand(5, 2, 2)
        expected = torch.einsum("aij,ajbk,blk->aibl", A, H, A).reshape(10, 10)
        torch.testing.assert_close(K, expected, rtol=1e-10, atol=1e-12)
        assert torch.allclose(K, K.T, atol=1e-12) and float(torch.linalg.eigvalsh(K).min()) > -1e-10
        if not s.is_constant:
            kernel.state_dependent_gemm = False
            with torch.no_grad():
                torch.testing.assert_close(kernel(x).to_dense(), K, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("nu", NUS)
def test_hyperparameter_gradients_are_finite_at_coincident_points(nu: float) -> None:
    kernel = PHSKernel(structure(), matern(nu, [0.9, 1.2], 1.7))
    x = torch.randn(6, 2, dtype=DT)
    loss = kernel(x).to_dense().logdet()  # the diagonal blocks are at distance 0
    loss.backward()
    grads = [p.grad for p in kernel.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)


def magnet_model(nu: float, N: int = 30) -> ExactPHSModel:
    gen = torch.Generator().manual_seed(0)
    x = 2.5 * torch.rand(N, 2, generator=gen, dtype=DT) - 1.25
    u = 0.1 * torch.randn(N, 1, generator=gen, dtype=DT)
    dx = magnet_oscillator().derivative(x, u) + 0.05 * torch.randn(N, 2, generator=gen, dtype=DT)
    model = ExactPHSModel(x, dx, structure(), u, base_kernel=matern(nu, [1.3, 1.7], 4.0))
    base = model.covar_module.base_kernel  # (the constructor starts the hyperparameters from the data)
    base.outputscale = torch.tensor(4.0, dtype=DT)
    base.base_kernel.lengthscale = torch.tensor([1.3, 1.7], dtype=DT)
    model.likelihood.noise = torch.tensor(0.01, dtype=DT)
    return model.eval()


@pytest.mark.parametrize("nu", NUS)
def test_posterior_gradient_is_the_gradient_of_the_posterior_mean(nu: float) -> None:
    """predict_gradient (the c1, c2 Hessian form) against autograd of predict_hamiltonian (the c1 cross-covariance),
    also at a training state, where the Matern's distance has its kink."""
    model = magnet_model(nu)
    x = torch.cat([model.train_x[:3], torch.randn(4, 2, dtype=DT)])
    xg = x.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(model.predict_hamiltonian(xg).sum(), xg)
    with torch.no_grad():
        closed = model.predict_gradient(x)
    torch.testing.assert_close(closed, auto, rtol=1e-9, atol=1e-10)


def test_sample_paths_refuse_a_matern_prior() -> None:
    """Student-t random features under-represent the posterior variance near the data, so sampling says so."""
    with pytest.raises(ValueError, match="Matern spectrum"):
        sample_hamiltonians(magnet_model(2.5), 4, seed=0)
    variational = VariationalPHSModel(torch.randn(8, 2, dtype=DT), structure(), base_kernel=matern(2.5, [1.3, 1.7], 4.0))
    with pytest.raises(ValueError, match="Matern spectrum"):
        sample_hamiltonians(variational, 4, seed=0)


def test_a_matern_prior_identifies_the_magnet_damping() -> None:
    """A fit with the Matern-5/2 prior on derivative data of the magnet recovers r = 0.1."""
    sys = magnet_oscillator()
    gen = torch.Generator().manual_seed(2)
    x = torch.stack([3.0 * torch.rand(150, generator=gen, dtype=DT) - 1.5, 2.0 * torch.rand(150, generator=gen, dtype=DT) - 1.0], -1)
    u = 0.2 * torch.randn(150, 1, generator=gen, dtype=DT)
    dx = sys.derivative(x, u) + 0.01 * torch.randn(150, 2, generator=gen, dtype=DT)
    s = structure(r=1.0)
    model = ExactPHSModel(x, dx, s, u, base_kernel=ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=2)).to(DT))
    fit_exact(model, max_iter=200)
    assert float(s.dissipation()[1, 1].detach()) == pytest.approx(0.1, rel=0.05)
