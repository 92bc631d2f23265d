"""Saving and loading an Identification as a phs_torch checkpoint (the one file format): every prediction of the
loaded identification equals the saved one's bit for bit (H, rollouts, sampled bands, standard errors, relative
energies), for the default fit, a polynomial basis, a Matern prior on H and the variational model; the same file
loads as a LightningModule (``load_phs_checkpoint``) that predicts the same; the errors-in-variables covariance is
stored by its per-trajectory blocks; the spec of a built structure rebuilds it; wrong files and what a checkpoint
cannot hold are refused with the argument named."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from phs_torch.bands import sample_identified
from phs_torch.errors import CheckpointNotFoundError
from phs_torch.lightning import CHECKPOINT_KEY, CheckpointError, load_identification, load_phs_checkpoint, read_checkpoint
from phs_torch.lightning import save_identification
from phs_torch.noise import diagonal_blocks
from phs_torch.structure import (
    DiagonalDissipation,
    FactorDissipation,
    InputMatrix,
    PHSStructure,
    SkewSymmetricMatrix,
    build_structure,
    structure_spec,
)
from phs_torch.systems import magnet_data
from phs_torch.training import identify
from test_identify import J2, _pendulum

D64 = torch.float64
SPEC = {"n": 2, "J": J2, "R": {"diagonal": [0.0, 1.0], "learnable": [False, True]}}


def _structure() -> PHSStructure:
    return PHSStructure(2, J=J2, R=DiagonalDissipation(2, learnable=[False, True]))


def _identified(**options):
    _, t, _, noisy = _pendulum(0.03, 0, points=161)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return identify([t[:80], t[80:]], [noisy[:80], noisy[80:]], _structure(), **options)  # two trajectories


@pytest.fixture(scope="module")
def default_fit():
    return _identified()


def _predictions(ident, bands: bool = True) -> dict[str, object]:
    gen = torch.Generator().manual_seed(1)
    x = 1.5 * torch.randn(7, 2, generator=gen, dtype=D64)
    t = torch.linspace(0, 4, 41, dtype=D64)
    x0 = torch.tensor([1.2, -0.3], dtype=D64)
    out = {"H": ident.hamiltonian(x), "E": ident.relative_energy(x), "mean": ident.rollout(x0, t),
           "R": ident.structure.dissipation().detach().clone()}
    out["se"] = ident.entry_standard_errors()
    if bands:  # (no sample paths for a Matern prior on H)
        out["samples"] = sample_identified(ident, x0, t, num_samples=6, seed=3)
    return out


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


@pytest.mark.parametrize("options", [{}, {"basis_degree": 2}, {"hamiltonian_kernel": "matern52"}],
                         ids=["default", "basis2", "matern52"])
def test_a_loaded_identification_predicts_exactly_like_the_saved_one(options, default_fit, tmp_path):
    ident = default_fit if not options else _identified(**options)
    bands = options.get("hamiltonian_kernel") != "matern52"
    before = _predictions(ident, bands)
    path = save_identification(ident, tmp_path / "ident.ckpt", structure_spec=SPEC)
    loaded = load_identification(path)
    _assert_same(before, _predictions(loaded, bands))
    assert loaded.warnings == ident.warnings and loaded.seconds == ident.seconds
    assert loaded.info == ident.info and loaded.info["options"]["max_iter"] == 200
    for name in ("t", "x_smooth", "dx", "dx_var", "trajectory"):
        assert torch.equal(getattr(loaded.estimate, name), getattr(ident.estimate, name)), name
    derived = save_identification(ident, tmp_path / "derived.ckpt")  # the spec derived from the structure
    _assert_same(before, _predictions(load_identification(derived), bands))
    module = load_phs_checkpoint(path)  # the one format: the same file is a LightningModule's checkpoint
    x = torch.linspace(-2, 2, 14, dtype=D64).reshape(7, 2)
    assert torch.equal(module.predict_hamiltonian(x), ident.hamiltonian(x))
    assert module.hparams.recipe == "robust" and module.hparams.hamiltonian_kernel == options.get("hamiltonian_kernel", "se")
    assert module.hparams.basis_degree == options.get("basis_degree")  # identify's levers are the module's settings


def test_a_variational_identification_round_trips(tmp_path):
    """identify(model="variational") is saved as the VariationalPHSLightningModule's checkpoint."""
    ident = _identified(model="variational", num_inducing=24, window=64, max_iter=30)
    before = _predictions(ident)
    path = save_identification(ident, tmp_path / "variational.ckpt")
    loaded = load_identification(path)
    # the J/R posterior (which needs the fit's bound, not in the file) is kept in it: the same bands and errors
    assert loaded.objective is None and torch.equal(loaded.structure_posterior().covariance,
                                                    ident.structure_posterior().covariance)
    _assert_same(before, _predictions(loaded))
    module = load_phs_checkpoint(path)
    assert type(module).__name__ == "VariationalPHSLightningModule" and module.hparams.num_inducing == 24
    assert module.hparams.window == 64


def test_the_covariance_is_stored_by_its_trajectory_blocks(default_fit, tmp_path):
    path = save_identification(default_fit, tmp_path / "ident.ckpt")
    blocks = read_checkpoint(path)[CHECKPOINT_KEY]["dense_noise"]["blocks"]
    assert [tuple(b.shape) for b in blocks] == [(160, 160), (162, 162)]  # (N_k n)^2, not (N n)^2
    assert torch.equal(torch.block_diag(*blocks), default_fit.model.likelihood.fixed_covariance)
    assert not any("fixed_covariance" in k for k in default_fit.model.state_dict())  # not stored twice
    dense = torch.ones(6, 6, dtype=D64)  # coupled: kept whole
    assert len(diagonal_blocks(dense)) == 1 and torch.equal(diagonal_blocks(dense)[0], dense)
    mixed = torch.block_diag(torch.ones(2, 2), torch.eye(3), torch.ones(1, 1)).to(D64)
    mixed[0, 1] = mixed[1, 0] = 0.0  # a block with zeros inside it: still one block when a later row reaches past them
    mixed[0, 1] = 0.5
    assert [tuple(b.shape) for b in diagonal_blocks(mixed)] == [(2, 2), (1, 1), (1, 1), (1, 1), (1, 1)]
    assert torch.equal(torch.block_diag(*diagonal_blocks(mixed)), mixed)


