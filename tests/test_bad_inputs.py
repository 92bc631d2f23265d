"""Bad input to the Python API and the compat interface: every case fails at once with an error that
names the argument and says what was expected (never a silent result or a trace from inside gpytorch).

``python tests/test_bad_inputs.py`` prints the table of cases with their messages.
"""

from __future__ import annotations

import fractions
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from phs_torch import (
    DiagonalDissipation,
    ExactPHSModel,
    FactorDissipation,
    InputMatrix,
    PHSStructure,
    SkewSymmetricMatrix,
    VariationalPHSModel,
    as_dataset,
    estimate_derivatives,
    estimate_derivatives_windowed,
    fit_collapsed,
    fit_exact,
    fit_variational,
    measured_derivatives,
    prepare_data,
    rollout,
    sample_hamiltonians,
    sample_rollout,
    select_inducing_points,
)
from phs_torch.compat import Hyp, Model
from phs_torch.derivatives import estimate_derivatives_matern
from phs_torch.noise import DenseNoiseGaussianLikelihood
from phs_torch.errors import DataFileError
from phs_torch.lightning import CheckpointError, load_identification, save_identification
from phs_torch.training import identify
from phs_torch.trajectories import read_trajectory_file
from phs_torch.dynamics import RecordedInput
from phs_torch.systems import magnet_oscillator, magnet_training_data

torch.set_num_threads(1)
DT = torch.float64

_TRAJ = magnet_training_data(num_points=41, t_end=4.0)
T, X, U = _TRAJ.t, _TRAJ.x, _TRAJ.u


def magnet(G: Any = ((0.0,), (1.0,))) -> PHSStructure:
    return PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, 1.0], [False, True]), G=G)


MAGNET_SPEC = {"n": 2, "J": [[0.0, 1.0], [-1.0, 0.0]], "R": {"diagonal": [0.0, 1.0], "learnable": [False, True]},
               "G": [[0.0], [1.0]]}

_STATE: dict[str, Any] = {}


def data() -> Any:
    if "data" not in _STATE:
        _STATE["data"] = prepare_data(T, X, u=U)
    return _STATE["data"]


def fitted() -> ExactPHSModel:
    if "model" not in _STATE:
        model = ExactPHSModel.from_data(data(), magnet())
        fit_exact(model, max_iter=5)
        _STATE["model"] = model
    return _STATE["model"]


def compat_model() -> Model:
    if "compat" not in _STATE:
        _STATE["compat"] = Model(T.numpy(), X.numpy().T, G=lambda x: np.array([0.0, 1.0]), u=lambda t: 0.1 * np.sin(t))
    return _STATE["compat"]


def unsorted(t: torch.Tensor) -> torch.Tensor:
    out = t.clone()
    out[[3, 4]] = out[[4, 3]]
    return out


def nan_dataset() -> torch.utils.data.TensorDataset:
    """The magnet's rows (x, dx, u, noise) built by hand, one state NaN."""
    x, *rest = as_dataset(data()).tensors
    x = x.clone()
    x[3, 0] = float("nan")
    return torch.utils.data.TensorDataset(x, *rest)


def variational() -> VariationalPHSModel:
    return VariationalPHSModel(data().x[:8].clone(), magnet())


NAN_X = X.clone()
NAN_X[5, 1] = float("nan")
NAN_U = U.clone()
NAN_U[2, 0] = float("inf")

