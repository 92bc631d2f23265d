"""PHSDataModule: npz/csv trajectory files, known-system sources, splits, loaders, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from phs_torch.errors import ConfigError
from phs_torch.errors import DataFileError
from phs_torch.lightning import PHSDataModule
from phs_torch.trajectories import write_trajectory_file
from phs_torch.systems import coupled_msd_data, magnet_data

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def magnet_arrays():
    return magnet_data(num_points=61, t_end=6.0)


@pytest.fixture(scope="module")
def msd_arrays():
    return coupled_msd_data(num_trajectories=4, num_points=25, t_end=6.0)


def test_npz_csv_and_source_give_the_same_data(tmp_path, magnet_arrays):
    npz = write_trajectory_file(tmp_path / "m.npz", magnet_arrays)
    csv = write_trajectory_file(tmp_path / "m.csv", magnet_arrays)
    header = csv.read_text().splitlines()[0]
    assert header == "t,x0,x1,u0,x_true0,x_true1"
    modules = [
        PHSDataModule(path=str(npz)),
        PHSDataModule(path=str(csv)),
        PHSDataModule(source="magnet", source_options={"num_points": 61, "t_end": 6.0}),
    ]
    for dm in modules:
        dm.setup("fit")
    ref = modules[0].train_data
    assert ref.x.shape == (61, 2) and ref.u.shape == (61, 1) and ref.x.dtype == torch.float64
    assert modules[0].n == 2 and modules[0].m == 1
    for dm in modules[1:]:
        torch.testing.assert_close(dm.train_data.x, ref.x, rtol=0, atol=1e-12)
        torch.testing.assert_close(dm.train_data.dx, ref.dx, rtol=0, atol=1e-10)
        torch.testing.assert_close(dm.train_data.u, ref.u, rtol=0, atol=0)
    assert modules[0].val_data is None and modules[0].val_dataloader() == []
    # full batch: one batch of all N points, in file order
    batches = list(modules[0].train_dataloader())
    assert len(batches) == 1 and batches[0]["x"].shape == (61, 2)
    assert torch.equal(batches[0]["x"], ref.x) and torch.equal(batches[0]["dx_var"], ref.regression_noise)
    assert modules[0].setup_seconds is not None


def test_trajectory_split_minibatches_and_measured_derivatives(tmp_path, msd_arrays):
    path = write_trajectory_file(tmp_path / "msd.npz", msd_arrays)
    dm = PHSDataModule(path=str(path), val_fraction=0.25, batch_size=16, states="observed", split_seed=1)
    assert len(dm.val_ids) == 1 and sorted(dm.train_ids + dm.val_ids) == [0, 1, 2, 3]
    dm.setup("fit")
    assert dm.train_data.x.shape == (75, 4) and dm.val_data.x.shape == (25, 4) and dm.train_data.u.shape == (75, 2)
    k = dm.val_ids[0]
    torch.testing.assert_close(dm.val_data.x, torch.as_tensor(msd_arrays["x"][msd_arrays["trajectory"] == k]))  # observed
    batches = list(dm.train_dataloader())
    assert [b["x"].shape[0] for b in batches] == [16, 16, 16, 16, 11]
    assert not torch.equal(torch.cat([b["x"] for b in batches]), dm.train_data.x)  # shuffled
    assert len(list(dm.val_dataloader())) == 2
    # explicit validation ids and measured derivatives (from a csv with dx columns)
    arrays = dict(msd_arrays, dx=np.ones_like(msd_arrays["x"]), dx_var=np.full_like(msd_arrays["x"], 0.01))
    csv = write_trajectory_file(tmp_path / "msd.csv", arrays)
    dm = PHSDataModule(path=str(csv), val_trajectories=[3, 0], derivatives="measured")
    assert dm.val_ids == [0, 3] and dm.train_ids == [1, 2]
    dm.setup()
    assert torch.equal(dm.train_data.dx, torch.ones(50, 4, dtype=torch.float64))
    assert torch.allclose(dm.train_data.dx_var, torch.full((50, 4), 0.01, dtype=torch.float64))


def _fails(match: str, **kwargs):
    with pytest.raises(ConfigError) as info:
        PHSDataModule(**kwargs)
    assert match in str(info.value), str(info.value)
    return str(info.value)


def test_bad_npz_files_name_the_key_and_file(tmp_path, magnet_arrays):
    def write(name, **changes):
        arrays = {k: v for k, v in {**magnet_arrays, **changes}.items() if v is not None}
        return str(write_trajectory_file(tmp_path / name, arrays))

    msg = _fails("`x` missing", path=write("nox.npz", x=None))
    assert "nox.npz" in msg
    x = magnet_arrays["x"].copy()
    x[7, 1] = np.nan
    assert "row 7" in _fails("`x` contains 1 NaN/inf", path=write("nan.npz", x=x))
    _fails("`u` must have N = 61 rows", path=write("u.npz", u=magnet_arrays["u"][:50]))
    _fails("`dx` must have 2 columns", path=write("dx.npz", dx=np.zeros((61, 3))))
    _fails("`t` must have shape (N,)", path=write("t.npz", t=np.zeros((61, 2))))
    t = magnet_arrays["t"].copy()
    t[[10, 11]] = t[[11, 10]]
    _fails("`t` must be strictly increasing within a trajectory; row 11", path=write("sorted.npz", t=t))
    _fails("`trajectory` must hold integer ids", path=write("ids.npz", trajectory=np.full(61, 0.5)))
    _fails("`dx_var` given without `dx`", path=write("var.npz", dx_var=np.ones((61, 2))))
    _fails("file not found", path=str(tmp_path / "missing.npz"))
    (tmp_path / "data.txt").write_text("1 2 3")
    _fails("unsupported file type", path=str(tmp_path / "data.txt"))
    (tmp_path / "broken.npz").write_text("not a zip")
    _fails("not an .npz archive", path=str(tmp_path / "broken.npz"))


def test_bad_csv_files_name_the_column(tmp_path):
    def csv(name, text):
        p = tmp_path / name
        p.write_text(text)
        return str(p)

    rows = "\n".join(f"{0.1 * i},{i},{-i}" for i in range(5))
    _fails("missing column `t`", path=csv("a.csv", "time,x0,x1\n" + rows))
    _fails("missing state columns", path=csv("b.csv", "t,y0,y1\n" + rows))
    _fails("must be numbered x0 .. x1 (or x1 .. x2) without gaps", path=csv("c.csv", "t,x0,x2\n" + rows))
    _fails("column `x1`, line 3: not a number: 'abc'", path=csv("d.csv", "t,x0,x1\n0,1,2\n0.1,1,abc\n0.2,1,1\n"))
    _fails("column `x0`, line 2: NaN/inf", path=csv("e.csv", "t,x0,x1\n0,nan,2\n0.1,1,1\n0.2,1,1\n"))
    _fails("line 3 has 2 fields", path=csv("f.csv", "t,x0,x1\n0,1,2\n0.1,1\n"))
    _fails("the first row must be a header", path=csv("g.csv", rows))
    _fails("duplicate column", path=csv("h.csv", "t,x0,x0\n" + rows))
    with pytest.warns(UserWarning, match=r"\['note'\] are not trajectory data .* and are ignored"):
        dm = PHSDataModule(path=csv("ok.csv", "t,x0,x1,note\n" + "\n".join(f"{0.1 * i},{i},{-i},hello" for i in range(5))))
    assert dm.n == 2 and dm.m == 0  # an unknown column is ignored, and named
    four = "\n".join(f"{i % 2},{0.1 * i},{i},{-i}" for i in range(6))
    for bad in ("trajectroy", "Trajectory", "traj"):  # read on, it would merge the trajectories: refused
        _fails(f"['{bad}'] look like misspelt known columns", path=csv(f"{bad}.csv", f"{bad},t,x0,x1\n" + four))
    _fails("['u_0'] look like misspelt", path=csv("u_0.csv", "t,x0,x1,u_0\n" + rows.replace("\n", ",1\n") + ",1"))
    one_based = PHSDataModule(path=csv("one.csv", "t,x1,x2,u1\n" + "\n".join(f"{0.1 * i},{i},{-i},{i * i}" for i in range(5))))
    zero_based = PHSDataModule(path=csv("zero.csv", "t,x0,x1,u0\n" + "\n".join(f"{0.1 * i},{i},{-i},{i * i}" for i in range(5))))
    assert one_based.n == 2 and one_based.m == 1  # numbered from 1, as the plots and summaries name the states
    for a, b in zip(one_based.trajectories.x, zero_based.trajectories.x):
        assert np.array_equal(a, b)


def test_bad_options(tmp_path, magnet_arrays):
    path = str(write_trajectory_file(tmp_path / "m.npz", magnet_arrays))
    _fails("data.val_fraction: the validation split is by trajectory", path=path, val_fraction=0.2)
    _fails("data.val_fraction: must be in [0, 1)", path=path, val_fraction=1.5)
    _fails("data.val_trajectories: ids [5]", path=path, val_trajectories=[5])
    _fails("data.val_trajectories: every trajectory is held out", path=path, val_trajectories=[0])
    _fails("data.source: unknown known system 'pendulum'", source="pendulum")
    _fails("data.path: give a trajectory file", )
    _fails("data.source_options", source="magnet", source_options={"bogus": 1})
    _fails("data.derivatives: 'measured' but", path=path, derivatives="measured")
    _fails("data.batch_size", path=path, batch_size=0)
    _fails("data.first_points", path=path, first_points=2)
    _fails("data.noise_scale", path=path, noise_scale=0.0)
    _fails("data.noise_scale", path=path, noise_scale="big")
    assert isinstance(DataFileError("x"), ConfigError)


def test_magnet_num_points_alone_keeps_the_papers_step():
    """num_points without t_end: the first points of the paper's data set, every 0.1 s (noise included)."""
    paper = magnet_data()
    first = magnet_data(num_points=201)
    np.testing.assert_allclose(first["t"], np.arange(201) * 0.1, rtol=0, atol=1e-12)
    for key in ("t", "x", "u", "x_true"):
        np.testing.assert_array_equal(first[key], paper[key][:201])
    longer = magnet_data(num_points=601)  # beyond the paper's 501: the same step, a longer horizon
    assert longer["t"][-1] == pytest.approx(60.0) and np.diff(longer["t"]).max() == pytest.approx(0.1)
    spread = magnet_data(num_points=21, t_end=5.0)  # with t_end: spread over 0..t_end
    assert spread["t"][-1] == 5.0 and spread["t"][1] == pytest.approx(0.25)
    for bad in ({"num_points": 2}, {"num_points": 2.5}, {"t_end": -1.0}):
        with pytest.raises(ConfigError, match="data.source_options"):
            magnet_data(**bad)


def test_known_case_and_data_name(tmp_path, magnet_arrays):
    simulated = PHSDataModule(source="magnet", source_options={"num_points": 31})
    assert simulated.known_case is not None and simulated.known_case.name == "magnet" and simulated.data_name == "magnet"
    path = write_trajectory_file(tmp_path / "my_run.npz", magnet_arrays)
    from_file = PHSDataModule(path=str(path), source="magnet")  # a path wins over a source
    assert from_file.known_case is None and from_file.data_name == "my_run"


def test_shuffled_minibatches_follow_the_epoch_seeded_order(magnet_arrays, tmp_path):
    dm = PHSDataModule(path=str(write_trajectory_file(tmp_path / "m.npz", magnet_arrays)), batch_size=16, shuffle_seed=3)
    loader = dm.train_dataloader()
    x = dm.train_data.x
    orders = []
    for epoch in (0, 1, 0):
        loader.sampler.set_epoch(epoch)
        orders.append(torch.cat([b["x"] for b in loader]))
    assert torch.equal(orders[0], orders[2]) and not torch.equal(orders[0], orders[1])
    perm = torch.randperm(61, generator=torch.Generator().manual_seed(3))
    assert torch.equal(orders[0], x[perm])
