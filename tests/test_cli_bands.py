"""What the bands of ``rollout`` / ``simulate`` carry: for a model with a learned equation error
(``model.regression_noise``) the H samples are rolled out with draws of it as process noise by default (equal to
``sample_rollout(..., process_noise=noise.sample(T, S))`` by hand, as docs/silverbox.md does), the band says so,
and ``--process_noise false`` leaves it out."""

from __future__ import annotations

import warnings

import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from phs_torch import prepare_data
from phs_torch.bands import sample_rollout
from phs_torch.cli.integration import integrate
from phs_torch.lightning import VariationalPHSLightningModule
from phs_torch.systems import magnet_data
from cli_helpers import run_cli

torch.set_num_threads(1)

SPEC = {"n": 2, "J": [[0, 1], [-1, 0]], "R": {"diagonal": [0, 1.0], "learnable": [False, True]}, "G": [[0], [1]]}
SOLVER = {"method": "rk4", "options": {"step_size": 0.05}}


@pytest.fixture(scope="module")
def noisy_module(tmp_path_factory):
    """A small sparse model with an AR(2) equation error on state 2 (its innovation variance set large, so that the
    process noise shows in the band), and its checkpoint."""
    data = magnet_data(num_points=41)
    prepared = prepare_data(torch.as_tensor(data["t"]), torch.as_tensor(data["x"]), u=torch.as_tensor(data["u"]))
    module = VariationalPHSLightningModule(SPEC, recipe="paper", num_inducing=8, fit_mode="collapsed", max_iter=5,
                                           regression_noise={"ar_rows": [1], "ar_order": 2}, warm_start_points=None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        module.attach(prepared)
    noise = module.regression_noise
    with torch.no_grad():
        noise.raw_variance.copy_(noise.raw_variance_constraint.inverse_transform(torch.tensor([1e-8, 4.0], dtype=torch.float64)))
    trainer = pl.Trainer(max_epochs=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False)
    trainer.strategy.connect(module)
    path = tmp_path_factory.mktemp("noisy") / "noisy.ckpt"
    trainer.save_checkpoint(path)
    return module, path


def test_the_band_carries_the_learned_equation_error_by_default(noisy_module):
    module, _ = noisy_module
    x0, t = torch.tensor([1.0, 0.0], dtype=torch.float64), torch.linspace(0.0, 2.0, 21, dtype=torch.float64)
    with_noise = integrate(module, x0, t, None, num_samples=16, seed=3, level=0.9, sample_options={}, solver=SOLVER,
                           progress=False)
    without = integrate(module, x0, t, None, num_samples=16, seed=3, level=0.9, sample_options={}, solver=SOLVER,
                        progress=False, process_noise=False)
    assert with_noise.band == "H samples + process noise (the learned equation error of state(s) [1, 2], AR(2) on state(s) [2])"
    assert without.band == "H samples (process noise off)"
    # by hand: the same H samples, the equation error's draws (seed + 1) as the forcing of sample_rollout
    paths = module.sample_hamiltonians(16, seed=3)
    forcing = module.regression_noise.sample(21, 16, torch.Generator().manual_seed(4))
    by_hand = sample_rollout(paths, x0, t, levels=(0.9,), energy=None, process_noise=forcing, **SOLVER)
    torch.testing.assert_close(with_noise.samples, by_hand.trajectories[:, :, 0], rtol=0, atol=1e-12)
    plain = sample_rollout(paths, x0, t, levels=(0.9,), energy=None, **SOLVER)
    torch.testing.assert_close(without.samples, plain.trajectories[:, :, 0], rtol=0, atol=1e-12)
    # a white forcing of variance 4 on dp/dt, held over 0.1 s steps: each sample's velocity walks away from its
    # noise-free twin by ~0.2 per step, ~0.9 after the 20 steps (std over the samples)
    drift = (with_noise.samples - without.samples)[-1, :, 1]
    assert 0.3 < float(drift.std()) < 3.0
    torch.testing.assert_close(with_noise.mean, without.mean, rtol=0, atol=0)  # the mean model has no process noise


def test_rollout_says_which_band_it_draws(noisy_module, tmp_path, capsys):
    _, ckpt = noisy_module
    common = ["rollout", "--ckpt_path", str(ckpt), "--x0", "[1, 0]", "--t_end", "1", "--dt", "0.1", "--num_samples", "4",
              "--method", "rk4", "--plot", "false", "--progress", "false"]
    run_cli([*common, "--out", str(tmp_path / "a.npz")])
    assert "[phs_torch] band: H samples + process noise (the learned equation error" in capsys.readouterr().out
    assert str(np.load(tmp_path / "a.npz")["band"]).startswith("H samples + process noise")
    run_cli([*common, "--out", str(tmp_path / "b.npz"), "--process_noise", "false"])
    assert "[phs_torch] band: H samples (process noise off)" in capsys.readouterr().out
    assert not np.array_equal(np.load(tmp_path / "a.npz")["samples"], np.load(tmp_path / "b.npz")["samples"])
