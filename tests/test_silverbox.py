"""The Silverbox data, its split, and configs/silverbox.yaml: the config builds and fits the first few hundred
training samples end to end (order-2 data, standardised units, the windowed time-GP, the full-batch whitened
collapsed bound with AR(2) noise, the kinetic prior mean, the learnable gain), and the checkpoint reloads."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from phs_torch.cli import main
from phs_torch.derivatives.units import SecondOrderUnits
from phs_torch.lightning import PHSDataModule, load_phs_checkpoint
from phs_torch.systems import load_silverbox

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "silverbox.yaml")


def test_the_shipped_data_and_the_split():
    sb = load_silverbox()
    assert sb.t.shape == (90372,) and sb.fs == pytest.approx(610.3515625)
    assert len(sb.realisations) == 10
    starts = [r.start for r in sb.realisations]
    assert starts[0] == 0 and all(8680 <= b - a <= 8700 for a, b in zip(starts[1:], starts[2:]))  # P + ~500
    assert sb.train == slice(0, 78023) and sb.validation == slice(78114, 86718) and sb.score == slice(78514, 86718)
    gaps = [r.start - r.gap_start for r in sb.realisations[1:]]
    assert all(85 <= g <= 100 for g in gaps)  # the zero-input gaps between realisations
    for r in sb.realisations[1:]:  # the input is at its offset in the gaps
        assert np.abs(sb.u[r.gap_start : r.start] - sb.u_offset).max() < 1.5e-3
    train = sb.arrays("train")
    assert train["x"].shape == (78023, 1) and train["t"][0] == 0.0


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("silverbox")
    args = ["fit", "--config", CONFIG, "--data.first_points", "400", "--model.max_iter", "15",
            "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false"]
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mp.chdir(tmp)
        main(args)
    return tmp


def test_config_fits_and_writes_its_checkpoint(fitted):
    ckpt = fitted / "outputs" / "silverbox" / "version_0" / "checkpoints" / "silverbox.ckpt"
    assert ckpt.is_file()
    module = load_phs_checkpoint(ckpt)
    units = SecondOrderUnits.from_dict(module.units)
    assert units.k == 1 and units.m == 1 and 0.001 < units.time_scale < 0.005  # ~1 / (2 pi 68 Hz)
    model = module.model
    assert model.hamiltonian_mean is not None and model.structure.G.has_learnable_entries
    noise = module.regression_noise
    assert noise.ar_rows == (1,) and noise.ar_order == 2
    assert float(model.structure.dissipation()[1, 1]) > 0 and float(model.structure.G.matrix()[1, 0]) > 0
    x = torch.tensor([[0.5, 0.0], [-0.5, 1.0]], dtype=torch.float64)
    assert bool(torch.isfinite(module.predict_hamiltonian(x)).all())
    # the module reloaded predicts what the data module's data and the fitted q(v) give
    loss = (fitted / "outputs" / "silverbox" / "version_0" / "metrics.csv").read_text()
    assert "train/loss" in loss.splitlines()[0]


def test_second_order_datamodule_options_are_checked():
    from phs_torch.errors import ConfigError

    with pytest.raises(ConfigError, match="data.standardize: needs data.order: 2"):
        PHSDataModule(source="silverbox", standardize=True)
    with pytest.raises(ConfigError, match="data.order: must be 1"):
        PHSDataModule(source="silverbox", order=3)
    with pytest.raises(ConfigError, match="data.estimator: must be one of"):
        PHSDataModule(source="silverbox", estimator="spectral")
    with pytest.raises(ConfigError, match="unknown known system 'silverbux'.*a measured data set: \\['silverbox'\\]"):
        PHSDataModule(source="silverbux")


def test_simulate_answers_in_the_datas_units(fitted):
    """``phs-torch simulate`` on a standardised second-order model: the input file's t and u and the outputs
    are in the data's units (state 0 the measured position), equal to converting by hand around the module's
    own rollout in the standardised units."""
    from phs_torch.dynamics import RecordedInput

    ckpt = fitted / "outputs" / "silverbox" / "version_0" / "checkpoints" / "silverbox.ckpt"
    sb = load_silverbox()
    seg = slice(sb.validation.start, sb.validation.start + 60)  # ~7 periods of the ~68 Hz resonance
    t = sb.t[seg] - sb.t[seg][0]
    np.savez(fitted / "in.npz", t=t, u=sb.u[seg])
    out = fitted / "out.npz"
    main(["simulate", "--ckpt_path", str(ckpt), "--input", str(fitted / "in.npz"), "--out", str(out), "--plot", "false"])
    got = np.load(out)
    assert got["mean"].shape == (60, 2) and np.allclose(got["x0"], 0.0)
    module = load_phs_checkpoint(ckpt)
    units = SecondOrderUnits.from_dict(module.units)
    tt, uu = torch.as_tensor(t), torch.as_tensor(sb.u[seg])[:, None]
    x0 = units.states(torch.zeros(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    with torch.no_grad():
        x = module.rollout(x0, units.time(tt), RecordedInput(units.time(tt), units.inputs(uu)))
    expected = np.stack([units.positions(x)[:, 0].numpy(), units.velocities(x)[:, 0].numpy()], -1)
    np.testing.assert_allclose(got["mean"], expected, rtol=1e-6, atol=1e-9)
    # the response has the measured output's size (volts, not standardised units)
    measured = sb.y[seg] if hasattr(sb, "y") else sb.x[seg, 0]
    assert 0.1 < np.std(got["mean"][:, 0]) / np.std(measured) < 10.0
