"""The fused exact marginal likelihood (one Cholesky, closed-form gradient) against gpytorch's."""

from __future__ import annotations

import math

import pytest
import torch

from phs_torch import DiagonalDissipation, ExactPHSModel, InputMatrix, PHSStructure, exact_mll_loss, fit_exact, prepare_data
from phs_torch.systems import magnet_training_data
from phs_torch.marginal import negative_log_marginal

torch.set_num_threads(1)
DT = torch.float64


@pytest.fixture(scope="module")
def data():
    d = magnet_training_data(seed=3, num_points=81, t_end=8.0)
    return prepare_data(d.t, d.x, u=d.u)


def test_value_and_gradient_match_a_dense_computation() -> None:
    gen = torch.Generator().manual_seed(0)
    M = torch.randn(12, 12, generator=gen, dtype=DT)
    K = (M @ M.T + 12 * torch.eye(12, dtype=DT)).requires_grad_(True)
    y = torch.randn(12, generator=gen, dtype=DT, requires_grad=True)
    value = negative_log_marginal(K, y)
    reference = 0.5 * y @ torch.linalg.solve(K, y) + 0.5 * torch.logdet(K)
    assert float(value) == pytest.approx(float(reference), rel=1e-13)
    gK, gy = torch.autograd.grad(value, (K, y))
    rK, ry = torch.autograd.grad(reference, (K, y))
    torch.testing.assert_close(gy, ry, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(0.5 * (gK + gK.T), 0.5 * (rK + rK.T), rtol=1e-10, atol=1e-12)


def test_batched_values_gradients_and_a_matrix_that_is_not_pd() -> None:
    """A batch of three (the time-GP's components): each value and gradient equal the dense computation of its
    matrix; without jitter a matrix that is not PD gets the value inf and leaves the others untouched."""
    gen = torch.Generator().manual_seed(1)
    M = torch.randn(3, 10, 10, generator=gen, dtype=DT)
    K = (M @ M.mT + 10 * torch.eye(10, dtype=DT)).requires_grad_(True)
    y = torch.randn(3, 10, generator=gen, dtype=DT, requires_grad=True)
    values = negative_log_marginal(K, y, jitter=False)
    reference = torch.stack([0.5 * y[b] @ torch.linalg.solve(K[b], y[b]) + 0.5 * torch.logdet(K[b]) for b in range(3)])
    torch.testing.assert_close(values, reference, rtol=1e-13, atol=0)
    w = torch.tensor([1.0, -2.0, 0.5], dtype=DT)
    gK, gy = torch.autograd.grad((w * values).sum(), (K, y))
    rK, ry = torch.autograd.grad((w * reference).sum(), (K, y))
    torch.testing.assert_close(gy, ry, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(0.5 * (gK + gK.mT), 0.5 * (rK + rK.mT), rtol=1e-10, atol=1e-12)
    broken = K.detach().clone()
    broken[1] = -torch.eye(10, dtype=DT)
    values = negative_log_marginal(broken, y.detach(), jitter=False)
    assert math.isinf(float(values[1])) and float(values[1]) > 0
    torch.testing.assert_close(values[[0, 2]], reference.detach()[[0, 2]], rtol=1e-13, atol=0)


@pytest.mark.parametrize("learn_gain", [False, True])
def test_fused_loss_equals_gpytorch(data, learn_gain: bool) -> None:
    G = InputMatrix([[0.0], [0.8]], 2, learnable=[False, True]) if learn_gain else [[0.0], [1.0]]
    structure = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, 0.5], [False, True]), G=G)
    model = ExactPHSModel.from_data(data, structure).train()
    params = [p for p in model.parameters() if p.requires_grad]
    assert len(params) == (5 if learn_gain else 4)
    fused = exact_mll_loss(model)
    reference = exact_mll_loss(model, fused=False)
    assert float(fused) == pytest.approx(float(reference), rel=1e-13, abs=1e-13)
    for a, b in zip(torch.autograd.grad(fused, params), torch.autograd.grad(reference, params)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    assert math.isfinite(fit_exact(model, max_iter=30).loss)


def test_learned_gain_is_recovered(data) -> None:
    """The true gain is 1; starting from 0.5 the marginal likelihood finds it (targets dx - g u)."""
    structure = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, 0.1], [False, False]),
                             G=InputMatrix([[0.0], [0.5]], 2, learnable=[False, True]))
    d = magnet_training_data(seed=0)
    model = ExactPHSModel.from_data(prepare_data(d.t, d.x, u=d.u), structure)
    fit_exact(model)
    assert float(model.structure.G.matrix()[1, 0]) == pytest.approx(1.0, rel=0.1)


def test_closed_form_hessian_equals_autograd(data) -> None:
    """The Laplace step's closed-form Hessian in the J/R entries (one factorisation, no double backward through
    it) equals autograd's double backward through gpytorch's marginal likelihood, for a damping and a learnable
    interconnection entry (k = 2)."""
    from phs_torch import SkewSymmetricMatrix
    from phs_torch.training.laplace import marginal_hessian

    structure = PHSStructure(2, J=SkewSymmetricMatrix(2, [[0.0, 1.2], [-1.2, 0.0]], learnable=True),
                             R=DiagonalDissipation(2, [0.0, 0.3], [False, True]), G=[[0.0], [1.0]])
    model = ExactPHSModel.from_data(data, structure)
    params = [p for p in structure.parameters() if p.requires_grad and p.numel()]
    assert sum(p.numel() for p in params) == 2
    closed = marginal_hessian(model, params)
    P = model.train_targets.numel()
    autograd = marginal_hessian(model, params, objective=lambda: exact_mll_loss(model, fused=False) * P)
    torch.testing.assert_close(closed, autograd, rtol=1e-9, atol=1e-9 * float(autograd.abs().max()))
