"""LightningModules: training equals the direct fit, checkpoints round-trip bit for bit in float64, resume."""

from __future__ import annotations

import warnings

import lightning.pytorch as pl
import pytest
import torch

from phs_torch import ExactPHSModel, fit_exact, prepare_data
from phs_torch.training import identify
from phs_torch.errors import ConfigError
from phs_torch.structure import build_structure
from phs_torch.training import collapsed_bound, variational_elbo_loss
from phs_torch.models import PHSPredictive
from phs_torch.lightning import (
    CheckpointError,
    ExactPHSLightningModule,
    PHSDataModule,
    PHSLightningModule,
    VariationalPHSLightningModule,
    load_identification,
    load_phs_checkpoint,
)

torch.set_num_threads(1)

MAGNET = {"n": 2, "J": [[0, 1], [-1, 0]], "R": {"diagonal": [0, 1.0], "learnable": [False, True]}, "G": [[0], [1]]}
SOURCE = {"num_points": 81, "t_end": 16.0, "seed": 0}


def trainer(tmp_path, **kwargs) -> pl.Trainer:
    options = dict(
        precision="64-true", accelerator="cpu", devices=1, max_epochs=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, enable_checkpointing=False, default_root_dir=str(tmp_path), num_sanity_val_steps=0,
    )
    options.update(kwargs)
    return pl.Trainer(**options)


@pytest.fixture(scope="module")
def datamodule():
    dm = PHSDataModule(source="magnet", source_options=SOURCE)
    dm.setup("fit")
    return dm


def _trained(tmp_path_factory, datamodule, recipe):
    tmp = tmp_path_factory.mktemp(f"exact-{recipe}")
    module = ExactPHSLightningModule(MAGNET, recipe=recipe)
    t = trainer(tmp)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t.fit(module, datamodule=datamodule)
    ckpt = tmp / "exact.ckpt"
    t.save_checkpoint(ckpt)
    return module, ckpt


@pytest.fixture(scope="module")
def trained(tmp_path_factory, datamodule):
    """The one recipe (the default)."""
    return _trained(tmp_path_factory, datamodule, "robust")


@pytest.fixture(scope="module")
def trained_paper(tmp_path_factory, datamodule):
    return _trained(tmp_path_factory, datamodule, "paper")


def predictions(module: PHSLightningModule) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(3)
    x = 6 * torch.rand(50, 2, generator=gen, dtype=torch.float64) - 3
    H, H_var = module.predict_hamiltonian(x, return_var=True)
    f, f_var = module.predict_derivative(x, torch.full((50, 1), 0.1, dtype=torch.float64), return_var=True)
    traj = module.rollout(torch.tensor([-3.0, 0.0], dtype=torch.float64), torch.linspace(0, 5, 51, dtype=torch.float64))
    return {"H": H, "H_var": H_var, "f": f, "f_var": f_var, "trajectory": traj}


def test_lightning_training_is_the_direct_fit(trained_paper, datamodule):
    """The paper recipe: the Lightning step is fit_exact on ExactPHSModel.from_data (SE time-GP derivatives)."""
    module, _ = trained_paper
    direct = ExactPHSModel.from_data(datamodule.training_data(), build_structure(MAGNET))
    fit_exact(direct)
    ours = dict(module.model.named_parameters())
    for name, p in direct.named_parameters():
        torch.testing.assert_close(ours[name], p, rtol=1e-9, atol=1e-12, msg=name)
    assert module.evaluations > 5
    r = float(module.structure.dissipation()[1, 1].detach())
    assert 0.02 < r < 0.3
    assert isinstance(module.model, PHSPredictive)
    assert module.model.train_x.dtype == torch.float64


