"""``phs-torch simulate``: the response to a recorded input, against ``module.rollout`` with the same
``RecordedInput`` built directly; shapes, bands from samples, x0 from the file or the option, m = 0."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from phs_torch.dynamics import RecordedInput
from phs_torch.lightning import load_phs_checkpoint
from phs_torch.trajectories import write_trajectory_file
from cli_helpers import fitted_run, magnet_file, pendulum_arrays, run_checkpoint, run_cli  # noqa: F401

torch.set_num_threads(1)

T = np.linspace(0.0, 4.0, 41)
U = 0.3 * np.sign(np.sin(1.5 * T))


@pytest.mark.parametrize("interpolation", ["zoh", "linear", "cubic"])
def test_simulate_mean_is_the_module_rollout_with_the_recorded_input(fitted_run, tmp_path, interpolation):
    ckpt = run_checkpoint(fitted_run)
    np.savez(tmp_path / "in.npz", t=T, u=U, x0=np.array([1.0, -0.5]))
    run_cli(["simulate", "--ckpt_path", str(ckpt), "--input", str(tmp_path / "in.npz"), "--interpolation", interpolation,
             "--out", str(tmp_path / "out.npz"), "--progress", "false"])
    out = np.load(tmp_path / "out.npz")
    assert set(out.files) >= {"t", "mean", "lower", "upper", "samples"} and "truth" not in out.files
    assert out["t"].shape == (41,) and out["mean"].shape == (41, 2) and out["samples"].shape == (41, 0, 2)
    np.testing.assert_array_equal(out["t"], T)
    np.testing.assert_array_equal(out["lower"], out["mean"])  # S = 0: the band is the mean
    np.testing.assert_array_equal(out["upper"], out["mean"])
    module = load_phs_checkpoint(ckpt)
    recorded = RecordedInput(torch.as_tensor(T), torch.as_tensor(U), interpolation=interpolation)
    expected = module.rollout(torch.tensor([1.0, -0.5], dtype=torch.float64), torch.as_tensor(T), recorded)
    np.testing.assert_array_equal(out["mean"], expected.numpy())
    assert str(out["interpolation"]) == interpolation and (tmp_path / "out.png").stat().st_size > 1000
    # the input matters: the unforced response differs
    free = module.rollout(torch.tensor([1.0, -0.5], dtype=torch.float64), torch.as_tensor(T))
    assert float((free - expected).abs().max()) > 1e-3


def test_a_fixed_step_solver_takes_steps_per_sample(fitted_run, tmp_path, capsys):
    """--steps_per_sample K: RK4 at K steps between two samples. Against an accurate adaptive solve its error falls
    like K^-4 (RK4's order) from that of one step a sample; an adaptive solver refuses the option by name."""
    ckpt = run_checkpoint(fitted_run)
    t = np.linspace(0.0, 8.0, 9)  # a coarse grid: one second a sample
    np.savez(tmp_path / "in.npz", t=t, u=0.3 * np.sin(1.5 * t), x0=np.array([1.0, -0.5]))
    errors = {}
    module = load_phs_checkpoint(ckpt)
    recorded = RecordedInput(torch.as_tensor(t), torch.as_tensor(0.3 * np.sin(1.5 * t)))
    accurate = module.rollout(torch.tensor([1.0, -0.5], dtype=torch.float64), torch.as_tensor(t), recorded,
                              rtol=1e-11, atol=1e-13).numpy()
    for k in (1, 4):
        run_cli(["simulate", "--ckpt_path", str(ckpt), "--input", str(tmp_path / "in.npz"), "--method", "rk4",
                 "--steps_per_sample", str(k), "--out", str(tmp_path / f"rk4_{k}.npz"), "--progress", "false",
                 "--plot", "false"])
        errors[k] = float(np.abs(np.load(tmp_path / f"rk4_{k}.npz")["mean"] - accurate).max())
    assert errors[4] < errors[1] / 30, errors
    with pytest.raises(SystemExit) as info:
        run_cli(["simulate", "--ckpt_path", str(ckpt), "--input", str(tmp_path / "in.npz"), "--steps_per_sample", "4",
                 "--out", str(tmp_path / "x.npz")])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "steps_per_sample: applies to the fixed-step solvers" in err and "dopri5" in err


def test_simulate_samples_default_x0_and_option_x0(fitted_run, tmp_path):
    ckpt = run_checkpoint(fitted_run)
    np.savez(tmp_path / "in.npz", t=T, u=U[:, None])  # (T, m) and no x0: the state at rest
    run_cli(["simulate", "--ckpt_path", str(ckpt), "--input", str(tmp_path / "in.npz"), "--num_samples", "6", "--seed", "2",
             "--out", str(tmp_path / "s.npz"), "--plot", "false", "--progress", "false"])
    out = np.load(tmp_path / "s.npz")
    assert out["samples"].shape == (41, 6, 2) and out["lower"].shape == (41, 2)  # (T, S, n), as rollout's
    np.testing.assert_array_equal(out["x0"], [0.0, 0.0])
    np.testing.assert_array_equal(out["samples"][0], np.zeros((6, 2)))
    np.testing.assert_allclose(out["lower"], np.quantile(out["samples"], 0.025, axis=1, method="weibull"), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["upper"], np.quantile(out["samples"], 0.975, axis=1, method="weibull"), rtol=0, atol=1e-12)
    assert (out["upper"] - out["lower"])[-1].min() > 0
    # the default interpolation is RecordedInput's own
    module = load_phs_checkpoint(ckpt)
    recorded = RecordedInput(torch.as_tensor(T), torch.as_tensor(U))
    np.testing.assert_array_equal(out["mean"], module.rollout(torch.zeros(2, dtype=torch.float64), torch.as_tensor(T),
                                                              recorded).numpy())
    # --x0 overrides the file's x0
    np.savez(tmp_path / "in2.npz", t=T, u=U, x0=np.array([3.0, 3.0]))
    run_cli(["simulate", "--ckpt_path", str(ckpt), "--input", str(tmp_path / "in2.npz"), "--x0", "[0.5, 0.25]",
             "--out", str(tmp_path / "o.npz"), "--plot", "false", "--progress", "false"])
    np.testing.assert_array_equal(np.load(tmp_path / "o.npz")["mean"][0], [0.5, 0.25])


def test_simulate_a_model_without_input(tmp_path, monkeypatch):
    """A model without G (autonomous data) takes an input file with t only, and refuses one with u."""
    monkeypatch.chdir(tmp_path)
    arrays = pendulum_arrays(num_points=41, t_end=4.0)
    write_trajectory_file(tmp_path / "free.npz", {k: arrays[k] for k in ("t", "x", "trajectory")})
    spec = "{n: 2, J: [[0, 1], [-1, 0]], R: {diagonal: [0, 1.0], learnable: [false, true]}}"
    run_cli(["fit", "--config", "magnet_exact", "--model.init_args.structure", spec, "--model.init_args.max_iter", "20",
             "--data.path", "free.npz", "--run_name", "free", "--trainer.enable_progress_bar", "false"])
    ckpt = tmp_path / "lightning_logs" / "free" / "version_0" / "checkpoints" / "free.ckpt"
    np.savez(tmp_path / "t.npz", t=T)
    run_cli(["simulate", "--ckpt_path", str(ckpt), "--input", "t.npz", "--x0", "[1, 0]", "--out", "response.npz",
             "--plot", "false", "--progress", "false"])
    out = np.load(tmp_path / "response.npz")
    module = load_phs_checkpoint(ckpt)
    np.testing.assert_array_equal(out["mean"], module.rollout(torch.tensor([1.0, 0.0], dtype=torch.float64),
                                                              torch.as_tensor(T)).numpy())
    assert "truth" not in out.files and str(out["interpolation"]) == "none"
    np.savez(tmp_path / "tu.npz", t=T, u=U)
    with pytest.raises(SystemExit):
        run_cli(["simulate", "--ckpt_path", str(ckpt), "--input", "tu.npz", "--out", "x.npz"])


def test_an_input_far_outside_the_training_inputs_is_flagged(fitted_run, magnet_file, tmp_path, capsys):
    """A recorded input 1e8 x the training inputs' amplitude (or a constant ``--u`` far outside them) is simulated
    with a warning naming the input and the training range, repeated after the output line and kept in the .npz;
    an input inside the range gives none."""
    from phs_torch.cli.simulate import simulate_checkpoint

    ckpt = run_checkpoint(fitted_run)
    train_u = np.load(magnet_file)["u"]
    low, high = float(train_u.min()), float(train_u.max())
    np.savez(tmp_path / "huge.npz", t=T, u=1e8 * U)
    with pytest.warns(UserWarning, match=rf"input {tmp_path / 'huge.npz'}: input u1 reaches 3e\+07 in magnitude, .* x the "
                      rf"half-width of the training inputs' range \[{low:.4g}, {high:.4g}\] from its centre: there the "
                      "response is the GP prior's extrapolation"):
        out = simulate_checkpoint(str(ckpt), str(tmp_path / "huge.npz"), method="rk4")
    assert "input u1 reaches" in str(out["input_warning"])
    run_cli(["simulate", "--ckpt_path", str(ckpt), "--input", str(tmp_path / "huge.npz"), "--method", "rk4",
             "--out", str(tmp_path / "huge_out.npz"), "--plot", "false", "--progress", "false"])
    printed = capsys.readouterr().out.splitlines()
    assert printed[-2].startswith("[phs_torch] simulation written to") and printed[-1].startswith("[phs_torch] warning: input")
    assert "input u1 reaches" in str(np.load(tmp_path / "huge_out.npz")["input_warning"])
    # inside the training inputs' range (scaled to 90 % of it about its centre): no warning
    centre, half = (low + high) / 2, (high - low) / 2
    np.savez(tmp_path / "inside.npz", t=T, u=centre + 0.9 * half * np.sin(2.0 * T))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        out = simulate_checkpoint(str(ckpt), str(tmp_path / "inside.npz"), method="rk4")
    assert str(out["input_warning"]) == ""
    # rollout's constant input: the same check
    from phs_torch.cli.rollout import rollout_checkpoint

    with pytest.warns(UserWarning, match=r"u: input u1 reaches 5e\+06 in magnitude"):
        out = rollout_checkpoint(str(ckpt), [1.0, 0.0], t_end=0.2, dt=0.1, u=[5e6], method="rk4")
    assert "input u1" in str(out["input_warning"])


def test_compose_writes_samples_time_first_as_rollout_and_simulate(tmp_path):
    """One sample-array convention: ``compose``'s samples are ``(T, S, n)`` as ``rollout``'s, ``simulate``'s and
    ``sample_rollout``'s, the band their quantiles over axis 1."""
    import yaml

    from phs_torch.cli.compose import main as compose

    spec = {"parts": [{"name": "motor", "known": "phs_torch.systems.motor_load:motor", "ports": ["voltage", "shaft"]},
                      {"name": "load", "known": "phs_torch.systems.motor_load:torsion_load", "ports": ["drive"]}],
            "connections": [{"feedback": ["motor.shaft", "load.drive"]}],
            "input": {"multisine": [{"amplitudes": [1.0], "frequencies": [2.0]}]},
            "times": {"end": 0.5, "step": 0.1}, "x0": [0.0, 0.1, 0.0, 0.0], "num_samples": 3}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(spec))
    with np.load(compose(["--config", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "o.npz")])) as out:
        assert out["samples"].shape == (6, 3, 4) and out["mean"].shape == (6, 4)
        np.testing.assert_array_equal(out["samples"][0], np.tile(spec["x0"], (3, 1)))
        np.testing.assert_allclose(out["upper"], np.quantile(out["samples"], 0.975, axis=1, method="weibull"), rtol=0,
                                   atol=1e-12)
