"""``phs-torch fit`` by the one recipe from the command line: its checkpoint is an identification (the magnet's
damping learned from the shipped config, read back exactly by ``load_identification``), ``rollout`` / ``simulate``
of it equal to the library's trajectories, identify()'s levers and measured derivatives from a user's file."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from phs_torch.cli.integration import inspect_checkpoint
from phs_torch.cli.overlay import read_overlay
from phs_torch.dynamics import RecordedInput
from phs_torch.lightning import load_identification
from phs_torch.trajectories import write_trajectory_file
from cli_helpers import QUIET, pendulum_arrays, run_checkpoint, run_cli, run_folder

torch.set_num_threads(1)

SPEC = "{n: 2, J: [[0, 1], [-1, 0]], R: {diagonal: [0, 1.0], learnable: [false, true]}, G: [[0], [1]]}"


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """``phs-torch fit --config magnet_exact``: the paper's magnet data set (501 points), the one recipe."""
    tmp = tmp_path_factory.mktemp("one_recipe")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp)
        run_cli(["fit", "--config", "magnet_exact", "--num_threads", "1", *QUIET])
    return tmp, run_checkpoint(tmp, "magnet_exact")


def test_the_fit_learns_the_magnet_damping_and_its_checkpoint_is_an_identification(identified):
    tmp, ckpt = identified
    summary = json.loads((run_folder(tmp, "magnet_exact") / "summary.json").read_text())
    (entry,) = summary["entries"]
    assert entry["name"] == "R[2,2]" and not summary["warnings"]
    r, se = entry["value"], entry["std_error"]
    assert r == pytest.approx(0.1, rel=0.05) and 0 < se < 0.01
    loaded = load_identification(ckpt)  # the structure from the saved spec
    assert float(loaded.structure.dissipation()[1, 1].detach()) == pytest.approx(r, rel=1e-12)
    assert loaded.estimate.x.shape == (501, 2) and loaded.info["options"]["recipe"] == "robust"
    (value, error), = loaded.entry_standard_errors().values()
    assert value == pytest.approx(r, rel=1e-12) and error == pytest.approx(se, rel=1e-6)


def test_rollout_and_simulate_integrate_the_identification(identified):
    tmp, ckpt = identified
    ident = load_identification(ckpt)
    run_cli(["rollout", "--ckpt_path", str(ckpt), "--x0", "[-3, 0]", "--t_end", "6", "--dt", "0.1",
             "--num_samples", "40", "--out", str(tmp / "r.npz"), "--plot", "false", "--progress", "false"])
    out = np.load(tmp / "r.npz")
    t = torch.as_tensor(out["t"])
    mean = ident.rollout(torch.tensor([-3.0, 0.0], dtype=torch.float64), t, method="dopri5", rtol=1e-7, atol=1e-9)
    # (the command integrates the checkpoint's module at the library's rollout tolerances, rtol 1e-7: two solves
    # may take different steps in the last bits, agreement to 1e-6; a model other than the file's moves the
    # trajectory by more than 1e-3)
    assert np.allclose(out["mean"], mean.numpy(), rtol=0, atol=1e-6) and out["samples"].shape == (61, 40, 2)
    assert "truth" in out and ((out["truth"] >= out["lower"]) & (out["truth"] <= out["upper"])).mean() > 0.8
    # the checkpoint records its data's origin: --overlay training reads the config's data set again
    t_train, x_train = read_overlay("training", 0, inspect_checkpoint(str(ckpt)))
    assert torch.equal(torch.as_tensor(x_train), ident.estimate.x) and len(t_train) == 501
    tt = np.linspace(0.0, 8.0, 81)
    np.savez(tmp / "signal.npz", t=tt, u=(0.1 * np.sin(tt))[:, None], x0=np.array([-3.0, 0.0]))
    run_cli(["simulate", "--ckpt_path", str(ckpt), "--input", str(tmp / "signal.npz"), "--out",
             str(tmp / "s.npz"), "--plot", "false", "--progress", "false", "--rtol", "1e-10", "--atol", "1e-12"])
    sim = np.load(tmp / "s.npz")
    u = RecordedInput(torch.as_tensor(tt), torch.as_tensor(0.1 * np.sin(tt))[:, None])
    expected = ident.rollout(torch.tensor([-3.0, 0.0], dtype=torch.float64), torch.as_tensor(tt), u, method="dopri5",
                             rtol=1e-10, atol=1e-12)
    # (tight tolerances: the adaptive steps may differ in the last bits between two processes' states; a wrong
    # input signal, or another interpolation of it, moves the response by more than 1e-4)
    assert np.allclose(sim["mean"], expected.numpy(), rtol=0, atol=1e-7) and "truth" in sim
    linear = ident.rollout(torch.tensor([-3.0, 0.0], dtype=torch.float64), torch.as_tensor(tt),
                           RecordedInput(torch.as_tensor(tt), torch.as_tensor(0.1 * np.sin(tt))[:, None], "linear"),
                           method="dopri5", rtol=1e-10, atol=1e-12)
    assert np.abs(sim["mean"] - linear.numpy()).max() > 1e-5