def test_the_one_recipe_in_lightning_is_identify(trained, datamodule):
    """The Lightning step and the Python fit (identify) run the same step functions: the same parameters and the
    same predictions in the data's units, to 1e-8 relative."""
    module, _ = trained
    tr = datamodule.trajectories
    structure = build_structure(MAGNET)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(torch.as_tensor(tr.t[0]), torch.as_tensor(tr.x[0]), structure, torch.as_tensor(tr.u[0]))
    ours = dict(module.model.named_parameters())
    theirs = dict(ident.model.named_parameters())
    assert ours.keys() == theirs.keys() and ours
    for name, p in theirs.items():
        torch.testing.assert_close(ours[name], p, rtol=1e-8, atol=1e-12, msg=name)
    r = float(module.structure.dissipation()[1, 1])
    assert r == pytest.approx(float(structure.dissipation()[1, 1]), rel=1e-8) and 0.05 < r < 0.2  # (true 0.1)
    x = torch.tensor([[-2.0, 1.0], [0.5, 0.3], [2.0, -1.0]], dtype=torch.float64)
    torch.testing.assert_close(module.predict_hamiltonian(x), ident.hamiltonian(x), rtol=1e-8, atol=1e-10)
    assert module.model.transform is not None and torch.equal(module.model.transform.mu, ident.standardisation.mu)
    assert module.evaluations == ident.info["evaluations"]


@pytest.mark.parametrize("levers", [{"basis_degree": 4, "learn_basis_variance": True},
                                    {"error_model_scale": "learned", "iterate": False}], ids=["basis", "error_model_scale"])
