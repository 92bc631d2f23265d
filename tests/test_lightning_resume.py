"""No lost runs: a variational run killed after k epochs and resumed from its last checkpoint ends bit for
bit where the uninterrupted run ends (float64; shuffled minibatches, natural gradients + Adam, cosine
schedule); through the CLI the resumed run continues its own log; two concurrent fits in one directory
keep both models."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import warnings

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from phs_torch.lightning import PHSDataModule, RandomStateCheckpoint, VariationalPHSLightningModule
from cli_helpers import ROOT, run_cli

torch.set_num_threads(1)

MAGNET = {"n": 2, "J": [[0, 1], [-1, 0]], "R": {"diagonal": [0, 1.0], "learnable": [False, True]}, "G": [[0], [1]]}
EPOCHS, KILLED_AFTER = 6, 3


class Killed(Exception):
    pass


class KillAt(pl.Callback):
    """The process dies at the start of epoch ``epoch`` (after the checkpoint of the epoch before)."""

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.current_epoch == self.epoch:
            raise Killed


def _fit(folder, kill: int | None = None, ckpt_path=None) -> tuple[VariationalPHSLightningModule, pl.Trainer]:
    pl.seed_everything(0, verbose=False)  # as the CLI does at every start
    dm = PHSDataModule(source="magnet", source_options={"num_points": 81, "t_end": 16.0}, batch_size=20)
    module = VariationalPHSLightningModule(MAGNET, recipe="paper", num_inducing=12, lr=0.05, natural_lr=0.5, warm_start_points=40)
    callbacks = [ModelCheckpoint(dirpath=folder, filename="last", enable_version_counter=False), RandomStateCheckpoint()]
    if kill is not None:
        callbacks.append(KillAt(kill))
    trainer = pl.Trainer(precision="64-true", accelerator="cpu", devices=1, max_epochs=EPOCHS, logger=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         callbacks=callbacks, default_root_dir=folder)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
        except Killed:
            pass
    return module, trainer


def test_killed_and_resumed_run_is_bit_identical(tmp_path):
    full, full_trainer = _fit(tmp_path / "full")
    _, killed_trainer = _fit(tmp_path / "killed", kill=KILLED_AFTER)
    saved = torch.load(tmp_path / "killed" / "last.ckpt", weights_only=True)
    assert saved["epoch"] == KILLED_AFTER - 1 and killed_trainer.current_epoch == KILLED_AFTER  # killed mid-run
    resumed, resumed_trainer = _fit(tmp_path / "resumed", ckpt_path=tmp_path / "killed" / "last.ckpt")
    assert resumed_trainer.global_step == full_trainer.global_step == EPOCHS * 5 * 2  # 5 batches (81 points), NGD + Adam
    a, b = full.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key  # bit for bit
    assert a["model.covar_module.structure.R.entries.raw_learned"].dtype == torch.float64
    assert float(full_trainer.callback_metrics["train/loss"]) == float(resumed_trainer.callback_metrics["train/loss"])
    # the test can fail: the run killed after 3 epochs is elsewhere
    killed_params = torch.load(tmp_path / "killed" / "last.ckpt", weights_only=True)["state_dict"]
    assert not torch.equal(killed_params["model.variational_strategy._variational_distribution.natural_vec"],
                           a["model.variational_strategy._variational_distribution.natural_vec"])


def _metrics(folder) -> list[dict[str, str]]:
    with open(folder / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_cli_resume_continues_the_run_and_its_log(tmp_path, monkeypatch):
    """Stopped after 2 of 4 epochs (max_epochs) and resumed with max_epochs 4: the same folder, one log of
    epochs 0..3, and the model of the uninterrupted 4-epoch run (constant learning rate: a cosine schedule
    planned over 2 epochs would differ by design)."""
    monkeypatch.chdir(tmp_path)
    common = ["fit", "--config", "magnet_variational", "--data.source_options", "{num_points: 61, t_end: 12.0}",
              "--model.init_args.num_inducing", "12", "--model.init_args.warm_start_points", "30",
              "--model.init_args.schedule", "constant", "--known_system.system", "none",
              "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false"]
    run_cli([*common, "--run_name", "full", "--trainer.max_epochs", "4"])
    run_cli([*common, "--run_name", "cut", "--trainer.max_epochs", "2"])
    cut = tmp_path / "lightning_logs" / "cut" / "version_0"
    ckpt = cut / "checkpoints" / "cut.ckpt"
    run_cli([*common, "--run_name", "cut", "--trainer.max_epochs", "4", "--ckpt_path", str(ckpt)])
    assert sorted(p.name for p in cut.parent.iterdir()) == ["version_0"]
    full = torch.load(tmp_path / "lightning_logs" / "full" / "version_0" / "checkpoints" / "full.ckpt", weights_only=True)
    resumed = torch.load(ckpt, weights_only=True)
    assert resumed["global_step"] == full["global_step"] and resumed["epoch"] == 3
    for key, value in full["state_dict"].items():
        assert torch.equal(resumed["state_dict"][key], value), key
    epochs = sorted({int(r["epoch"]) for r in _metrics(cut) if r.get("train/loss")})
    assert epochs == [0, 1, 2, 3]
    losses = [r["train/loss"] for r in _metrics(cut) if r.get("train/loss")]
    assert losses == [r["train/loss"] for r in _metrics(tmp_path / "lightning_logs" / "full" / "version_0") if r.get("train/loss")]
    step = full["global_step"] // 2  # the step of the checkpoint after 2 of 4 epochs
    assert (cut / "config.yaml").is_file() and (cut / f"config_resumed_step{step}.yaml").is_file()


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX processes")
def test_two_concurrent_fits_in_one_directory_keep_both_models(tmp_path):
    # one thread each: the two processes share the cores; the paper recipe (cheaper) since the test is of the
    # run folders, not of the recipe
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    procs = [
        subprocess.Popen([sys.executable, "-m", "phs_torch", "fit", "--config", "magnet_exact", "--model.init_args.recipe", "paper",
                          "--data.source_options", f"{{num_points: 41, seed: {seed}}}", "--model.init_args.max_iter", "10",
                          "--known_system.system", "none", "--trainer.enable_progress_bar", "false"],
                         cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for seed in (0, 1)
    ]
    outputs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outputs]
    root = tmp_path / "lightning_logs" / "magnet_exact"
    assert sorted(p.name for p in root.iterdir()) == ["version_0", "version_1"]
    seeds = set()
    for version in ("version_0", "version_1"):
        ckpt = torch.load(root / version / "checkpoints" / "magnet_exact.ckpt", weights_only=True)
        seeds.add(ckpt["datamodule_hyper_parameters"]["source_options"]["seed"])
        assert (root / version / "summary.txt").is_file() and (root / version / "metrics.csv").is_file()
    assert seeds == {0, 1}  # each folder holds its own run's model
    printed = {line.split(": ", 1)[1] for out, _ in outputs for line in out.splitlines() if "checkpoint: " in line}
    assert len(printed) == 2
