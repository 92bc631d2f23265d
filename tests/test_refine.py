"""Simulation-error refinement (phs_torch.training.refine): the batched window simulation against a
hand-written loop of single windows, the explicit q(v)'s equation-error ELBO at the collapsed optimum
against the collapsed bound, the fast posterior-mean field against the model's own, a known forced
Duffing oscillator fitted and refined: learned damping and gain within 10 % of the truth and the windows'
simulation error not larger than before; and the config's ``model.refine`` (configs/silverbox.yaml on its first
400 samples): the checkpoint holds exactly the refined posterior, the one refine_simulation gives by hand."""

from __future__ import annotations

import copy
import math
import warnings
from pathlib import Path

import pytest
import torch
from torchdiffeq import odeint

from phs_torch import (DiagonalDissipation, InputMatrix, KineticEnergy, PHSStructure, VariationalPHSModel, fit_collapsed,
                       prepare_data)
from phs_torch.cli import run
from phs_torch.errors import ConfigError
from phs_torch.lightning import ExactPHSLightningModule, VariationalPHSLightningModule, load_phs_checkpoint
from phs_torch.training.collapsed import collapsed_bound
from phs_torch.dynamics import PHSVectorField
from phs_torch.training.refine import (
    _ExplicitVariational,
    _TabulatedSignal,
    _PosteriorMeanDrift,
    _equation_statistics,
    expected_log_likelihood,
    fitted_start_states,
    refine_simulation,
    shooting_windows,
    simulate_windows,
    simulation_loss,
    window_rmse,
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


def test_the_tabulated_input_in_the_librarys_field_equals_the_spline_input_on_and_off_the_stage_grid(duffing, fitted):
    """The refinement's field (the closed-form drift, the input tabulated at the 3/8-rule stage times, in the
    library's PHSVectorField) against PHSVectorField with the model's own drift and the spline input, at stage times
    and between them."""
    model = copy.deepcopy(fitted).eval()
    windows = shooting_windows(duffing, 10, stride=5)
    start = windows.start_time[torch.tensor([1, 4, 9])]
    step = float(windows.grid[1]) / 2
    fast = PHSVectorField(_PosteriorMeanDrift(model, model._pseudo_weights()), model.structure,
                          _TabulatedSignal(windows.signal, start, step, float(windows.grid[-1])))
    library = PHSVectorField(lambda x: model._model_drift(x), model.structure,
                             lambda s: windows.signal(start + s))
    x = torch.randn(3, 2, generator=torch.Generator().manual_seed(5), dtype=D64)
    with torch.no_grad():
        drift = fast.drift(x)  # (the closed form against the model's drift: agree to ~1e-8 relative, rounding)
        torch.testing.assert_close(drift, model._model_drift(x), rtol=1e-7, atol=1e-10)
        for s in (0.0, step / 3, 2 * step / 3, 7 * step, 0.37 * step, float(windows.grid[-1])):
            s = torch.tensor(s, dtype=D64)
            torch.testing.assert_close(fast(s, x) - drift, library(s, x) - model._model_drift(x), rtol=1e-12, atol=1e-12)
            G = model.structure.G.matrix()
            torch.testing.assert_close(fast(s, x) - drift, windows.signal(start + s) @ G.T, rtol=1e-12, atol=1e-12)


def test_fitted_start_states_recover_the_true_starts_of_the_models_own_windows(duffing, fitted):
    """Windows whose outputs are the model's own simulations from known starts, given perturbed start states:
    the least-squares starts are the known ones (the windows' error vanishes), the perturbed ones are not."""
    model = copy.deepcopy(fitted).eval()
    windows = shooting_windows(duffing, 30, stride=40)
    index = torch.arange(windows.num_windows)
    weights = model._pseudo_weights()
    with torch.no_grad():
        truth = windows.start_state.clone()
        own = copy.copy(windows)
        own.outputs = simulate_windows(model, windows, index, weights)[:, :, :1].transpose(0, 1).contiguous()
        own.start_state = truth + 0.05 * torch.randn(truth.shape, generator=torch.Generator().manual_seed(2), dtype=D64)
    found = fitted_start_states(model, own, index, weights, iterations=3)
    assert float((own.start_state - truth).abs().max()) > 0.05
    torch.testing.assert_close(found, truth, rtol=0, atol=1e-6)
    assert window_rmse(model, own, start_states="fitted") < 1e-6 < window_rmse(model, own)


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


# ---------------------------------------------------------------------------------------------- the config's hook
SILVERBOX = str(Path(__file__).resolve().parents[1] / "configs" / "silverbox.yaml")
SPEC = {"n": 2, "J": [[0, 1], [-1, 0]], "R": {"diagonal": [0, 0.1]}, "G": [[0], [1]]}
REFINE = "{window_length: 16, windows_per_batch: 8, steps: 4, lr: 0.01}"


def _silverbox_fit(tmp: Path, *extra: str):
    """``phs-torch fit --config silverbox.yaml`` on its first 400 samples (15 L-BFGS iterations) in ``tmp``."""
    args = ["fit", "--config", SILVERBOX, "--data.first_points", "400", "--model.max_iter", "15",
            "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false", *extra]
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mp.chdir(tmp)
        cli = run(args)
    return cli, tmp / "outputs" / "silverbox" / "version_0" / "checkpoints" / "silverbox.ckpt"


def test_a_config_with_refine_stores_the_refined_posterior_in_its_checkpoint(tmp_path):
    """The config's ``model.refine`` runs refine_simulation after the equation-error fit: its checkpoint (written
    by the fit's ModelCheckpoint) holds exactly the refined values, which are those of refine_simulation applied
    by hand to the checkpoint of the same fit without refine, and differ from the unrefined ones."""
    (tmp_path / "plain").mkdir()
    (tmp_path / "refined").mkdir()
    plain_cli, plain_ckpt = _silverbox_fit(tmp_path / "plain")
    refined_cli, refined_ckpt = _silverbox_fit(tmp_path / "refined", "--model.refine", REFINE)
    module = refined_cli.model
    assert module.refinement is not None and module.refinement["steps"] == 4
    # the checkpoint round-trips the refined module exactly (state, the refinement's record, predictions)
    loaded = load_phs_checkpoint(refined_ckpt)
    state, saved = module.state_dict(), loaded.state_dict()
    assert state.keys() == saved.keys()
    for key, value in state.items():
        assert torch.equal(value, saved[key]), key
    assert loaded.refinement == module.refinement
    assert loaded.hparams.refine == {"window_length": 16, "windows_per_batch": 8, "steps": 4, "lr": 0.01}
    x = torch.tensor([[0.5, 0.0], [-0.5, 1.0], [1.2, -0.7]], dtype=D64)
    assert torch.equal(loaded.predict_derivative(x), module.predict_derivative(x))
    # independently: the same refinement by hand on the unrefined checkpoint gives the same values
    by_hand = load_phs_checkpoint(plain_ckpt)
    unrefined = {k: v.clone() for k, v in by_hand.state_dict().items()}
    result = refine_simulation(by_hand.model, plain_cli.datamodule.train_data, window_length=16, windows_per_batch=8,
                               steps=4, lr=0.01, regression_noise=by_hand.regression_noise)
    # (two fits of the same config in one process: equal to 1e-9 relative after some test orders of a full run, not
    # bit for bit; another refinement, or none, moves these by more than 1e-3)
    assert result.rmse_before == pytest.approx(module.refinement["rmse_before"], rel=1e-7)
    assert result.rmse_after == pytest.approx(module.refinement["rmse_after"], rel=1e-7)
    moved = 0
    for key, value in by_hand.state_dict().items():
        torch.testing.assert_close(saved[key], value, rtol=1e-6, atol=1e-10, msg=key)
        moved += not torch.equal(unrefined[key], value)
    assert moved >= 3  # q(v)'s mean, its factor and the learnable entries / noise moved


def test_the_refine_block_is_checked_before_any_data_are_read():
    with pytest.raises(ConfigError, match="model.refine.steps: must be an int >= 1"):
        VariationalPHSLightningModule(SPEC, recipe="paper", refine={"steps": 0})
    with pytest.raises(ConfigError, match=r"model.refine: unknown setting\(s\) \['window'\]"):
        VariationalPHSLightningModule(SPEC, recipe="paper", refine={"window": 8})
    with pytest.raises(ConfigError, match="model.refine.lr: must be a positive number"):
        ExactPHSLightningModule(SPEC, recipe="paper", refine={"lr": 0})
    with pytest.raises(ConfigError, match="model.recipe: paper"):
        VariationalPHSLightningModule(SPEC, refine={"steps": 3})
