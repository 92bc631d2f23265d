"""Identification from positions only: a forced Duffing oscillator with known H, damping and input gain,
simulated with phs_torch.systems.simulate; only q is observed (noise std 1e-3). The exact GP-PHS with
the kinetic prior mean recovers the potential (centred, per unit mass), the damping and the gain."""

from __future__ import annotations

import warnings

import pytest
import torch

from phs_torch import DiagonalDissipation, ExactPHSModel, InputMatrix, PHSStructure, fit_exact, prepare_data
from phs_torch.models import KineticEnergy, linear_start
from phs_torch.noise import RegressionNoise
from phs_torch.systems import KnownPHS, simulate

D64 = torch.float64
MASS, K1, K3, DAMPING, GAIN = 2.0, 4.0, 2.0, 0.4, 1.0


def _hamiltonian(x: torch.Tensor) -> torch.Tensor:
    """p^2 / (2 m) + k1 q^2 / 2 + k3 q^4 / 4 in (position, momentum) coordinates."""
    return x[..., 1] ** 2 / (2 * MASS) + K1 * x[..., 0] ** 2 / 2 + K3 * x[..., 0] ** 4 / 4


def _input(t: torch.Tensor) -> torch.Tensor:
    t = torch.as_tensor(t)
    return (0.8 * torch.sin(1.1 * t) + 0.6 * torch.sin(2.3 * t + 1.0) + 0.4 * torch.sin(0.6 * t)).reshape(1)


@pytest.fixture(scope="module")
def duffing():
    true = KnownPHS(_hamiltonian, PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=[[0.0, 0.0], [0.0, DAMPING]],
                                                G=[[0.0], [GAIN]]))
    t = torch.linspace(0, 40, 267, dtype=D64)  # the step of 400 points on [0, 60]; margins below stay wide
    traj = simulate(true, torch.tensor([0.5, 0.0]), t, u=_input, noise_std=1e-3, seed=0)
    data = prepare_data(t, traj.x[:, :1], u=traj.u, order=2, noise_scale=1.0)  # positions only
    structure = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, 1.0], [False, True]),
                             G=InputMatrix([[0.0], [1.0]], 2, learnable=[[False], [True]]))
    linear_start(structure, data)
    model = ExactPHSModel.from_data(data, structure, regression_noise=RegressionNoise(2, variance=[1e-6, 1e-3]),
                                    hamiltonian_mean=KineticEnergy(2, [1]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit_exact(model)
    return model, traj, data


def test_velocity_and_acceleration_estimates(duffing):
    _, traj, data = duffing
    v_true, a_true = traj.x_true[:, 1] / MASS, traj.dx_true[:, 1] / MASS
    inner = slice(10, -10)
    # measured: max errors 0.0072 (velocity, amplitude ~1.2) and 0.034 (acceleration, amplitude 1.6) on the inner rows
    assert float((data.x[inner, 1] - v_true[inner]).abs().max()) < 0.02
    assert float((data.dx[inner, 1] - a_true[inner]).abs().max()) < 0.2


def test_damping_gain_and_potential_are_recovered(duffing):
    """In (q, q') coordinates H = q'^2/2 + V(q)/m, R = diag(0, d/m), G = (0, g/m): the mass is absorbed."""
    model, traj, _ = duffing
    d = float(model.structure.dissipation()[1, 1])
    g = float(model.structure.G.matrix()[1, 0])
    assert abs(d - DAMPING / MASS) < 0.05 * DAMPING / MASS, d  # measured 0.2001 vs 0.2
    assert abs(g - GAIN / MASS) < 0.02 * GAIN / MASS, g  # measured 0.49992 vs 0.5
    q = torch.linspace(float(traj.x[:, 0].min()), float(traj.x[:, 0].max()), 50, dtype=D64)
    V = model.predict_hamiltonian(torch.stack([q, torch.zeros_like(q)], -1))
    V_true = (K1 * q**2 / 2 + K3 * q**4 / 4) / MASS
    err = (V - V.mean()) - (V_true - V_true.mean())
    assert float(err.square().mean().sqrt()) < 0.01 * float(V_true.max() - V_true.min())  # measured 0.05 %
    # the kinetic part is the prior mean: dH/dp = p
    p = torch.linspace(-1, 1, 5, dtype=D64)
    grad = model.predict_gradient(torch.stack([torch.zeros_like(p), p], -1))
    torch.testing.assert_close(grad[:, 1], p, rtol=0, atol=1e-3)
