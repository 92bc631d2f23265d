"""Every bad command-line input, config value, data file, input file and checkpoint gives one line that
names the option, field or file (exit code 2), no traceback, and nothing runs or is written.

The table ``CASES`` is the list of the bad inputs tried: ``(id, arguments, part of the message)``;
``{name}`` in an argument is a file of the ``files`` fixture."""

from __future__ import annotations

import os
import pickle
import sys

import numpy as np
import pytest
import torch

import phs_torch.cli.rollout as rollout_command
import phs_torch.cli.simulate as simulate_command
from phs_torch.lightning import CheckpointError, PHSDataModule, load_phs_checkpoint
from phs_torch.trajectories import write_trajectory_file
from cli_helpers import CONFIG, QUIET, fitted_run, magnet_file, run_checkpoint, run_cli  # noqa: F401

torch.set_num_threads(1)

EVIL = "xmlrpc.server.SimpleXMLRPCServer"  # a stdlib module the test run never imports


class _Payload:
    """Unpickling this runs a shell command: what a malicious checkpoint would hold."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _variant(source: dict, path, **changes) -> str:
    checkpoint = {**source, **changes.pop("top", {})}
    payload = dict(checkpoint.get("phs_torch", {}))
    payload.update(changes.pop("payload", {}))
    checkpoint["phs_torch"] = payload
    if "hparams" in changes:
        checkpoint["hyper_parameters"] = {**checkpoint["hyper_parameters"], **changes.pop("hparams")}
    torch.save(checkpoint, path)
    return str(path)


@pytest.fixture(scope="module")
def files(tmp_path_factory, fitted_run, magnet_file) -> dict[str, str]:
    tmp = tmp_path_factory.mktemp("bad")
    ckpt = run_checkpoint(fitted_run)
    raw = ckpt.read_bytes()
    source = torch.load(ckpt, weights_only=True)
    out = {"ckpt": str(ckpt), "data": str(magnet_file), "dir": str(tmp), "marker": str(tmp / "pwned")}
    (tmp / "empty.ckpt").write_bytes(b"")
    (tmp / "random.ckpt").write_bytes(np.random.default_rng(0).bytes(4096))
    (tmp / "truncated.ckpt").write_bytes(raw[: len(raw) // 2])
    with open(tmp / "pickle.ckpt", "wb") as f:
        pickle.dump({"phs_torch": {"format": 1}, "state_dict": _Payload(out["marker"])}, f)
    torch.save({**source, "extra": _Payload(out["marker"])}, tmp / "zip_objects.ckpt")  # a zip with a pickled object
    out["format2"] = _variant(source, tmp / "format2.ckpt", payload={"format": 2})
    out["evil_class"] = _variant(source, tmp / "evil_class.ckpt", payload={"class_path": EVIL})
    out["evil_hparams"] = _variant(source, tmp / "evil_hparams.ckpt", hparams={"_class_path": EVIL})
    out["bad_hparam"] = _variant(source, tmp / "bad_hparam.ckpt", hparams={"max_iter": "abc"})
    out["extra_hparam"] = _variant(source, tmp / "extra_hparam.ckpt", hparams={"max_iters": 30})
    nophs = dict(source)
    nophs.pop("phs_torch")
    torch.save(nophs, tmp / "nophs.ckpt")
    (tmp / "folder.ckpt").mkdir()
    x = magnet_file
    arrays = dict(np.load(x))
    arrays["x"][5, 1] = np.nan
    write_trajectory_file(tmp / "nan.npz", {k: arrays[k] for k in ("t", "x", "u")})
    t = np.linspace(0.0, 2.0, 21)
    u = 0.1 * np.sin(t)
    inputs = {
        "in_ok": {"t": t, "u": u},
        "in_nan": {"t": t, "u": np.where(t > 1, np.nan, u)},
        "in_no_t": {"time": t, "u": u},
        "in_no_u": {"t": t},
        "in_m2": {"t": t, "u": np.stack([u, u], 1)},
        "in_unsorted": {"t": t[[0, 1, 3, 2, *range(4, 21)]], "u": u},
        "in_x0": {"t": t, "u": u, "x0": np.zeros(3)},
        "in_len": {"t": t, "u": u[:-1]},
        "in_object": {"t": t, "u": np.array([object()] * 21, dtype=object)},
    }
    for name, values in inputs.items():
        np.savez(tmp / f"{name}.npz", **values)
        out[name] = str(tmp / f"{name}.npz")
    (tmp / "in_text.npz").write_text("t,u\n0,1\n")
    out["in_text"] = str(tmp / "in_text.npz")
    out.update({name: str(tmp / f"{name}.ckpt") for name in ("empty", "random", "truncated", "pickle", "zip_objects", "nophs",
                                                        "folder")})
    out["nan"] = str(tmp / "nan.npz")
    return out


FIT = ["fit", "--config", CONFIG, *QUIET]
ROLL = ["rollout", "--ckpt_path", "{ckpt}", "--progress", "false", "--plot", "false", "--out", "{dir}/r.npz"]
SIM = ["simulate", "--ckpt_path", "{ckpt}", "--progress", "false", "--plot", "false", "--out", "{dir}/s.npz"]
DAMAGED = "is not a phs_torch checkpoint or is damaged"

CASES = [
    # fit: configs, data, options
    ("R diagonal length", [*FIT, "--model.init_args.structure", "{n: 2, J: [[0, 1], [-1, 0]], R: {diagonal: [0, 1, 2]}, G: [[0], [1]]}"],
     "structure.R.diagonal: expected 2 numbers"),
    ("J not skew", [*FIT, "--model.init_args.structure", "{n: 2, J: [[0, 1], [1, 0]], G: [[0], [1]]}"], "structure.J: must be skew"),
    ("G learnable mask", [*FIT, "--model.init_args.structure", "{n: 2, G: {matrix: [[0], [1]], learnable: [[1], [0]]}}"],
     "structure.G.learnable"),
    ("data file missing", [*FIT, "--data.path", "missing.npz"], "data.path: file not found: missing.npz"),
    ("data file with NaN", [*FIT, "--data.path", "{nan}"], "NaN"),
    ("validation needs trajectories", [*FIT, "--data.val_fraction", "0.5", "--data.source_options", "{num_points: 31}"],
     "data.val_fraction: the validation split is by trajectory"),
    ("max_iter 0", [*FIT, "--model.init_args.max_iter", "0"], "model.max_iter: must be a positive int"),
    ("batch_size 0", [*FIT, "--data.batch_size", "0"], "data.batch_size: must be a positive int or null"),
    ("num_points 2", [*FIT, "--data.source_options", "{num_points: 2}"], "data.source_options.num_points: must be an int >= 3"),
    ("unknown source option", [*FIT, "--data.source_options", "{num_point: 50}"], "data.source_options:"),
    ("unknown known system", [*FIT, "--data.source", "pendulum"], "data.source: unknown known system 'pendulum'"),
    ("unknown metrics system", [*FIT, "--known_system.system", "pendulum"], "KnownSystemMetrics.system: unknown known system"),
    ("n of the data", ["fit", "--config", "coupled_msd_exact", "--data.path", "{data}", "--data.val_fraction", "0", *QUIET],
     "structure.n: is 4 but the data have 2"),
    ("unknown option", [*FIT, "--data.pth", "x.npz"], "data.pth"),
    ("unknown config", ["fit", "--config", "magnet_exakt"], "config: no file 'magnet_exakt', and no shipped config"),
    ("num_threads 0", [*FIT, "--num_threads", "0"], "num_threads: must be a positive int"),
    ("unknown command", ["fitt", "--config", CONFIG], "unknown command 'fitt'"),
    # fit: checkpoints (checked before any data are read)
    ("ckpt missing", [*FIT, "--ckpt_path", "nothing.ckpt"], "ckpt_path: checkpoint not found: nothing.ckpt"),
    ("ckpt empty", [*FIT, "--ckpt_path", "{empty}"], f"{DAMAGED} (the file is empty)"),
    ("ckpt random bytes", [*FIT, "--ckpt_path", "{random}"], f"{DAMAGED} (not a complete zip archive"),
    ("ckpt truncated", [*FIT, "--ckpt_path", "{truncated}"], f"{DAMAGED} (not a complete zip archive"),
    ("ckpt pickle payload", [*FIT, "--ckpt_path", "{pickle}"], f"{DAMAGED} (it is a bare pickle file"),
    ("ckpt zip with objects", [*FIT, "--ckpt_path", "{zip_objects}"], "Python objects other than tensors and plain containers"),
    ("ckpt format 2", [*FIT, "--ckpt_path", "{format2}"], "unsupported phs_torch checkpoint format 2 (this version reads format 1)"),
    ("ckpt of another library", [*FIT, "--ckpt_path", "{nophs}"], "is not a phs_torch checkpoint (no `phs_torch` entry)"),
    ("ckpt naming another class", [*FIT, "--ckpt_path", "{evil_class}"], f"its class '{EVIL}' is not a phs_torch LightningModule"),
    ("ckpt hparams naming another class", [*FIT, "--ckpt_path", "{evil_hparams}"], f"its hyperparameters name the class '{EVIL}'"),
    ("ckpt is a folder", [*FIT, "--ckpt_path", "{folder}"], "is a directory, not a checkpoint file"),
    ("ckpt last without runs", [*FIT, "--ckpt_path", "last"], "ckpt_path: 'last': no checkpoint of this run"),
    # rollout
    ("rollout ckpt random", ["rollout", "--ckpt_path", "{random}", "--x0", "[0, 0]"], DAMAGED),
    ("rollout u length", [*ROLL, "--x0", "[-3, 0]", "--u", "[0.1, 0.2]"], "u: must be 1 finite number(s), one per input"),
    ("rollout x0 ragged", [*ROLL, "--x0", "[[-3, 0], [1]]"], "x0: every initial state needs n = 2 numbers; got rows of lengths [2, 1]"),
    ("rollout x0 length", [*ROLL, "--x0", "[1, 2, 3]"], "x0: must be 2 numbers"),
    ("rollout x0 not finite", [*ROLL, "--x0", "[.inf, 0]"], "x0: must be finite"),
    ("rollout method", [*ROLL, "--x0", "[-3, 0]", "--method", "rk5"], "method: unknown ODE solver 'rk5'"),
    ("rollout odd num_features", [*ROLL, "--x0", "[-3, 0]", "--num_samples", "4", "--num_features", "7"],
     "num_features: must be a positive even number"),
    ("rollout huge grid", [*ROLL, "--x0", "[-3, 0]", "--t_end", "1e12", "--dt", "1e-3"], "PB of memory, more than 50 %"),
    ("rollout negative rtol", [*ROLL, "--x0", "[-3, 0]", "--rtol=-1e-6"], "rtol: must be a positive tolerance"),
    ("rollout negative atol", [*ROLL, "--x0", "[-3, 0]", "--atol=-1e-9"], "atol: must be a positive tolerance"),
    ("rollout dt 0", [*ROLL, "--x0", "[-3, 0]", "--dt", "0"], "dt: must be positive"),
    ("rollout t_end before t_start", [*ROLL, "--x0", "[-3, 0]", "--t_start", "5", "--t_end", "1"], "t_end: must be larger than t_start"),
    ("rollout infinite t_end", [*ROLL, "--x0", "[-3, 0]", "--t_end", ".inf"], "t_end: must be finite"),
    ("rollout level", [*ROLL, "--x0", "[-3, 0]", "--level", "1.5"], "level: must be in (0, 1)"),
    ("rollout negative samples", [*ROLL, "--x0", "[-3, 0]", "--num_samples", "-1"], "num_samples: must be >= 0"),
    ("rollout device", [*ROLL, "--x0", "[-3, 0]", "--device", "gpu0"], "device: not a torch device: 'gpu0'"),
    ("rollout out suffix", ["rollout", "--ckpt_path", "{ckpt}", "--x0", "[-3, 0]", "--out", "r.txt"], "out: must end in .npz"),
    ("rollout threads env", [*ROLL, "--x0", "[-3, 0]", "ENV:PHS_TORCH_NUM_THREADS=two"],
     "PHS_TORCH_NUM_THREADS: must be a positive int"),
    ("rollout ckpt unknown hparam", [*ROLL, "--ckpt_path", "{extra_hparam}", "--x0", "[-3, 0]"],
     "extra_hparam.ckpt is damaged: its hyperparameter(s) ['max_iters'] are not arguments of ExactPHSLightningModule"),
    ("rollout overlay missing", [*ROLL, "--x0", "[-3, 0]", "--overlay", "nothing.csv"],
     "overlay: file not found: nothing.csv (a trajectory file with t, x, or 'training')"),
    ("rollout overlay trajectory", [*ROLL, "--x0", "[-3, 0]", "--overlay", "training", "--overlay_trajectory", "3"],
     "overlay_trajectory: "),
    # simulate
    ("simulate input missing", [*SIM, "--input", "nothing.npz"], "input: file not found: nothing.npz"),
    ("simulate input not npz", [*SIM, "--input", "{in_text}"], "not an .npz archive"),
    ("simulate object array", [*SIM, "--input", "{in_object}"], "holds Python objects (an object array), which are never loaded"),
    ("simulate no t", [*SIM, "--input", "{in_no_t}"], "missing key `t` (the sample times); found ['time', 'u']"),
    ("simulate no u", [*SIM, "--input", "{in_no_u}"], "missing key `u` (the input samples, (T, 1))"),
    ("simulate NaN", [*SIM, "--input", "{in_nan}"], "`u` has 10 NaN/inf value(s), the first at index (11,)"),
    ("simulate wrong m", [*SIM, "--input", "{in_m2}"], "`u` has 2 input channel(s) but the model has m = 1"),
    ("simulate unsorted t", [*SIM, "--input", "{in_unsorted}"], "`t` must be strictly increasing; t[2] = 0.3 >= t[3] = 0.2"),
    ("simulate x0 in file", [*SIM, "--input", "{in_x0}"], "`x0` must have shape (2,) for this n = 2 model; got (3,)"),
    ("simulate x0 option", [*SIM, "--input", "{in_ok}", "--x0", "[1, 2, 3]"], "x0: must be 2 numbers"),
    ("simulate u length", [*SIM, "--input", "{in_len}"], "`u` must have shape (T, m) = (21, 1) like `t`; got (20,)"),
    ("simulate method", [*SIM, "--input", "{in_ok}", "--num_samples", "2", "--method", "bogus"], "method: unknown ODE solver"),
]


@pytest.mark.parametrize("args, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_gives_one_clear_line(files, tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)
    argv = []
    for arg in args:
        if arg.startswith("ENV:"):
            key, value = arg[4:].split("=", 1)
            monkeypatch.setenv(key, value)
        else:
            for name, path in files.items():
                arg = arg.replace("{" + name + "}", path)
            argv.append(arg)
    # nothing expensive may start before the checks: reading data, loading or integrating a model
    monkeypatch.setattr(PHSDataModule, "setup", lambda *a, **k: pytest.fail("data were prepared"))
    for command in (rollout_command, simulate_command):
        monkeypatch.setattr(command, "load_phs_checkpoint", lambda *a, **k: pytest.fail("the model was loaded"))
    with pytest.raises(SystemExit) as info:
        run_cli(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err and "weights_only=False" not in err
    assert not (tmp_path / "lightning_logs").exists() and not (tmp_path / "r.npz").exists()
    assert not os.path.exists(files["marker"])  # the malicious pickle never ran


def test_the_table_is_long_enough():
    assert len(CASES) >= 30 and len({c[0] for c in CASES}) == len(CASES)


def test_checkpoint_naming_another_module_imports_nothing(files):
    module = EVIL.rsplit(".", 1)[0]
    if module in sys.modules:
        pytest.skip(f"{module} was imported by something else")
    for name in ("evil_class", "evil_hparams"):
        with pytest.raises(CheckpointError, match="is not a phs_torch LightningModule"):
            load_phs_checkpoint(files[name])
        assert module not in sys.modules and "xmlrpc" not in sys.modules
    for name in ("pickle", "zip_objects"):
        with pytest.raises(CheckpointError, match="Python objects"):
            load_phs_checkpoint(files[name])
    assert not os.path.exists(files["marker"])


def test_hyperparameters_that_do_not_parse_give_one_line_naming_file_and_key(files, tmp_path, monkeypatch, capsys):
    """LightningCLI's instantiator parses a checkpoint's hyperparameters with jsonargparse when the model is
    built: a value of the wrong type is one line naming the checkpoint and the key, not jsonargparse's trace."""
    monkeypatch.chdir(tmp_path)
    message = "bad_hparam.ckpt is damaged: its hyperparameter `max_iter` does not parse (expected int, got 'abc')"
    with pytest.raises(CheckpointError) as info:
        load_phs_checkpoint(files["bad_hparam"])
    assert message in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(SystemExit) as exit_info:
        run_cli(["rollout", "--ckpt_path", files["bad_hparam"], "--x0", "[-3, 0]", "--t_end", "1", "--plot", "false",
                 "--progress", "false", "--out", "r.npz"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and "Traceback" not in err and "Parser key" not in err
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_device_without_cuda(files, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        run_cli([a.replace("{ckpt}", files["ckpt"]).replace("{dir}", files["dir"]) for a in ROLL]
                + ["--x0", "[-3, 0]", "--device", "cuda"])
    assert "device: 'cuda' but CUDA is not available on this machine" in capsys.readouterr().err
