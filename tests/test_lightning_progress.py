"""Progress: the exact fit shows a bar over its L-BFGS iterations (to max_iter) with the loss and evaluations (only when the
Trainer's progress bar is on); the rollout bar follows the solver's time and changes no number."""

from __future__ import annotations

import re
import warnings

import lightning.pytorch as pl
import pytest
import torch

from phs_torch.dynamics import rollout
from phs_torch.lightning import ExactPHSLightningModule, PHSDataModule, TimeBar
from phs_torch.systems import magnet_oscillator

torch.set_num_threads(1)

MAGNET = {"n": 2, "J": [[0, 1], [-1, 0]], "R": {"diagonal": [0, 1.0], "learnable": [False, True]}, "G": [[0], [1]]}


@pytest.mark.parametrize("enabled", [True, False])
def test_lbfgs_bar_counts_the_iterations(tmp_path, capsys, enabled):
    module = ExactPHSLightningModule(MAGNET, max_iter=15)
    trainer = pl.Trainer(precision="64-true", accelerator="cpu", devices=1, max_epochs=1, logger=False,
                         enable_progress_bar=enabled, enable_model_summary=False, enable_checkpointing=False,
                         num_sanity_val_steps=0, default_root_dir=str(tmp_path))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(module, datamodule=PHSDataModule(source="magnet", source_options={"num_points": 41}))
    out = capsys.readouterr().out
    assert trainer.global_step == 1 and module.evaluations > 3  # one L-BFGS step, many evaluations
    if not enabled:
        assert "L-BFGS" not in out
        return
    # the bar counts L-BFGS iterations up to max_iter (15), the evaluations (line search included) beside
    assert re.search(r"L-BFGS step 1: +0%\|[^|]*\| 0/15 ", out)
    final = re.findall(r"L-BFGS step 1: 100%\|[^|]*\| (\d+)/(\d+) \[[^]]*loss=([-\d.e]+), evaluations=(\d+)\]", out)
    assert module.first_fit_evaluations > 3  # the one recipe's first fit (on a thinned subset) is not the step's
    assert final and final[-1][0] == final[-1][1] == str(module.iterations)
    assert final[-1][3] == str(module.evaluations - module.first_fit_evaluations)
    assert float(final[-1][2]) == pytest.approx(module.final_loss, rel=1e-5)


def test_time_bar_follows_the_solver_and_changes_nothing(capsys):
    field = magnet_oscillator().vector_field()
    t = torch.linspace(0, 5, 51, dtype=torch.float64)
    x0 = torch.tensor([-3.0, 0.0], dtype=torch.float64)
    bar = TimeBar(0.0, 5.0, "test")
    with torch.no_grad():
        watched = rollout(bar.field(field), x0, t)
    bar.close()
    with torch.no_grad():
        assert torch.equal(watched, rollout(field, x0, t))
    assert bar._reached == 5.0  # clipped to the span: dopri5's last step goes past t_end
    assert "test: 100%" in capsys.readouterr().out
    seen = []
    signal = TimeBar(0.0, 1.0, enabled=False).signal(lambda s: seen.append(float(s)) or torch.zeros(1))
    signal(torch.tensor(0.5))
    assert seen == [0.5]