def test_a_fit_without_sample_paths_says_so(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    run_cli(["fit", "--config", "magnet_exact", "--data.source_options", "{num_points: 101}", *QUIET,
             "--model.init_args.hamiltonian_kernel", "matern52", "--model.init_args.max_iter", "5"])
    ckpt = run_checkpoint(tmp_path, "magnet_exact")
    with pytest.raises(SystemExit) as info:
        run_cli(["rollout", "--ckpt_path", str(ckpt), "--x0", "[-3, 0]", "--t_end", "2", "--num_samples", "4",
                 "--out", "r.npz"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "has a matern52 prior on H" in err and "Traceback" not in err, err


def test_a_basis_prior_from_the_command_line(tmp_path, monkeypatch):
    """identify()'s basis prior as fit options: the checkpoint's model is conditioned on the basis weights."""
    monkeypatch.chdir(tmp_path)
    run_cli(["fit", "--config", "magnet_exact", "--data.source_options", "{num_points: 101}", *QUIET,
             "--model.init_args.basis_degree", "4"])
    ident = load_identification(run_checkpoint(tmp_path, "magnet_exact"))
    assert type(ident.model.hamiltonian_mean).__name__ == "PolynomialMean" and ident.info["basis_variances"]
    assert float(ident.structure.dissipation()[1, 1].detach()) == pytest.approx(0.1, rel=0.3)


def test_fit_a_users_own_file(tmp_path, monkeypatch):
    """Two trajectories of a damped, driven pendulum (a system the library does not know) from an .npz."""
    monkeypatch.chdir(tmp_path)
    write_trajectory_file(tmp_path / "pendulum.npz", pendulum_arrays())
    run_cli(["fit", "--config", "magnet_exact", "--model.init_args.structure", SPEC, "--data.path", "pendulum.npz",
             *QUIET])
    ident = load_identification(run_checkpoint(tmp_path, "magnet_exact-pendulum"))
    (r, se), = ident.entry_standard_errors().values()
    assert abs(r - 0.3) < max(3 * se, 0.03) and ident.estimate.num_trajectories == 2


def test_fit_uses_the_measured_derivatives_of_a_file(tmp_path, monkeypatch):
    """The pendulum file with exact derivatives at its (noisy) states: the damping comes out to 1 %."""
    monkeypatch.chdir(tmp_path)
    arrays = pendulum_arrays()
    q, p, u = arrays["x"][:, 0], arrays["x"][:, 1], arrays["u"][:, 0]
    arrays["dx"] = np.stack([p, -9.81 * np.sin(q) - 0.3 * p + u], 1)
    write_trajectory_file(tmp_path / "measured.npz", arrays)
    run_cli(["fit", "--config", "magnet_exact", "--data.path", "measured.npz", *QUIET])
    ident = load_identification(run_checkpoint(tmp_path, "magnet_exact-measured"))
    assert float(ident.structure.dissipation()[1, 1].detach()) == pytest.approx(0.3, rel=0.01)
    assert ident.estimate.hyperparameters == [{}, {}]  # no time-GP
    run_cli(["fit", "--config", "magnet_exact", "--data.path", "measured.npz", "--data.derivatives", "estimate",
             "--run_name", "estimated", *QUIET])
    assert all(load_identification(run_checkpoint(tmp_path, "estimated")).estimate.hyperparameters)  # the time-GP's
