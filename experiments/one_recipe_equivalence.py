"""The one recipe from Lightning and from Python: ``phs-torch fit``'s module (``ExactPHSLightningModule``, recipe
``robust``) and :func:`phs_torch.identify` on the paper's magnet training set (N = 501, seed 0) run the same step
functions (:mod:`phs_torch.training.recipe`); this prints the largest relative difference of their parameters,
the learned damping and the loss evaluations of each.

    python experiments/one_recipe_equivalence.py          # ~30 s on 2 cores
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import lightning.pytorch as pl
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phs_torch import build_structure, identify  # noqa: E402
from phs_torch.lightning import ExactPHSLightningModule, PHSDataModule  # noqa: E402

SPEC = {"n": 2, "J": [[0, 1], [-1, 0]], "R": {"diagonal": [0, 1.0], "learnable": [False, True]}, "G": [[0], [1]]}


def main() -> None:
    dm = PHSDataModule(source="magnet", source_options={"num_points": 501, "noise_std": 0.15, "seed": 0})
    module = ExactPHSLightningModule(SPEC)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pl.Trainer(precision="64-true", accelerator="cpu", max_epochs=1, logger=False, enable_progress_bar=False,
                   enable_model_summary=False, enable_checkpointing=False).fit(module, datamodule=dm)
        tr = dm.trajectories
        structure = build_structure(SPEC)
        ident = identify(torch.as_tensor(tr.t[0]), torch.as_tensor(tr.x[0]), structure, torch.as_tensor(tr.u[0]))
    ours, theirs = dict(module.model.named_parameters()), dict(ident.model.named_parameters())
    rel = max(float(((ours[k] - p).abs() / p.abs().clamp_min(1e-300)).max()) for k, p in theirs.items())
    print(f"N = 501: {len(theirs)} parameter tensors, largest relative difference Lightning vs identify {rel:.2e}; "
          f"r = {float(module.structure.dissipation()[1, 1]):.6f} vs {float(structure.dissipation()[1, 1]):.6f} "
          f"(true 0.1); loss evaluations {module.evaluations} vs {ident.info['evaluations']}")


if __name__ == "__main__":
    main()
