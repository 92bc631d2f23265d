"""``phs-torch identify`` (the robust identification from a config) and ``rollout`` / ``simulate`` of its file:
the magnet's damping learned from the shipped config, the file read back exactly, the commands' trajectories
equal to the library's, and bad configs refused with one line naming the option."""

from __future__ import annotations

import contextlib
import io
import json
import re

import numpy as np
import pytest
import torch

from phs_torch.cli.integration import inspect_checkpoint
from phs_torch.cli.overlay import read_overlay
from phs_torch.dynamics import RecordedInput
from phs_torch.lightning import load_identification
from phs_torch.trajectories import write_trajectory_file
from cli_helpers import pendulum_arrays, run_cli

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("identify")
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        ident = run_cli(["identify", "--config", "magnet_identify", "--out", str(tmp / "magnet.ckpt"), "--num_threads", "1"])
    (tmp / "printed.txt").write_text(printed.getvalue())
    return tmp, ident


def test_identify_prints_a_line_per_stage_while_it_fits(identified):
    """As ``fit``, ``identify`` says what it is doing: one line per stage of the recipe, in order, with its seconds,
    before the learned entries; the final fit's evaluation count and loss are the identification's own."""
    tmp, ident = identified
    lines = (tmp / "printed.txt").read_text().splitlines()
    stages = [line for line in lines if re.fullmatch(r"\[phs_torch\] .* \(\d+\.\d s\)", line)]
    assert [s.split(":")[0] for s in stages] == [
        "[phs_torch] derivatives and their error model", "[phs_torch] start of the learnable entries",
        f"[phs_torch] coarse fit on {min(150, ident.estimate.x.shape[0])} points", "[phs_torch] marginal-likelihood fit on all "
        f"{ident.estimate.x.shape[0]} points"], lines
    assert f"loss {ident.info['loss']:.6g}" in stages[-1]
    assert lines.index(stages[0]) > 0 and lines.index(stages[-1]) < next(i for i, l in enumerate(lines) if l.startswith("learned"))


def test_identify_learns_the_magnet_damping_and_writes_its_file(identified):
    tmp, ident = identified
    summary = json.loads((tmp / "magnet.json").read_text())
    r, se = summary["entries"]["R[2,2]"]["value"], summary["entries"]["R[2,2]"]["standard_error"]
    assert r == pytest.approx(0.1, rel=0.05) and 0 < se < 0.01 and summary["warnings"] == []
    loaded = load_identification(tmp / "magnet.ckpt")  # the structure from the saved spec
    assert float(loaded.structure.dissipation()[1, 1].detach()) == r == float(ident.structure.dissipation()[1, 1].detach())
    x = torch.tensor([[1.0, 0.5], [-2.0, 0.1]], dtype=torch.float64)
    assert torch.equal(loaded.hamiltonian(x), ident.hamiltonian(x))


