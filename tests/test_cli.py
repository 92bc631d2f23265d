"""The phs-torch command: fit from a config on a user's file, the run folder and what it holds, the fit
summary against the model's own numbers, resume into the same run, rollout outputs, known-system
metrics only for known systems, predict writing its predictions."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from phs_torch.dynamics import time_grid
from phs_torch.lightning import PHSDataModule, load_phs_checkpoint
from phs_torch.systems import magnet_oscillator
from cli_helpers import CONFIG, QUIET, fitted_run, magnet_file, main, run_checkpoint, run_cli, run_folder  # noqa: F401

torch.set_num_threads(1)


def test_fit_writes_one_run_folder_with_summary_and_checkpoint(fitted_run, magnet_file, capsys):
    folder = run_folder(fitted_run)
    ckpt = run_checkpoint(fitted_run)
    assert ckpt.is_file()
    assert sorted(p.name for p in folder.iterdir()) == [
        "checkpoints", "config.yaml", "hparams.yaml", "metrics.csv", "summary.json", "summary.txt"]
    assert not (folder / "known_system_metrics.json").exists()  # a file: no known-system metrics
    header = (folder / "metrics.csv").read_text().splitlines()[0]
    assert "train/loss" in header and "R_22" in header and "known/" not in header
    assert "data:\n  path: " + str(magnet_file) in (folder / "config.yaml").read_text()
    checkpoint = torch.load(ckpt, weights_only=True)
    assert checkpoint["hyper_parameters"]["structure"]["R"] == {"diagonal": [0, 1.0], "learnable": [False, True]}
    assert checkpoint["datamodule_hyper_parameters"]["path"] == str(magnet_file)
    # the summary's numbers are the model's
    module = load_phs_checkpoint(ckpt)
    summary = json.loads((folder / "summary.json").read_text())
    (entry,) = summary["entries"]
    assert entry["name"] == "R[2,2]" and entry["value"] == float(module.structure.dissipation()[1, 1].detach())
    assert 0 < entry["std_error"] < entry["value"]
    values = module.learned_values()
    assert summary["kernel"] == {"outputscale": values["outputscale"], "lengthscale x1": values["lengthscale_0"],
                                 "lengthscale x2": values["lengthscale_1"]}
    assert summary["fit"]["evaluations"] > 5 and summary["fit"]["converged"] is True
    assert summary["data"] == str(magnet_file) and summary["points"] == 101
    text = (folder / "summary.txt").read_text()
    assert f"{entry['value']:.6g}" in text and "R[2,2]" in text and "Std err: Laplace approximation" in text
    assert summary["fit"]["recipe"] == "robust" and "Recipe: the one recipe (as identify)" in text


def test_resume_continues_the_same_run_and_rollout(fitted_run, magnet_file, monkeypatch, capsys):
    monkeypatch.chdir(fitted_run)
    ckpt = run_checkpoint(fitted_run)
    before = torch.load(ckpt, weights_only=True)["global_step"]
    run_cli(["fit", "--config", CONFIG, "--data.path", str(magnet_file), "--ckpt_path", str(ckpt),
             "--trainer.max_epochs", "2", *QUIET])
    out = capsys.readouterr().out
    assert torch.load(ckpt, weights_only=True)["global_step"] == before + 1
    assert not run_folder(fitted_run, version=1).exists()  # the same run folder, no new version
    assert "phs_torch fit summary" in out and "known-system metrics skipped" in out
    assert (run_folder(fitted_run) / f"config_resumed_step{before}.yaml").is_file()
    rows = (run_folder(fitted_run) / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    epochs = [row.split(",")[header.index("epoch")] for row in rows[1:]]
    assert epochs.count("0") >= 1 and epochs.count("1") >= 1  # both epochs' rows in one log
    run_cli(["rollout", "--ckpt_path", str(ckpt), "--x0", "[-3, 0]", "--t_end", "5", "--dt", "0.01", "--out", "r.npz",
             "--progress", "false"])
    out = np.load(fitted_run / "r.npz")
    assert {"t", "mean", "lower", "upper", "samples"} <= set(out.files) and "truth" not in out.files
    assert out["t"].shape == (501,) and out["mean"].shape == (501, 2) and out["samples"].shape == (501, 0, 2)
    np.testing.assert_array_equal(out["mean"][0], [-3.0, 0.0])
    module = load_phs_checkpoint(ckpt)
    t = time_grid(5.0, 0.01)
    np.testing.assert_array_equal(out["t"], t.numpy())
    np.testing.assert_array_equal(out["mean"], module.rollout(torch.tensor([-3.0, 0.0], dtype=torch.float64), t).numpy())
    assert (fitted_run / "r.png").stat().st_size > 1000
    run_cli(["rollout", "--ckpt_path", str(ckpt), "--x0", "[[-3, 0], [2, 1]]", "--t_end", "1", "--u", "[0.1]",
             "--out", "r2.npz", "--plot", "false", "--progress", "false"])
    assert np.load(fitted_run / "r2.npz")["mean"].shape == (101, 2, 2) and not (fitted_run / "r2.png").exists()
    run_cli(["rollout", "--ckpt_path", str(ckpt), "--x0", "[-3, 0]", "--t_end", "2", "--num_samples", "8", "--seed", "1",
             "--level", "0.9", "--out", "r3.npz", "--plot", "false", "--progress", "false"])
    out = np.load(fitted_run / "r3.npz")
    assert out["samples"].shape == (201, 8, 2) and out["lower"].shape == (201, 2)
    assert (out["lower"] <= out["upper"]).all() and (out["upper"] - out["lower"])[-1].min() > 0
    np.testing.assert_allclose(out["samples"][0], np.tile([-3.0, 0.0], (8, 1)))
    np.testing.assert_allclose(out["lower"], np.quantile(out["samples"], 0.05, axis=1, method="weibull"), rtol=0, atol=1e-12)
    assert float(out["level"]) == 0.9


def test_known_system_metrics_for_simulated_data_and_when_asked(tmp_path, magnet_file, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    source = ["--data.source_options", "{num_points: 61, seed: 0}", "--model.init_args.max_iter", "30"]
    horizon = ["--known_system.t_end", "10"]  # (the case's 100 s: the same evaluation, 10x the solver's work)
    run_cli(["fit", "--config", CONFIG, *source, *horizon, *QUIET])
    out = capsys.readouterr().out
    metrics = json.loads((run_folder(tmp_path, "magnet_exact") / "known_system_metrics.json").read_text())
    assert metrics["system"] == "magnet" and {"R_22", "h_rmse", "trajectory_mse"} <= set(metrics)
    assert f"learned R[2,2] = {metrics['R_22']:.4f}   (true 0.1)" in out
    assert f"trajectory MSE    = {metrics['trajectory_mse']:.4f}   (x0 = [-3.0, 0.0], u = 0, 0..10 s)" in out
    # the MSE is the rollout's against the true system over 0..10 s
    module = load_phs_checkpoint(run_checkpoint(tmp_path, "magnet_exact"))
    t10 = time_grid(10.0, 0.01)
    x0 = torch.tensor([-3.0, 0.0], dtype=torch.float64)
    with torch.no_grad():
        mse = float((module.rollout(x0, t10) - magnet_oscillator().simulate(x0, t10)).pow(2).mean())
    assert metrics["trajectory_mse"] == pytest.approx(mse, rel=1e-6)
    # a file with the magnet's data, evaluated against the magnet because the user says so
    run_cli(["fit", "--config", CONFIG, "--data.path", str(magnet_file), "--known_system.system", "magnet",
             "--model.init_args.max_iter", "30", *horizon, *QUIET])
    assert (run_folder(tmp_path) / "known_system_metrics.json").is_file()
    # the rollout of a checkpoint of simulated data draws (and saves) the true system
    ckpt = run_checkpoint(tmp_path, "magnet_exact")
    run_cli(["rollout", "--ckpt_path", str(ckpt), "--x0", "[-3, 0]", "--t_end", "2", "--out", "k.npz", "--progress", "false"])
    out = np.load(tmp_path / "k.npz")
    t = time_grid(2.0, 0.01)
    np.testing.assert_array_equal(out["truth"], magnet_oscillator().simulate(torch.tensor([-3.0, 0.0]), t).numpy())


def test_the_next_command_after_fit_draws_a_band_over_the_training_data(fitted_run, magnet_file, monkeypatch, capsys):
    """The "next:" line ``fit`` prints is a command that runs as printed (here on a 2 s horizon) and gives a band of
    posterior samples with the training data drawn over it."""
    import shlex

    from phs_torch.cli.fit import NEXT_SAMPLES, next_command

    monkeypatch.chdir(fitted_run)
    ckpt = run_checkpoint(fitted_run)
    data = PHSDataModule(path=str(magnet_file))
    command = shlex.split(next_command(str(ckpt), data))
    assert command[:2] == ["phs-torch", "rollout"] and "--num_samples" in command and "--overlay" in command
    run_cli([*command[1:], "--t_end", "2", "--out", "next.npz", "--progress", "false"])
    out = np.load(fitted_run / "next.npz")
    assert out["samples"].shape == (201, NEXT_SAMPLES, 2) and (out["upper"] - out["lower"])[1:].min() > 0
    np.testing.assert_allclose(out["x0"], np.load(magnet_file)["x"][0].round(3))
    assert (fitted_run / "next.png").stat().st_size > 1000 and "band: H samples" in capsys.readouterr().out


def test_predict_writes_its_predictions(fitted_run, magnet_file, monkeypatch, capsys):
    monkeypatch.chdir(fitted_run)
    ckpt = run_checkpoint(fitted_run)
    run_cli(["predict", "--config", CONFIG, "--data.path", str(magnet_file), "--ckpt_path", str(ckpt), *QUIET])
    assert "predictions written to" in capsys.readouterr().out
    (path,) = (fitted_run / "lightning_logs" / "magnet_exact-magnet").glob("version_*/predictions.npz")
    out = np.load(path)
    module = load_phs_checkpoint(ckpt)
    x = torch.as_tensor(out["x"])
    assert x.shape == (101, 2) and out["dx_var"].shape == (101, 2) and out["H_var"].shape == (101,)
    np.testing.assert_allclose(out["H_mean"], module.predict_hamiltonian(x).detach().numpy(), rtol=1e-12, atol=1e-12)


def test_bad_data_file_via_python_m(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x0,x1\n0,1,2\n0.1,1,abc\n0.2,1,1\n")
    proc = subprocess.run(
        [sys.executable, "-m", "phs_torch", "fit", "--config", "magnet_exact", "--data.path", str(bad)],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert f"{bad}: column `x1`, line 3: not a number: 'abc'" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "lightning_logs").exists()


def test_a_users_own_model_checkpoint(tmp_path, monkeypatch):
    """A ModelCheckpoint in trainer.callbacks replaces the run's: without a dirpath it writes into the run
    folder; with a fixed dirpath outside it the command warns that runs may overwrite each other."""
    monkeypatch.chdir(tmp_path)
    extra = tmp_path / "mine.yaml"
    extra.write_text("trainer:\n  callbacks:\n    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
                     "      init_args: {filename: mine}\n")
    small = ["--data.source_options", "{num_points: 41}", "--model.init_args.max_iter", "10", "--known_system.system",
             "none", *QUIET]
    run_cli(["fit", "--config", CONFIG, "--config", str(extra), *small])
    assert [p.name for p in (run_folder(tmp_path, "magnet_exact") / "checkpoints").iterdir()] == ["mine.ckpt"]
    extra.write_text("trainer:\n  callbacks:\n    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
                     "      init_args: {dirpath: fixed, filename: mine}\n")
    with pytest.warns(UserWarning, match="outside the run folder .*other runs may overwrite its files"):
        main(["fit", "--config", CONFIG, "--config", str(extra), *small])
    assert (tmp_path / "fixed" / "mine.ckpt").is_file()
    assert not (run_folder(tmp_path, "magnet_exact", 1) / "checkpoints").exists()
