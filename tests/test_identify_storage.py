"""Saving and loading an Identification: every prediction of the loaded one equals the saved one's bit for bit
(H, rollouts, sampled bands, standard errors, relative energies), for the default fit, a polynomial basis and a
Matern prior on H; the errors-in-variables covariance is stored by its per-trajectory blocks; wrong files and
structures of another form are refused with the argument named."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from phs_torch.bands import sample_identified
from phs_torch.structure import DiagonalDissipation, PHSStructure
from phs_torch.systems import magnet_data
from phs_torch.training import (
    IdentificationFileError,
    identify,
    load_identification,
    read_identification_file,
    save_identification,
)
from phs_torch.noise import diagonal_blocks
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
           "se": ident.entry_standard_errors(), "R": ident.structure.dissipation().detach().clone()}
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
    path = save_identification(ident, tmp_path / "ident.pt", structure_spec=SPEC)
    fresh = _structure()
    loaded = load_identification(path, fresh)
    assert fresh.dissipation()[1, 1] == ident.structure.dissipation()[1, 1]  # the new structure holds the learned r
    _assert_same(before, _predictions(loaded, bands))
    assert loaded.warnings == ident.warnings and loaded.info == ident.info and loaded.seconds == ident.seconds
    from_spec = load_identification(path)  # the structure rebuilt from the saved spec
    _assert_same(before, _predictions(from_spec, bands))


def test_the_covariance_is_stored_by_its_trajectory_blocks(default_fit, tmp_path):
    path = save_identification(default_fit, tmp_path / "ident.pt")
    blocks = read_identification_file(path)["payload"]["dense_noise"]["blocks"]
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


def test_wrong_files_and_structures_are_refused(default_fit, tmp_path):
    path = save_identification(default_fit, tmp_path / "ident.pt")
    with pytest.raises(IdentificationFileError, match="saved without a structure spec"):
        load_identification(path)
    with pytest.raises(IdentificationFileError, match="`structure`: n = 3"):
        load_identification(path, PHSStructure(3, R=DiagonalDissipation(3, learnable=True)))
    with pytest.raises(IdentificationFileError, match="does not have the form"):  # r fixed: no learnable entry
        load_identification(path, PHSStructure(2, J=J2, R=[[0.0, 0.0], [0.0, 0.1]]))
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(IdentificationFileError, match="not an identification file"):
        load_identification(other)
    (tmp_path / "text.pt").write_text("not a zip")
    with pytest.raises(IdentificationFileError, match="not a torch.save archive"):
        load_identification(tmp_path / "text.pt")
    with pytest.raises(IdentificationFileError, match="not found"):
        load_identification(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="`structure_spec` does not describe"):
        save_identification(default_fit, tmp_path / "x.pt", structure_spec={"n": 2, "J": J2})


def test_the_file_holds_the_fixed_values_too(tmp_path):
    """The magnet (fixed J and G = (0, 1)^T, learned r): loaded into a structure whose fixed G differs, the
    file's G wins, so the regression targets dx - G u and every prediction are the saved ones."""
    data = magnet_data(num_points=201)
    spec = {"n": 2, "J": np.array(J2), "R": {"diagonal": [0.0, 1.0], "learnable": [False, True]}, "G": [[0.0], [1.0]]}
    magnet = PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 1.0], learnable=[False, True]), G=[[0.0], [1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(torch.as_tensor(data["t"]), torch.as_tensor(data["x"]), magnet, torch.as_tensor(data["u"]))
    before = _predictions(ident)
    path = save_identification(ident, tmp_path / "magnet.pt", structure_spec=spec)  # numpy in the spec: stored as lists
    other = PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 1.0], learnable=[False, True]), G=[[0.0], [3.0]])
    loaded = load_identification(path, other)
    probe = torch.zeros(1, 2, dtype=D64)
    assert torch.equal(other.input_matrix(probe), magnet.input_matrix(probe))
    _assert_same(before, _predictions(loaded))
    _assert_same(before, _predictions(load_identification(path)))
    with pytest.raises(ValueError, match="a different n, m, fixed value"):
        save_identification(ident, tmp_path / "x.pt", structure_spec={**spec, "G": [[0.0], [3.0]]})