def test_the_levers_of_identify_in_lightning_are_identify(levers, datamodule, tmp_path):
    """identify()'s levers as module hyperparameters: the same parameters and predictions (1e-8 relative), and a
    checkpoint that predicts bit for bit (a basis fit's model conditioned on its weights' posterior)."""
    module = ExactPHSLightningModule(MAGNET, **levers)
    t = trainer(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t.fit(module, datamodule=datamodule)
        tr = datamodule.trajectories
        options = {("noise_scale" if k == "error_model_scale" else k): v for k, v in levers.items()}  # (identify's name)
        ident = identify(torch.as_tensor(tr.t[0]), torch.as_tensor(tr.x[0]), build_structure(MAGNET),
                         torch.as_tensor(tr.u[0]), **options)
    ours, theirs = dict(module.model.named_parameters()), dict(ident.model.named_parameters())
    assert ours.keys() == theirs.keys()
    for name, p in theirs.items():
        torch.testing.assert_close(ours[name], p, rtol=1e-8, atol=1e-12, msg=name)
    x = torch.tensor([[-2.0, 1.0], [0.5, 0.3], [4.0, -3.0]], dtype=torch.float64)
    torch.testing.assert_close(module.predict_hamiltonian(x), ident.hamiltonian(x), rtol=1e-8, atol=1e-10)
    if "basis_degree" in levers:
        assert module.model.hamiltonian_mean is not None and not hasattr(module.model, "basis_prior")
        assert module.fit_info["basis_variances"] == pytest.approx(ident.info["basis_variances"], rel=1e-8)
    ckpt = tmp_path / "levers.ckpt"
    t.save_checkpoint(ckpt)
    assert torch.equal(load_phs_checkpoint(ckpt).predict_hamiltonian(x), module.predict_hamiltonian(x))


def test_the_checkpoint_of_the_last_epoch_holds_the_bound_warnings(tmp_path):
    """The step-5 checks run at the last epoch's end, before ModelCheckpoint writes: the damping of an undamped
    pendulum ends at its bound 0, and the checkpoint's identification says so."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    from cli_helpers import pendulum_arrays
    from phs_torch.trajectories import write_trajectory_file

    path = write_trajectory_file(tmp_path / "undamped.npz", pendulum_arrays(num_points=61, t_end=6.0, damping=0.0))
    dm = PHSDataModule(path=str(path))
    module = ExactPHSLightningModule(MAGNET)
    saver = ModelCheckpoint(dirpath=tmp_path, filename="last")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer(tmp_path, enable_checkpointing=True, callbacks=[saver]).fit(module, datamodule=dm)
    saved = load_identification(tmp_path / "last.ckpt")
    assert any("R[2,2]" in w and "lower bound 0" in w for w in saved.warnings), saved.warnings
    assert saved.warnings == module.fit_warnings


def test_a_warning_of_the_first_fit_is_kept_with_the_fit(datamodule, tmp_path, monkeypatch):
    """As identify keeps the warnings its steps issue, the module keeps those of its first fit (e.g. fit_exact's
    non-finite step), in its fit warnings and its checkpoint's identification, and issues them."""
    import phs_torch.lightning.exact as exact_module

    original = exact_module.coarse_fit

    def warning_coarse_fit(*args, **kwargs):
        warnings.warn("fit_exact: a step at evaluation 7 made the marginal likelihood non-finite", RuntimeWarning)
        return original(*args, **kwargs)

    monkeypatch.setattr(exact_module, "coarse_fit", warning_coarse_fit)
    module = ExactPHSLightningModule(MAGNET, max_iter=5)
    t = trainer(tmp_path)
    with pytest.warns(RuntimeWarning, match="evaluation 7 made the marginal likelihood non-finite"):
        t.fit(module, datamodule=datamodule)
    assert any("evaluation 7" in w for w in module.fit_warnings)
    t.save_checkpoint(tmp_path / "warned.ckpt")
    assert any("evaluation 7" in w for w in load_identification(tmp_path / "warned.ckpt").warnings)


def test_a_non_finite_step_keeps_the_best_point_as_fit_exact(datamodule, tmp_path, monkeypatch):
    """A line-search trial that leaves the finite region: the training step keeps the best point evaluated (its loss
    the lowest recorded) and warns, in the fit's warnings, as fit_exact does (not a failed fit)."""
    module = ExactPHSLightningModule(MAGNET)
    losses = []
    original = ExactPHSLightningModule._objective

    def objective(self, model):
        loss = original(self, model)
        if model.training and torch.is_grad_enabled():
            losses.append(float(loss.detach()))
            if len(losses) == 6:  # the 6th evaluation of the training step
                return loss * float("nan")
        return loss

    t = trainer(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        module.attach(datamodule.training_data(error_model=True))
        module._pending_initial_fit = None
        monkeypatch.setattr(ExactPHSLightningModule, "_objective", objective)
        t.fit(module, datamodule=datamodule)
    assert any("a step at evaluation 6 made the marginal likelihood non-finite" in w for w in module.fit_warnings)
    assert module.converged is False
    assert module.final_loss == pytest.approx(min(losses[:5]), rel=1e-12)


def test_the_levers_of_identify_are_checked_by_name():
    with pytest.raises(ConfigError, match="model.basis_degree: must be null or an int >= 1; got 0"):
        ExactPHSLightningModule(MAGNET, basis_degree=0)
    with pytest.raises(ConfigError, match="model.error_model_scale: must be 'fixed' or 'learned'; got 'auto'"):
        ExactPHSLightningModule(MAGNET, error_model_scale="auto")
    with pytest.raises(ConfigError, match="model.basis_variance: must be a positive number"):
        ExactPHSLightningModule(MAGNET, basis_degree=2, basis_variance=-1.0)
    with pytest.raises(ConfigError, match="model.basis_degree: a lever of the one recipe; it needs model.recipe: robust"):
        ExactPHSLightningModule(MAGNET, recipe="paper", basis_degree=2)


def test_a_fit_of_the_one_recipe_loads_as_an_identification(trained, trained_paper, datamodule):
    """One file format: the checkpoint of the one recipe's Lightning fit is an identification (its derivative
    estimate, warnings, seconds and info), whose predictions are the module's bit for bit; the paper recipe's is not."""
    module, ckpt = trained
    loaded = load_identification(ckpt)
    x = torch.tensor([[-2.0, 1.0], [0.5, 0.3], [2.0, -1.0]], dtype=torch.float64)
    assert torch.equal(loaded.hamiltonian(x), module.predict_hamiltonian(x))
    estimate = datamodule.training_data(error_model=True).estimate
    assert torch.equal(loaded.estimate.dx, estimate.dx) and torch.equal(loaded.estimate.x_smooth, estimate.x_smooth)
    assert loaded.warnings == module.fit_warnings and loaded.seconds > 0
    assert loaded.info["evaluations"] == module.evaluations and loaded.info["options"]["recipe"] == "robust"
    assert loaded.info["loss"] == pytest.approx(module.final_loss, rel=1e-12)
    values = loaded.entry_standard_errors()
    assert list(values) == ["R[2,2]"] and values["R[2,2]"][0] == pytest.approx(float(module.structure.dissipation()[1, 1]))
    with pytest.raises(CheckpointError, match="holds no identification"):
        load_identification(trained_paper[1])


@pytest.mark.parametrize("which", ["trained", "trained_paper"])
def test_checkpoint_round_trip_is_bit_for_bit(which, request):
    module, ckpt = request.getfixturevalue(which)
    before = predictions(module)
    checkpoint = torch.load(ckpt, weights_only=True)
    saved = checkpoint["phs_torch"]
    assert "train_x" in saved
    assert saved["fixed_noise" if which == "trained_paper" else "dense_noise"] is not None
    assert (saved["transform"] is None) == (which == "trained_paper")
    for loaded in (load_phs_checkpoint(ckpt), ExactPHSLightningModule.load_from_checkpoint(ckpt, weights_only=True)):
        assert type(loaded) is ExactPHSLightningModule
        assert all(p.dtype == torch.float64 for p in loaded.parameters())
        assert loaded.model.train_x.dtype == torch.float64
        assert torch.equal(loaded.model.train_x, module.model.train_x)
        assert torch.equal(loaded.model.likelihood.noise_covar.noise, module.model.likelihood.noise_covar.noise)
        if which == "trained":
            assert torch.equal(loaded.model.likelihood.fixed_covariance, module.model.likelihood.fixed_covariance)
        after = predictions(loaded)
        for key in before:
            assert torch.equal(before[key], after[key]), key


def test_resume_from_checkpoint(tmp_path, trained, datamodule):
    module, ckpt = trained
    resumed = ExactPHSLightningModule(MAGNET)
    t = trainer(tmp_path, max_epochs=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t.fit(resumed, datamodule=datamodule, ckpt_path=str(ckpt))
    assert t.global_step == 2 and t.current_epoch == 2
    assert torch.equal(resumed.model.train_x, module.model.train_x)
    # a second L-BFGS step from the optimum changes (almost) nothing
    r0, r1 = (float(m.structure.dissipation()[1, 1].detach()) for m in (module, resumed))
    assert abs(r1 - r0) < 1e-3 * r0


def test_attach_without_a_trainer_and_errors(datamodule):
    module = ExactPHSLightningModule(MAGNET)
    with pytest.raises(RuntimeError, match="no model yet"):
        module.predict_hamiltonian(torch.zeros(1, 2))
    with pytest.raises(ConfigError, match="joint error model"):  # the one recipe needs the error model's data
        ExactPHSLightningModule(MAGNET).attach(datamodule.training_data())
    tr = datamodule.trajectories
    observed = prepare_data(torch.as_tensor(tr.t[0]), torch.as_tensor(tr.x[0]), u=torch.as_tensor(tr.u[0]),
                            states="observed", error_model="matern52")
    with pytest.raises(ConfigError, match="data.states: the one recipe"):  # its noise is for the smoothed states
        ExactPHSLightningModule(MAGNET).attach(observed)
    module.attach(datamodule.training_data(error_model=True))
    assert module.predict_hamiltonian(torch.zeros(3, 2, dtype=torch.float64)).shape == (3,)
    with pytest.raises(ConfigError, match="structure.n: is 3"):
        ExactPHSLightningModule({"n": 3}).attach(datamodule.train_data)
    with pytest.raises(ConfigError, match="structure.G: missing"):
        ExactPHSLightningModule({"n": 2, "J": [[0, 1], [-1, 0]]}).attach(datamodule.train_data)
    with pytest.raises(ConfigError, match="structure.R.diagonal"):
        ExactPHSLightningModule({"n": 2, "R": {"diagonal": [1]}})
    with pytest.raises(ConfigError, match="model.max_iter"):
        ExactPHSLightningModule(MAGNET, max_iter=0)


def test_exact_module_refuses_minibatches(tmp_path):
    dm = PHSDataModule(source="magnet", source_options={"num_points": 30, "t_end": 6.0}, batch_size=10)
    with pytest.raises(ConfigError, match="data.batch_size: the exact model trains full-batch"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            trainer(tmp_path).fit(ExactPHSLightningModule(MAGNET), datamodule=dm)


def test_variational_module_trains_and_round_trips(tmp_path, datamodule):
    module = VariationalPHSLightningModule(MAGNET, recipe="paper", num_inducing=16, lr=0.05, natural_lr=0.5, variational_distribution="natural")
    dm = PHSDataModule(source="magnet", source_options=SOURCE, batch_size=27)
    t = trainer(tmp_path, max_epochs=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t.fit(module, datamodule=dm)
    assert t.global_step == 4 * 3 * 2  # Lightning counts both optimizers' steps (NGD + Adam) per batch
    loss = t.callback_metrics["train/loss"]
    assert torch.isfinite(loss)
    ckpt = tmp_path / "variational.ckpt"
    t.save_checkpoint(ckpt)
    before = predictions(module)
    loaded = load_phs_checkpoint(ckpt)
    assert type(loaded) is VariationalPHSLightningModule and loaded.num_data == 81
    for key, value in predictions(loaded).items():
        assert torch.equal(before[key], value), key


def test_variational_warm_start_sets_the_optimal_q_for_all_data(tmp_path):
    dm = PHSDataModule(source="magnet", source_options=SOURCE, batch_size=27)
    dm.setup("fit")
    data = dm.train_data
    cold = VariationalPHSLightningModule(MAGNET, recipe="paper", num_inducing=16, variational_distribution="natural",
                                         warm_start_points=None).attach(data)
    warm = VariationalPHSLightningModule(MAGNET, recipe="paper", num_inducing=16, variational_distribution="natural",
                                         warm_start_points=40).attach(data)
    x, noise = data.x, data.regression_noise
    y = data.dx - warm.model.structure.input_term(x, data.u)
    with torch.no_grad():
        bound_cold = float(collapsed_bound(cold.model, x, y, noise))
        bound_warm = float(collapsed_bound(warm.model, x, y, noise))
        # q(v) is set to its optimum for all 81 points (not the 40 of the fit): there gpytorch's ELBO
        # (an independent computation) equals the collapsed bound
        elbo = -float(variational_elbo_loss(warm.model, warm._mll(), x, y, noise))
    assert bound_warm > bound_cold + 0.1
    assert elbo == pytest.approx(bound_warm, abs=1e-7)
    assert warm.model.training  # the warm start leaves the mode as it found it
    warm.eval()  # the Trainer must train it in train mode even so
    t = trainer(tmp_path, max_epochs=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t.fit(warm, datamodule=dm)
    assert torch.isfinite(t.callback_metrics["train/loss"])
    with pytest.raises(ConfigError, match="model.warm_start_points"):
        VariationalPHSLightningModule(MAGNET, recipe="paper", warm_start_points=0)


def test_variational_warm_start_runs_once_and_never_on_a_restore(tmp_path, monkeypatch):
    import phs_torch.lightning.variational as variational_module

    calls = []
    original = variational_module.collapsed_warm_start

    def counted(*args, **kwargs):
        calls.append(args[2])
        return original(*args, **kwargs)

    monkeypatch.setattr(variational_module, "collapsed_warm_start", counted)
    dm = PHSDataModule(source="magnet", source_options=SOURCE, batch_size=27)
    options = dict(num_inducing=16, variational_distribution="natural", warm_start_points=40)
    module = VariationalPHSLightningModule(MAGNET, recipe="paper", **options)
    t = trainer(tmp_path, max_epochs=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t.fit(module, datamodule=dm)
        assert calls == [40]  # before the first epoch, in the Trainer's setup
        ckpt = tmp_path / "warm.ckpt"
        t.save_checkpoint(ckpt)
        resumed = VariationalPHSLightningModule(MAGNET, recipe="paper", **options)
        trainer(tmp_path, max_epochs=2).fit(resumed, datamodule=dm, ckpt_path=ckpt)
        trainer(tmp_path).validate(VariationalPHSLightningModule(MAGNET, recipe="paper", **options), datamodule=dm, ckpt_path=ckpt)
    assert calls == [40]  # resuming and validating a checkpoint do not fit again
    assert torch.isfinite(resumed.model.structure.dissipation()[1, 1].detach())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_training_and_checkpoint_round_trip(tmp_path, datamodule):
    module = ExactPHSLightningModule(MAGNET)
    t = trainer(tmp_path, accelerator="gpu")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t.fit(module, datamodule=datamodule)
    assert module.model.train_x.is_cuda and module.model.likelihood.noise_covar.noise.is_cuda
    ckpt = tmp_path / "cuda.ckpt"
    t.save_checkpoint(ckpt)
    before = predictions(module)
    loaded = load_phs_checkpoint(ckpt, map_location="cuda")
    assert loaded.model.train_x.is_cuda
    for key, value in predictions(loaded).items():
        assert value.is_cuda and torch.equal(before[key], value), key
    on_cpu = load_phs_checkpoint(ckpt, map_location="cpu")  # another device: equal to rounding
    for key, value in predictions(on_cpu).items():
        torch.testing.assert_close(value, before[key].cpu(), rtol=1e-6, atol=1e-8, msg=key)


def test_test_and_predict_under_inference_mode(tmp_path):
    dm = PHSDataModule(source="coupled_msd", source_options={"num_trajectories": 2, "num_points": 20, "t_end": 4.0}, val_fraction=0.5)
    spec = {"n": 4, "J": [[0, 0, 1, 0], [0, 0, 0, 1], [-1, 0, 0, 0], [0, -1, 0, 0]],
            "R": {"diagonal": [0, 0, 0.5, 0.5], "learnable": [False, False, True, True]}, "G": [[0, 0], [0, 0], [1, 0], [0, 1]]}
    module = ExactPHSLightningModule(spec, max_iter=20)
    t = trainer(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t.fit(module, datamodule=dm)
        (result,) = t.test(module, datamodule=dm)  # Lightning evaluates under torch.inference_mode()
        out = t.predict(module, datamodule=dm)
    assert result["test/derivative_rmse"] > 0
    assert out[0]["dx_mean"].shape == (20, 4) and out[0]["H_var"].shape == (20,)
    assert not out[0]["dx_mean"].is_inference()
    module.predict_hamiltonian(torch.zeros(2, 4, dtype=torch.float64))  # caches stay usable afterwards


def test_bands_of_the_one_recipe_draw_jr_and_flag_extrapolation(trained):
    """The command line's bands of a model of the one recipe draw J/R from their Laplace approximation (as
    sample_identified does) and warn when their median rises above the training energies."""
    from phs_torch.cli.integration import integrate, sample_options

    module, _ = trained
    x0 = module.model.transform.data_states(module.model.train_x[20])  # a (smoothed) training state
    t = torch.linspace(0, 2, 21, dtype=torch.float64)
    common = dict(num_samples=8, seed=0, level=0.9, solver={"rtol": 1e-6, "atol": 1e-8}, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # inside the training energies: no warning
        auto = integrate(module, x0, t, None, sample_options=sample_options("auto", 256), **common)
    laplace = integrate(module, x0, t, None, sample_options=sample_options("laplace", 256), **common)
    point = integrate(module, x0, t, None, sample_options=sample_options("none", 256), **common)
    assert torch.equal(auto.samples, laplace.samples) and not torch.equal(auto.samples, point.samples)
    with pytest.warns(UserWarning, match="energies above the training data"):
        integrate(module, torch.tensor([8.0, 0.0], dtype=torch.float64), t, None,
                  sample_options=sample_options("auto", 256), **common)
    assert float(module.model.relative_energy(torch.tensor([8.0, 0.0], dtype=torch.float64))) > 1.5


def test_the_one_recipe_variational_in_lightning_is_identify(tmp_path):
    """The variational model by the one recipe: the Lightning module (collapsed bound with the banded error model)
    and identify(model="variational") reach the same parameters (1e-8 relative), and its checkpoint round-trips."""
    dm = PHSDataModule(source="magnet", source_options=SOURCE)
    dm.setup("fit")
    module = VariationalPHSLightningModule(MAGNET, num_inducing=24, band=8)
    assert module.hparams.fit_mode == "collapsed" and module.recipe == "robust"
    t = trainer(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t.fit(module, datamodule=dm)
    tr = dm.trajectories
    structure = build_structure(MAGNET)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(torch.as_tensor(tr.t[0]), torch.as_tensor(tr.x[0]), structure, torch.as_tensor(tr.u[0]),
                         model="variational", num_inducing=24, band=8)
    ours = dict(module.model.named_parameters())
    theirs = dict(ident.model.named_parameters())
    assert ours.keys() == theirs.keys() and ours
    for name, p in theirs.items():
        torch.testing.assert_close(ours[name], p, rtol=1e-8, atol=1e-12, msg=name)
    r = float(module.structure.dissipation()[1, 1])
    assert r == pytest.approx(float(structure.dissipation()[1, 1]), rel=1e-8) and 0.05 < r < 0.2  # (true 0.1)
    x = torch.tensor([[-2.0, 1.0], [0.5, 0.3], [2.0, -1.0]], dtype=torch.float64)
    torch.testing.assert_close(module.predict_hamiltonian(x), ident.hamiltonian(x), rtol=1e-8, atol=1e-10)
    ckpt = tmp_path / "sparse.ckpt"
    t.save_checkpoint(ckpt)
    loaded = load_phs_checkpoint(ckpt)
    assert loaded.recipe == "robust" and torch.equal(loaded.model.transform.mu, module.model.transform.mu)
    assert torch.equal(loaded.predict_hamiltonian(x), module.predict_hamiltonian(x))
    # the J/R posterior of the bands, computed at the fit's end from its bound (as identify's), is in the checkpoint
    torch.testing.assert_close(module.structure_posterior.covariance, ident.structure_posterior().covariance,
                               rtol=1e-6, atol=0)
    assert torch.equal(loaded.structure_posterior.covariance, module.structure_posterior.covariance)
    as_identification = load_identification(ckpt)  # (one file format: the fit is an identification too)
    assert torch.equal(as_identification.hamiltonian(x), module.predict_hamiltonian(x))
    assert torch.equal(as_identification.structure_posterior().covariance, module.structure_posterior.covariance)


def test_the_one_recipe_variational_refuses_what_it_does_not_do():
    with pytest.raises(ConfigError, match="fit_mode"):
        VariationalPHSLightningModule(MAGNET, fit_mode="elbo")
    with pytest.raises(ConfigError, match="regression_noise"):
        VariationalPHSLightningModule(MAGNET, fit_mode="collapsed", regression_noise={"ar_rows": [1]})


def test_the_warm_started_fit_in_lightning_is_identifys(tmp_path, datamodule):
    """With ``tolerance_nats`` the training step starts from the first fit's curvature pairs and stops at that many
    nats, as identify's fit on all rows does: the same parameters to 1e-8 relative and the same evaluations."""
    module = ExactPHSLightningModule(MAGNET, tolerance_nats=1e-3)
    tr = datamodule.trajectories
    structure = build_structure(MAGNET)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer(tmp_path).fit(module, datamodule=datamodule)
        ident = identify(torch.as_tensor(tr.t[0]), torch.as_tensor(tr.x[0]), structure, torch.as_tensor(tr.u[0]),
                         tolerance_nats=1e-3)
    ours = dict(module.model.named_parameters())
    for name, p in ident.model.named_parameters():
        torch.testing.assert_close(ours[name], p, rtol=1e-8, atol=1e-12, msg=name)
    assert module.evaluations == ident.info["evaluations"] and module.fit_record()["iterations"] > 0