# (id, call, exception type, pattern the message must match)
CASES: list[tuple[str, Callable[[], Any], type[BaseException], str]] = [
    # structure
    ("J not skew", lambda: PHSStructure(2, J=[[0, 1], [1, 0]]), ValueError, r"`J` must be skew-symmetric"),
    ("R not PSD", lambda: PHSStructure(2, R=[[1, 0], [0, -1]]), ValueError, r"`R` must be positive semi-definite"),
    ("R not symmetric", lambda: PHSStructure(2, R=[[1, 2], [0, 1]]), ValueError, r"`R` must be symmetric"),
    ("J wrong shape", lambda: PHSStructure(2, J=torch.zeros(3, 3)), ValueError, r"`J` must have shape \(2, 2\)"),
    ("G wrong rows", lambda: PHSStructure(2, G=[[0.0], [1.0], [2.0]]), ValueError, r"`G` must have shape \(n, m\) = \(2, m\)"),
    ("G with NaN", lambda: PHSStructure(2, G=[[0.0], [float("nan")]]), ValueError, r"`G` contains 1 NaN"),
    ("n fractional", lambda: PHSStructure(2.5), ValueError, r"`n` must be a positive int"),
    ("n zero", lambda: SkewSymmetricMatrix(0), ValueError, r"`n` must be a positive int"),
    ("learnable a string", lambda: DiagonalDissipation(2, learnable="yes"), ValueError, r"`learnable` must be True/False"),
    ("learnable ints", lambda: DiagonalDissipation(2, learnable=[0, 1]), ValueError, r"`learnable` must be True/False"),
    ("learnable wrong count", lambda: DiagonalDissipation(2, learnable=[True]), ValueError, r"`learnable` must be a bool or 2 bools"),
    ("R diagonal negative", lambda: DiagonalDissipation(2, [0.0, -1.0]), ValueError, r"diagonal `values` must be >= 0"),
    ("J upper wrong count", lambda: SkewSymmetricMatrix(3, [1.0, 2.0]), ValueError, r"`values` of J must be"),
    ("factor R not PSD", lambda: FactorDissipation(2, [[1.0, 0.0], [0.0, -1.0]]), ValueError, r"`R` must be positive semi-definite"),
    ("learnable G callable", lambda: InputMatrix(lambda x: x, 2, learnable=True), ValueError, r"`learnable` entries need a constant G"),
    ("learnable G wrong count", lambda: InputMatrix([[0.0], [1.0]], 2, learnable=[True]), ValueError, r"`learnable \(of G\)`"),
    ("G callable bad shape", lambda: PHSStructure(2, G=lambda x: x[..., :1].unsqueeze(-1).expand(*x.shape[:-1], 3, 1)),
     ValueError, r"`G\(x\)` must map states"),
    # trajectories and derivative estimation
    ("t unsorted", lambda: estimate_derivatives(unsorted(T), X), ValueError, r"`t` must be strictly increasing"),
    ("t repeated", lambda: estimate_derivatives(torch.cat([T[:1], T[:-1]]), X), ValueError, r"`t` has a repeated time"),
    ("x with NaN", lambda: estimate_derivatives(T, NAN_X), ValueError, r"`x` contains 1 NaN/inf value\(s\), the first at index \(5, 1\)"),
    ("x rows != t", lambda: estimate_derivatives(T, X[:-1]), ValueError, r"`x` has 40 rows but `t` has 41 times"),
    ("x 1-D", lambda: estimate_derivatives(T, X[:, 0]), ValueError, r"`x` must have shape \(N, n\)"),
    ("too few points", lambda: estimate_derivatives(T[:2], X[:2]), ValueError, r"`t` needs at least 3 time points"),
    ("integer dtype", lambda: estimate_derivatives(T, X, dtype=torch.int64), TypeError, r"`dtype` must be a floating torch dtype"),
    ("max_iter 0", lambda: estimate_derivatives(T, X, max_iter=0), ValueError, r"`max_iter` must be an integer >= 1"),
    ("rows as trajectories", lambda: prepare_data(T, list(X.numpy())), ValueError, r"`x` is a list of 41 1-D arrays"),
    ("t/x trajectory counts", lambda: prepare_data([T, T], [X]), ValueError, r"`t` and `x` must list the same number"),
    ("window overlap", lambda: estimate_derivatives_windowed(T, X, window=16, overlap=16), ValueError, r"`overlap` must be smaller"),
    ("dx_var negative", lambda: measured_derivatives(T, X, X, -1.0), ValueError, r"`dx_var` must be non-negative"),
    ("dx wrong shape", lambda: measured_derivatives(T, X, X[:, :1]), ValueError, r"`dx` must have 2 columns"),
    ("u wrong length", lambda: prepare_data(T, X, u=U[:-1]), ValueError, r"`u` must give one input row per time \(41, m\)"),
    ("u with inf", lambda: prepare_data(T, X, u=NAN_U), ValueError, r"`u` contains 1 NaN/inf"),
    ("u trajectory count", lambda: prepare_data([T, T], [X, X], u=[U]), ValueError, r"`u` must list 2 trajectories"),
    ("states choice", lambda: prepare_data(T, X, states="noisy"), ValueError, r"`states` must be 'smoothed' or 'observed'"),
    ("noise_scale", lambda: prepare_data(T, X, noise_scale=-1.0), ValueError, r"`noise_scale` must be 'auto' or a positive"),
    ("constant trajectory", lambda: ExactPHSModel.from_data(prepare_data(T, torch.ones_like(X)), magnet(None)),
     ValueError, r"targets dx - G\(x\) u are all zero"),
    # models
    ("model n mismatch", lambda: ExactPHSModel(X, X, PHSStructure(3)), ValueError, r"`train_x` must have 3 columns"),
    ("model dx NaN", lambda: ExactPHSModel(X, NAN_X, magnet(None)), ValueError, r"`train_dx` contains 1 NaN"),
    ("model u shape", lambda: ExactPHSModel(X, X, magnet(), U[:-1]), ValueError, r"`train_u` must have shape \(N, m\) = \(41, 1\)"),
    ("u without G", lambda: ExactPHSModel(X, X, magnet(None), U), ValueError, r"`train_u` was given but the structure has no input"),
    ("from_data not data", lambda: ExactPHSModel.from_data((T, X), magnet()), TypeError, r"`data` must be a PHSData"),
    ("from_data noise_scale", lambda: ExactPHSModel.from_data(data(), magnet(), noise_scale=0), ValueError, r"`noise_scale` must be a finite number > 0"),
    ("structure shared", lambda: [_STATE.setdefault("keep", []).append(ExactPHSModel.from_data(data(), s)) for s in [magnet()] * 2],
     ValueError, r"`structure` already belongs to another model"),
    ("num_inducing fractional", lambda: VariationalPHSModel.from_data(data(), magnet(), 10.5), ValueError, r"`num_inducing` must be an integer"),
    ("num_inducing 0", lambda: select_inducing_points(X, 0), ValueError, r"`num_inducing` must be an integer >= 1"),
    ("predict wrong n", lambda: fitted().predict_hamiltonian(torch.zeros(3, 3)), ValueError, r"`x` must have 2 columns"),
    ("predict u shape", lambda: fitted().predict_derivative(torch.zeros(3, 2), u=torch.zeros(2, 1)), ValueError, r"`u` must have shape \(m,\) or \(M, m\)"),
    # training
    ("fit max_iter 0", lambda: fit_exact(fitted(), max_iter=0), ValueError, r"`max_iter` must be an integer >= 1"),
    ("fit max_iter negative", lambda: fit_exact(fitted(), max_iter=-5), ValueError, r"`max_iter` must be an integer >= 1"),
    ("fit optimizer", lambda: fit_exact(fitted(), optimizer="sgd"), ValueError, r"`optimizer` must be 'lbfgs' or 'adam'"),
    ("fit tolerance", lambda: fit_exact(fitted(), tolerance=-1.0), ValueError, r"`tolerance` must be a finite number >= 0"),
    ("fit lr", lambda: fit_exact(fitted(), lr=0.0), ValueError, r"`lr` must be a finite number > 0"),
    ("fit_exact wrong model", lambda: fit_exact(VariationalPHSModel.from_data(data(), magnet(), 4)), TypeError, r"`model` must be an ExactPHSModel"),
    ("fit_variational epochs", lambda: fit_variational(VariationalPHSModel.from_data(data(), magnet(), 4), data(), epochs=0),
     ValueError, r"`epochs` must be an integer >= 1"),
    ("fit_variational warm start", lambda: fit_variational(VariationalPHSModel.from_data(data(), magnet(), 4), data(), warm_start_points=0),
     ValueError, r"`warm_start_points` must be an integer >= 1"),
    ("fit_variational schedule", lambda: fit_variational(VariationalPHSModel.from_data(data(), magnet(), 4), data(), schedule="linear"),
     ValueError, r"`schedule` must be 'cosine' or 'constant'"),
    ("fit_variational dataset", lambda: fit_variational(VariationalPHSModel.from_data(data(), magnet(), 4), [X, X]),
     TypeError, r"`dataset` must be a PHSData"),
    ("fit_collapsed chunk", lambda: fit_collapsed(VariationalPHSModel.from_data(data(), magnet(), 4), as_dataset(data()), chunk=0),
     ValueError, r"`chunk` must be an integer >= 1"),
    # sampling, rollouts, bands
    ("samples 0", lambda: sample_hamiltonians(fitted(), 0), ValueError, r"`num_samples` must be an integer >= 1"),
    ("features odd", lambda: sample_hamiltonians(fitted(), 2, num_features=7), ValueError, r"`num_features` must be even"),
    ("frequencies kind", lambda: sample_hamiltonians(fitted(), 2, frequencies="sobol"), ValueError, r"`frequencies` must be 'random' or 'quadrature'"),
    ("seed type", lambda: sample_hamiltonians(fitted(), 2, seed="a"), TypeError, r"`seed` must be an int or None"),
    ("samples of a tensor", lambda: sample_hamiltonians(X, 2), TypeError, r"`model` must be an ExactPHSModel or a VariationalPHSModel"),
    ("laplace string", lambda: sample_hamiltonians(fitted(), 2, structure_posterior="mcmc"), ValueError, r"`structure_posterior` must be None, 'laplace'"),
    ("rollout rtol", lambda: fitted().rollout(torch.tensor([1.0, 0.0]), T, rtol=-1e-7), ValueError, r"`rtol` must be a finite number > 0"),
    ("rollout atol", lambda: rollout(lambda t, x: -x, torch.ones(2), T, atol=0.0), ValueError, r"`atol` must be a finite number > 0"),
    ("rollout method", lambda: fitted().rollout(torch.tensor([1.0, 0.0]), T, method="rk45"), ValueError, r"`method` must be one of torchdiffeq's solvers"),
    ("rollout x0 n", lambda: fitted().rollout(torch.zeros(3), T), ValueError, r"`x0` must have shape \(\.\.\., 2\)"),
    ("rollout t unsorted", lambda: fitted().rollout(torch.zeros(2), unsorted(T)), ValueError, r"`t` must be strictly increasing"),
    ("input returns NaN", lambda: fitted().rollout(torch.tensor([1.0, 0.0]), T, u=lambda t: torch.tensor([float("nan")])),
     ValueError, r"the input signal `u` returned a non-finite value"),
    ("input wrong m", lambda: fitted().rollout(torch.tensor([1.0, 0.0]), T, u=torch.zeros(3)), ValueError, r"a constant input `u` must have 1 entries"),
    ("recorded input unsorted", lambda: RecordedInput(unsorted(T), U), ValueError, r"`t \(of the input\)` must be strictly increasing"),
    ("recorded input length", lambda: RecordedInput(T, U[:-1]), ValueError, r"`u` must have shape \(T, m\) with T = 41"),
    ("recorded input kind", lambda: RecordedInput(T, U, "spline"), ValueError, r"`interpolation` must be one of"),
    ("recorded input span", lambda: fitted().rollout(torch.tensor([1.0, 0.0]), T * 2, u=RecordedInput(T, U)),
     ValueError, r"`t` spans \[0, 8\], outside the recorded input's span \[0, 4\]"),
    ("recorded input channels", lambda: fitted().rollout(torch.tensor([1.0, 0.0]), T, u=RecordedInput(T, torch.cat([U, U], 1))),
     ValueError, r"the recorded input `u` has 2 channel\(s\); the structure has m = 1"),
    ("band levels", lambda: sample_rollout(sample_hamiltonians(fitted(), 2, num_features=16, seed=0), torch.zeros(2), T[:3], levels=[1.5]),
     ValueError, r"`levels` must be nominal coverages in \(0, 1\)"),
    ("band energy", lambda: sample_rollout(sample_hamiltonians(fitted(), 2, num_features=16, seed=0), torch.zeros(2), T[:3], energy="sum"),
     ValueError, r"`energy` must be 'integrate', 'evaluate' or None"),
    ("band truth shape", lambda: sample_rollout(sample_hamiltonians(fitted(), 2, num_features=16, seed=0), torch.zeros(2), T[:3]).coverage(torch.zeros(3, 3)),
     ValueError, r"`truth` must have shape \(3, 1, 2\)"),
    # the toolbox's interface
    ("compat X orientation", lambda: Model(T.numpy(), X.numpy()), ValueError, r"`X` must be an \(n, N\) array .* \(transposed\?\)"),
    ("compat G without u", lambda: Model(T.numpy(), X.numpy().T, G=lambda x: np.array([0.0, 1.0])), ValueError, r"give both `G` and `u`"),
    ("compat sn", lambda: Hyp(sn=[-1.0, True]), ValueError, r"`sn` \(noise std\) must be > 0"),
    ("compat JR length", lambda: Model(T.numpy(), X.numpy().T, hyp=Hyp(JR=[[0.0, 1.0], [False, True]])), ValueError, r"`JR` must hold the n\(n\+1\)/2 = 3"),
    ("compat JR positive diagonal", lambda: Model(T.numpy(), X.numpy().T, hyp=Hyp(JR=[[0.5, 1.0, -1.0], [False, False, True]])),
     ValueError, r"the diagonal entries of `JR` are -R and must be <= 0"),
    ("compat pred_dx shape", lambda: compat_model().pred_dx(np.zeros(3)), ValueError, r"`x` must be one state of shape \(2,\)"),
    ("compat pred_dx u NaN", lambda: compat_model().pred_dx(np.zeros(2), 0.0, u=lambda t: np.nan), ValueError, r"`u\(t\)` returned a non-finite value"),
    ("compat pred_H None", lambda: compat_model().pred_H(None), ValueError, r"`X_test` must be an \(n, M\) array"),
    ("compat pred_H NaN", lambda: compat_model().pred_H(np.full((2, 3), np.nan)), ValueError, r"`X_test` contains 6 NaN"),
    ("compat samples 0", lambda: compat_model().sample_trajectories(T.numpy()[:5], [1.0, 0.0], num_samples=0), ValueError, r"`num_samples` must be an integer"),
    ("compat trajectory u NaN", lambda: compat_model().pred_trajectory(T.numpy()[:5], np.array([1.0, 0.0]), u=lambda t: np.inf),
     ValueError, r"`u\(t\)` returned a non-finite value"),
    # identify and its pieces
    ("identify time kernel", lambda: identify(T, X, magnet(), U, time_kernel="rbf"), ValueError, r"`time_kernel` must be 'matern52', 'matern72' or 'se'"),
    ("identify noise model", lambda: identify(T, X, magnet(), U, noise="full"), ValueError, r"`noise` must be 'errors_in_variables'"),
    ("identify start", lambda: identify(T, X, magnet(), U, start="random"), ValueError, r"`start` must be 'prefit' or 'given'"),
    ("identify noise scale", lambda: identify(T, X, magnet(), U, noise_scale="auto"), ValueError, r"`noise_scale` must be 'fixed' or 'learned'"),
    ("matern time-GP kind", lambda: estimate_derivatives_matern(T, X, kind="matern32"), ValueError, r"`kind` must be 'matern52' or 'matern72'"),
    ("identify coarse points", lambda: identify(T, X, magnet(), U, coarse_points=5), ValueError, r"`coarse_points` must be an integer >= 10"),
    ("identify without u", lambda: identify(T, X, magnet()), ValueError, r"`u`: the structure has m = 1 input"),
    ("identify u rows", lambda: identify(T, X, magnet(), U[:-1]), ValueError, r"`u` must hold one \(1,\) input per observation"),
    ("fit_exact start", lambda: fit_exact(ExactPHSModel(X, data().dx, magnet(), U), start="random"), ValueError, r"`start` must be 'given' or 'prefit'"),
    ("dense noise not square", lambda: DenseNoiseGaussianLikelihood(torch.zeros(3, 2, dtype=DT)), ValueError, r"`covariance` must be a square matrix"),
    ("dense noise NaN", lambda: DenseNoiseGaussianLikelihood(torch.full((2, 2), float("nan"), dtype=DT)), ValueError, r"`covariance` has NaN/inf"),
    # hand-built datasets, solver options, compat values, input matrices of another n
    ("fit_variational NaN dataset", lambda: fit_variational(variational(), nan_dataset(), epochs=1), ValueError,
     r"`dataset.x` contains 1 NaN/inf value\(s\), the first at index \(3, 0\)"),
    ("fit_collapsed NaN dataset", lambda: fit_collapsed(variational(), nan_dataset(), max_iter=2), ValueError,
     r"`dataset.x` contains 1 NaN/inf value\(s\), the first at index \(3, 0\)"),
    ("rollout rk4 step_size 0", lambda: rollout(lambda t, x: -x, torch.ones(2, dtype=DT), T[:5], method="rk4", options={"step_size": 0}),
     ValueError, r"`options\['step_size'\]` must be a finite number > 0; got 0"),
    ("compat sd not a number", lambda: Hyp(sd=["abc", True]), ValueError, r"`sd\[0\]` must be a number; got 'abc'"),
    ("compat flag a string", lambda: Hyp(l=[[1.0, 1.0], [True, "no"]]), ValueError, r"`l\[1\]\[1\]` must be True or False"),
    ("G for another n", lambda: PHSStructure(2, G=InputMatrix([[0.0], [1.0], [0.0]], 3)), ValueError,
     r"`G`: an InputMatrix of 3 rows \(n = 3\) for a structure of n = 2 states"),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_fails_clearly(case: tuple[str, Callable[[], Any], type[BaseException], str]) -> None:
    _, call, error, pattern = case
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(error, match=pattern):
            call()


def test_unfitted_model_is_never_reported_as_fitted() -> None:
    """A fit that stops at its first evaluation warns that the model is at its initial values."""
    # a fixed noise that swamps every signal: the likelihood is flat in all hyperparameters
    model = ExactPHSModel(X, data().dx, magnet(), U, noise=torch.full_like(X, 1e30))
    with pytest.warns(RuntimeWarning, match="stopped after its first evaluation"):
        fit_exact(model)


def test_rollout_of_a_diverging_field_says_so() -> None:
    with pytest.raises(FloatingPointError, match="step size underflowed"):
        rollout(lambda t, x: x.pow(3), torch.ones(1, dtype=DT), torch.linspace(0, 2, 5, dtype=DT))


def test_true_system_still_rolls_out() -> None:  # the checks do not refuse good input
    system = magnet_oscillator()
    out = system.simulate(torch.tensor([1.0, 0.0]), T, u=RecordedInput(T, U, "cubic"))
    assert out.shape == (41, 2) and bool(torch.isfinite(out).all())


def _silent_gain() -> PHSStructure:
    return magnet(InputMatrix([[0.0], [1.0]], 2, learnable=[[False], [True]]))


def test_a_learnable_gain_without_input_is_flagged_where_the_fits_start() -> None:
    pattern = r"learnable input gain G\[2,1\] = 1: its input \(column 0 of u\) is 0 in every sample, so the data cannot identify it"
    zero = torch.zeros_like(U)
    with pytest.warns(UserWarning, match=pattern):
        fit_exact(ExactPHSModel(X, data().dx, _silent_gain(), zero), max_iter=2)
    x, dx, _, noise = as_dataset(data()).tensors
    with pytest.warns(UserWarning, match=pattern):
        fit_collapsed(VariationalPHSModel(X[:8].clone(), _silent_gain()), torch.utils.data.TensorDataset(x, dx, zero, noise),
                      max_iter=2)
    with warnings.catch_warnings():  # an excited input: no such warning
        warnings.simplefilter("error", UserWarning)
        warnings.filterwarnings("ignore", message="(?!learnable input gain)")
        fit_exact(ExactPHSModel(X, data().dx, _silent_gain(), U), max_iter=2)


def test_a_text_file_named_npz_is_refused_without_pickle_advice(tmp_path) -> None:
    path = tmp_path / "data.npz"
    path.write_text("t,x0,x1\n0,1,0\n")
    with pytest.raises(DataFileError, match=r"data\.npz: not an \.npz archive \(numpy\.savez writes a zip archive") as err:
        read_trajectory_file(path)
    assert "pickle" not in str(err.value)


@pytest.fixture(scope="module")
def identification_file(tmp_path_factory) -> Path:
    """A saved identification of the magnet (a short fit: only the file's checks are tested)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(T, X, magnet(), U, max_iter=5)
    return save_identification(ident, tmp_path_factory.mktemp("ident") / "magnet.ckpt", structure_spec=MAGNET_SPEC)


def _tampered(path: Path, out: Path, change: Callable[[dict], None]) -> Path:
    checkpoint = torch.load(path, weights_only=True)
    change(checkpoint)
    torch.save(checkpoint, out)
    return out


def _set_state(key: str, value: float) -> Callable[[dict], None]:
    return lambda a: a["state_dict"].__setitem__(key, torch.full_like(a["state_dict"][key], value))


def _record(a: dict) -> dict:
    return a["phs_torch"]["identification"]


TAMPERED = [
    ("unknown kernel", lambda a: a["hyper_parameters"].__setitem__("hamiltonian_kernel", "matern32"),
     r"model\.hamiltonian_kernel: must be 'se' or 'matern52'; got 'matern32'"),
    ("zero scale in the state_dict", _set_state("model.transform.D", 0.0), r"its units transform's D must be finite and > 0"),
    ("NaN outputscale", _set_state("model.covar_module.base_kernel.raw_outputscale", float("nan")),
     r"its state_dict entry 'model\.covar_module\.base_kernel\.raw_outputscale' has NaN/inf values"),
    ("extra record key", lambda a: _record(a).__setitem__("extra", 1), r"its identification entry must hold estimate, "),
    ("extra estimate key", lambda a: _record(a)["estimate"].__setitem__("extra", 1), r"its estimate must be a dict of t, x, "),
    ("seconds not a number", lambda a: _record(a).__setitem__("seconds", "soon"), r"its seconds must be a number"),
    ("NaN training state", lambda a: a["phs_torch"]["train_x"].__setitem__((0, 0), float("nan")), r"`train_x` contains 1 NaN"),
]


@pytest.mark.parametrize("name, change, pattern", TAMPERED, ids=[c[0] for c in TAMPERED])
def test_a_tampered_identification_file_is_refused_naming_it(identification_file, tmp_path, name, change, pattern) -> None:
    path = _tampered(identification_file, tmp_path / "tampered.ckpt", change)
    with pytest.raises(CheckpointError, match=rf"{tmp_path / 'tampered.ckpt'} is (a )?damaged.*{pattern}"):
        load_identification(path)


def test_a_pickle_bearing_archive_gets_no_weights_only_advice(identification_file, tmp_path) -> None:
    path = _tampered(identification_file, tmp_path / "pickled.ckpt",
                     lambda a: _record(a).__setitem__("info", fractions.Fraction(1, 3)))
    with pytest.raises(CheckpointError, match="holds Python objects other than tensors") as err:
        load_identification(path)
    assert "weights_only" not in str(err.value) and "pickled.ckpt" in str(err.value)


if __name__ == "__main__":  # the table of cases and messages
    warnings.simplefilter("ignore")
    for name, call, error, _ in CASES:
        try:
            call()
            message = "NO ERROR"
        except Exception as err:  # noqa: BLE001 - printing every outcome
            message = f"{type(err).__name__}: {err}"
        print(f"| {name} | {message.splitlines()[0][:160]} |")
