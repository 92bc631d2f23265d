"""Lightning integration: LightningModules, the trajectory DataModule, callbacks, runs, safe checkpoint loading.

* :class:`PHSLightningModule`: base class and shared prediction interface
  (``predict_hamiltonian``, ``predict_derivative``, ``rollout``, ``sample_hamiltonians``);
* :class:`ExactPHSLightningModule`: exact GP-PHS, full batch, L-BFGS (with a progress bar over its
  loss evaluations);
* :class:`VariationalPHSLightningModule`: sparse variational GP-PHS, minibatch ELBO;
* :class:`PHSDataModule`: ``.npz``/``.csv`` trajectories or a simulated known system, minibatches in
  an order that a resumed run repeats (:class:`EpochSeededSampler`);
* :class:`KnownSystemMetrics`: learned R, H RMSE, trajectory MSE against the known system the data
  came from; :class:`FitSummaryWriter` / :func:`fit_summary`: learned entries with standard errors,
  kernel scalars, noise, the optimiser's end, warnings; :class:`RandomStateCheckpoint`: random
  states in checkpoints; :class:`PredictionFileWriter`: ``predictions.npz`` of ``trainer.predict``;
* :func:`allocate_version`, :class:`RunCSVLogger`: run folders no other run takes, logs that a
  resumed run continues;
* :func:`load_phs_checkpoint`: rebuild a trained module from its checkpoint (allowlisted classes only);
  :func:`save_identification` / :func:`load_identification`: an :func:`~phs_torch.training.identify` result in the
  same checkpoint format.

The ``phs-torch`` command is :mod:`phs_torch.cli`.
"""

from .base import CHECKPOINT_KEY, PHSLightningModule
from .callbacks import KnownSystemMetrics, PredictionFileWriter, RandomStateCheckpoint, known_system_metrics
from .checkpoint import (
    CheckpointError,
    check_hyperparameter_names,
    checkpoint_class,
    load_phs_checkpoint,
    read_checkpoint,
    register_checkpoint_class,
)
from .datamodule import EpochSeededSampler, PHSDataModule, PHSPointDataset, read_trajectory_source
from .exact import ExactPHSLightningModule
from .identification import load_identification, save_identification
from .progress import EvaluationBar, TimeBar
from .runs import RunCSVLogger, allocate_version, is_rank_zero_process, latest_checkpoint, run_directory, version_of
from .summary import FitSummary, FitSummaryWriter, LearnedEntry, fit_summary, learned_entries
from .variational import VariationalPHSLightningModule

__all__ = [
    "CHECKPOINT_KEY",
    "CheckpointError",
    "EpochSeededSampler",
    "EvaluationBar",
    "ExactPHSLightningModule",
    "FitSummary",
    "FitSummaryWriter",
    "KnownSystemMetrics",
    "LearnedEntry",
    "PHSDataModule",
    "PHSLightningModule",
    "PHSPointDataset",
    "PredictionFileWriter",
    "RandomStateCheckpoint",
    "RunCSVLogger",
    "TimeBar",
    "VariationalPHSLightningModule",
    "allocate_version",
    "check_hyperparameter_names",
    "checkpoint_class",
    "fit_summary",
    "is_rank_zero_process",
    "known_system_metrics",
    "latest_checkpoint",
    "learned_entries",
    "load_identification",
    "load_phs_checkpoint",
    "read_checkpoint",
    "read_trajectory_source",
    "register_checkpoint_class",
    "run_directory",
    "save_identification",
    "version_of",
]