def test_rollout_and_simulate_integrate_an_identification(identified):
    tmp, _ = identified
    ident = load_identification(tmp / "magnet.ckpt")
    run_cli(["rollout", "--ckpt_path", str(tmp / "magnet.ckpt"), "--x0", "[-3, 0]", "--t_end", "6", "--dt", "0.1",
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
    t_train, x_train = read_overlay("training", 0, inspect_checkpoint(str(tmp / "magnet.ckpt")))
    assert torch.equal(torch.as_tensor(x_train), ident.estimate.x) and len(t_train) == 501
    tt = np.linspace(0.0, 8.0, 81)
    np.savez(tmp / "signal.npz", t=tt, u=(0.1 * np.sin(tt))[:, None], x0=np.array([-3.0, 0.0]))
    run_cli(["simulate", "--ckpt_path", str(tmp / "magnet.ckpt"), "--input", str(tmp / "signal.npz"), "--out",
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


@pytest.mark.parametrize("args, message", [
    (["--options", "{bogus: 1}"], "options: unknown identify() option(s) ['bogus']"),
    (["--options", "{time_kernel: bogus}"], "options: `time_kernel` must be"),
    (["--structure", "{n: 3, R: {diagonal: [0, 0, 1], learnable: true}}"], "structure.n: 3, but the states"),
    (["--structure", "{n: 2, J: [[0, 1], [-1, 0]], R: {diagonal: [0, 1], learnable: true}}"], "structure.G: the structure has m = 0"),
    (["--structure", "{n: 2, J: [[0, 1], [1, 0]]}"], "structure.J"),
    (["--out", "x.pt"], "out: must end in .ckpt"),
    (["--data.source", "nonesuch"], "data.source"),
])
def test_bad_identify_configs_give_one_line(args, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        run_cli(["identify", "--config", "magnet_identify", "--data.source_options", "{num_points: 21}", *args])
    err = capsys.readouterr().err
    assert info.value.code == 2 and message in err and "Traceback" not in err, err
    assert not list(tmp_path.iterdir())  # nothing written


def test_an_identification_without_sample_paths_says_so(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    run_cli(["identify", "--config", "magnet_identify", "--data.source_options", "{num_points: 101}",
             "--options", "{hamiltonian_kernel: matern52, max_iter: 5}", "--out", "m.ckpt"])
    with pytest.raises(SystemExit) as info:
        run_cli(["rollout", "--ckpt_path", "m.ckpt", "--x0", "[-3, 0]", "--t_end", "2", "--num_samples", "4", "--out", "r.npz"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "num_samples: m.ckpt has a matern52 prior on H" in err and "Traceback" not in err, err


def test_identify_a_users_own_file(tmp_path, monkeypatch):
    """Two trajectories of a damped, driven pendulum (a system the library does not know) from an .npz."""
    monkeypatch.chdir(tmp_path)
    write_trajectory_file(tmp_path / "pendulum.npz", pendulum_arrays())
    spec = "{n: 2, J: [[0, 1], [-1, 0]], R: {diagonal: [0, 1.0], learnable: [false, true]}, G: [[0], [1]]}"
    run_cli(["identify", "--structure", spec, "--data.path", "pendulum.npz", "--out", "pendulum.ckpt"])
    summary = json.loads((tmp_path / "pendulum.json").read_text())
    r, se = summary["entries"]["R[2,2]"]["value"], summary["entries"]["R[2,2]"]["standard_error"]
    assert abs(r - 0.3) < max(3 * se, 0.03) and summary["source"] == "pendulum.npz"
    assert load_identification("pendulum.ckpt").estimate.num_trajectories == 2


def test_the_summary_keeps_the_entries_when_their_standard_errors_fail(identified, monkeypatch):
    from phs_torch.cli.identify import _lines, _report
    from phs_torch.training import Identification

    ident = load_identification(identified[0] / "magnet.ckpt")
    r = float(ident.structure.dissipation()[1, 1].detach())

    def fail(self):
        raise ValueError("the Hessian is not positive definite")

    monkeypatch.setattr(Identification, "entry_standard_errors", fail)
    report = _report(ident, "magnet", 1.0)
    assert report["entries"] == {"R[2,2]": {"value": r, "standard_error": None}}
    assert report["warnings"][-1].startswith("no standard errors: the Hessian") and f"R[2,2] = {r:.6g}" in _lines(report)[1]


def test_identify_uses_the_measured_derivatives_of_a_file(tmp_path, monkeypatch, capsys):
    """The pendulum file with exact derivatives at its (noisy) states: the damping comes out to 1 %."""
    monkeypatch.chdir(tmp_path)
    arrays = pendulum_arrays()
    q, p, u = arrays["x"][:, 0], arrays["x"][:, 1], arrays["u"][:, 0]
    arrays["dx"] = np.stack([p, -9.81 * np.sin(q) - 0.3 * p + u], 1)
    write_trajectory_file(tmp_path / "measured.npz", arrays)
    spec = "{n: 2, J: [[0, 1], [-1, 0]], R: {diagonal: [0, 1.0], learnable: [false, true]}, G: [[0], [1]]}"
    run_cli(["identify", "--structure", spec, "--data.path", "measured.npz", "--out", "m.ckpt"])
    assert "using the measured derivatives dx (exact: no dx_var)" in capsys.readouterr().out
    r = json.loads((tmp_path / "m.json").read_text())["entries"]["R[2,2]"]["value"]
    assert r == pytest.approx(0.3, rel=0.01)
    assert load_identification("m.ckpt").estimate.hyperparameters == [{}, {}]  # no time-GP
    run_cli(["identify", "--structure", spec, "--data.path", "measured.npz", "--data.derivatives", "estimate",
             "--out", "e.ckpt"])
    assert all(load_identification("e.ckpt").estimate.hyperparameters)  # the time-GP's