def test_wrong_files_and_what_a_checkpoint_cannot_hold_are_refused(default_fit, tmp_path):
    path = save_identification(default_fit, tmp_path / "ident.ckpt")
    fit_checkpoint = tmp_path / "fit.ckpt"
    checkpoint = torch.load(path, weights_only=True)
    del checkpoint[CHECKPOINT_KEY]["identification"]  # what a fit by the paper recipe writes
    torch.save(checkpoint, fit_checkpoint)
    with pytest.raises(CheckpointError, match="holds no identification .* load_phs_checkpoint"):
        load_identification(fit_checkpoint)
    (tmp_path / "text.ckpt").write_text("not a zip")
    with pytest.raises(CheckpointError, match="not a phs_torch checkpoint or is damaged"):
        load_identification(tmp_path / "text.ckpt")
    with pytest.raises(CheckpointNotFoundError, match="not found"):
        load_identification(tmp_path / "missing.ckpt")
    with pytest.raises(ValueError, match="`structure_spec` does not describe"):
        save_identification(default_fit, tmp_path / "x.ckpt", structure_spec={"n": 2, "J": J2})
    with pytest.raises(ValueError, match="`map_location` must name a torch device"):
        load_identification(path, map_location="nowhere")

    class Damping(torch.nn.Module):  # R(x): no spec describes it
        def forward(self, x):
            return torch.diag_embed(torch.stack([torch.zeros_like(x[..., 0]), 0.1 + x[..., 0] ** 2], -1))

    state_dependent = PHSStructure(2, J=J2, R=Damping())
    with pytest.raises(ValueError, match="its R is a Damping .* cannot be saved"):
        save_identification(type(default_fit)(default_fit.model, state_dependent, default_fit.standardisation,
                                              default_fit.estimate), tmp_path / "x.ckpt")


def test_the_file_holds_the_fixed_values_too(tmp_path):
    """The magnet (fixed J and G = (0, 1)^T, learned r): the spec (numpy in it, stored as lists) rebuilds the
    fixed G, so the regression targets dx - G u and every prediction are the saved ones; a spec whose fixed G
    differs is refused."""
    data = magnet_data(num_points=201)
    spec = {"n": 2, "J": np.array(J2), "R": {"diagonal": [0.0, 1.0], "learnable": [False, True]}, "G": [[0.0], [1.0]]}
    magnet = PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 1.0], learnable=[False, True]), G=[[0.0], [1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(torch.as_tensor(data["t"]), torch.as_tensor(data["x"]), magnet, torch.as_tensor(data["u"]))
    before = _predictions(ident)
    path = save_identification(ident, tmp_path / "magnet.ckpt", structure_spec=spec)
    loaded = load_identification(path)
    probe = torch.zeros(1, 2, dtype=D64)
    assert torch.equal(loaded.structure.input_matrix(probe), magnet.input_matrix(probe))
    assert read_checkpoint(path)["hyper_parameters"]["structure"]["J"] == J2
    _assert_same(before, _predictions(loaded))
    with pytest.raises(ValueError, match="a different n, m, fixed value"):
        save_identification(ident, tmp_path / "x.ckpt", structure_spec={**spec, "G": [[0.0], [3.0]]})


@pytest.mark.parametrize("structure", [
    PHSStructure(3, J=SkewSymmetricMatrix(3, [1.0, 0.0, -2.0], learnable=[True, False, True]),
                 R=DiagonalDissipation(3, [0.0, 0.5, 0.2], learnable=[False, True, True]),
                 G=InputMatrix([[0.0, 1.0], [1.0, 0.0], [0.3, 0.0]], 3, learnable=[[False, True], [True, False], [False, False]])),
    PHSStructure(2, J=J2, R=FactorDissipation(2, [[0.4, 0.1], [0.1, 0.3]]), G=[[0.0], [2.0]]),
    PHSStructure(2, J=J2),
], ids=["learnable J, R, G", "factor R", "fixed"])
def test_the_spec_of_a_built_structure_rebuilds_it(structure):
    """build_structure(structure_spec(s)) has s's buffers and parameters; after a learned entry moves, its spec
    still rebuilds the buffers (the learned value comes with the state dict)."""
    with torch.no_grad():
        for p in structure.parameters():
            p.add_(0.05)
    rebuilt = build_structure(structure_spec(structure))
    mine, theirs = structure.state_dict(), rebuilt.state_dict()
    learned = {name for name, _ in structure.named_parameters()}
    assert mine.keys() == theirs.keys()
    for key in mine:
        assert mine[key].shape == theirs[key].shape, key
        if key not in learned:
            assert torch.equal(mine[key], theirs[key]), key
    rebuilt.load_state_dict(mine)
    x = torch.randn(4, structure.n, dtype=D64)
    assert torch.equal(rebuilt.interconnection(x), structure.interconnection(x))
    assert torch.equal(rebuilt.dissipation(x), structure.dissipation(x))
    if structure.m:
        assert torch.equal(rebuilt.input_matrix(x), structure.input_matrix(x))
