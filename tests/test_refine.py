"""Simulation-error refinement (phs_torch.training.refine): the batched window simulation against a
hand-written loop of single windows, the explicit q(v)'s equation-error ELBO at the collapsed optimum
against the collapsed bound, the fast posterior-mean field against the model's own, and a known forced
Duffing oscillator fitted and refined: learned damping and gain within 10 % of the truth and the windows'
simulation error not larger than before."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torchdiffeq import odeint

from phs_torch import (DiagonalDissipation, InputMatrix, KineticEnergy, PHSStructure, VariationalPHSModel, fit_collapsed,
                       prepare_data)
from phs_torch.training.collapsed import collapsed_bound
from phs_torch.training.refine import (
    _ExplicitVariational,
    _PosteriorMeanDrift,
    _equation_statistics,
    expected_log_likelihood,
    refine_simulation,
    shooting_windows,
    simulate_windows,
    simulation_loss,
)

D64 = torch.float64
K, C, D, GAIN = 1.0, 0.5, 0.3, 1.5  # dq = p, dp = -K q - C q^3 - D p + GAIN u


def _input(t: torch.Tensor) -> torch.Tensor:
    return (0.8 * torch.sin(1.3 * t) + 0.5 * torch.sin(2.9 * t + 1.0))[..., None]


@pytest.fixture(scope="module")
def duffing():
    """Positions of the forced Duffing oscillator (torchdiffeq, tight tolerances), 600 samples at dt = 0.05."""
    t = torch.arange(600, dtype=D64) * 0.05

    def field(s, x):
        q, p = x[..., 0], x[..., 1]
        return torch.stack([p, -K * q - C * q**3 - D * p + GAIN * _input(s)[..., 0]], -1)

    x = odeint(field, torch.tensor([0.5, 0.0], dtype=D64), t, rtol=1e-10, atol=1e-12)
    y = x[:, :1] + 1e-4 * torch.randn(600, 1, generator=torch.Generator().manual_seed(0), dtype=D64)
    return prepare_data(t, y, u=_input(t), order=2)


def _structure() -> PHSStructure:
    return PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, 0.5], learnable=[False, True]),
                        G=InputMatrix([[0.0], [1.0]], 2, learnable=[[False], [True]]))


def _fitted(data):
    model = VariationalPHSModel.from_data(data, _structure(), 24, hamiltonian_mean=KineticEnergy(2, [1]),
                                          learn_inducing_locations=False)
    fit_collapsed(model, data, max_iter=150)
    return model


@pytest.fixture(scope="module")
def fitted(duffing):
    return _fitted(duffing)


def test_batched_windows_equal_a_loop_of_single_windows(duffing, fitted):
    model = copy.deepcopy(fitted).eval()
    windows = shooting_windows(duffing, 12, stride=7)
    index = torch.tensor([0, 3, 10, 41])
    weights = model._pseudo_weights()
    with torch.no_grad():
        batched = simulate_windows(model, windows, index, weights)
        loss = simulation_loss(batched, windows, index)
        # by hand: each window alone, with the model's own rollout in the model's units and the input shifted
        total = 0.0
        for b in index.tolist():
            start = windows.start_time[b]
            field = lambda s, x, start=start: model._model_drift(x) + model.structure.input_term(x, windows.signal(start + s))
            step = float(windows.grid[1]) / 2
            path = odeint(field, windows.start_state[b], windows.grid, method="rk4", options={"step_size": step})
            assert torch.allclose(path, batched[:, index.tolist().index(b)], atol=1e-9)
            total += float((path[1:, 0] - windows.outputs[b, 1:, 0]).square().sum())
    assert float(loss) == pytest.approx(total, rel=1e-5)  # the paths agree to 1e-9 on errors of ~1e-3


def test_fast_field_equals_the_models_field(fitted):
    model = copy.deepcopy(fitted).eval()
    weights = model._pseudo_weights()
    drift = _PosteriorMeanDrift(model, weights)
    assert drift.fast
    x = torch.randn(50, 2, generator=torch.Generator().manual_seed(3), dtype=D64)
    with torch.no_grad():
        scale = float(model._pseudo_cross(x, "derivative").abs().max()) * float(weights.abs().sum())
        assert torch.allclose(drift(x), model._model_drift(x), atol=1e-12 * max(scale, 1.0))


def test_explicit_elbo_at_the_optimum_is_the_collapsed_bound(duffing, fitted):
    model = copy.deepcopy(fitted)
    model.train()
    x, dx, u, known = duffing.x, duffing.dx, duffing.u, duffing.regression_noise
    with torch.no_grad():
        stats = _equation_statistics(model, x, dx, u, known, None)
        q = model.variational_strategy.variational_distribution  # set to the optimum by fit_collapsed
        explicit = _ExplicitVariational(q.mean, q.covariance_matrix)
        P = x.numel()
        elbo = expected_log_likelihood(stats, explicit.mean, explicit.factor(), P) - explicit.kl()
        bound = collapsed_bound(model, x, model.regression_targets(x, dx, u), known) * P
    assert float(elbo) == pytest.approx(float(bound), rel=1e-7)
    # and it is lower away from the optimum (the bound is the maximum over q)
    with torch.no_grad():
        explicit.shift.add_(0.3)
        assert float(expected_log_likelihood(stats, explicit.mean, explicit.factor(), P) - explicit.kl()) < float(bound)


def test_refine_keeps_the_learned_entries_and_lowers_the_simulation_error(duffing, fitted):
    model = copy.deepcopy(fitted)
    result = refine_simulation(model, duffing, window_length=40, windows_per_batch=16, steps=30, lr=1e-2)
    R, G = model.structure.dissipation(), model.structure.G.matrix()
    assert float(R[1, 1]) == pytest.approx(D, rel=0.1)
    assert float(G[1, 0]) == pytest.approx(GAIN, rel=0.1)
    assert result.rmse_after <= result.rmse_before * 1.001
    assert math.isfinite(result.output_noise_std) and len(result.losses) == 30
    samples = model.variational_strategy.variational_distribution  # still a posterior: a proper covariance
    assert bool((torch.linalg.eigvalsh(samples.covariance_matrix) > 0).all())


def test_bad_arguments_are_named(duffing, fitted):
    with pytest.raises(TypeError, match="`model`"):
        refine_simulation(object(), duffing)
    with pytest.raises(ValueError, match="`windows_per_batch`"):
        refine_simulation(copy.deepcopy(fitted), duffing, windows_per_batch=0)
    with pytest.raises(ValueError, match="`length`"):
        shooting_windows(duffing, 10_000)
