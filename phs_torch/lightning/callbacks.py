"""The library's Lightning callbacks.

* :class:`KnownSystemMetrics`: evaluation against the known system the data were simulated from, at the end of
  training.
* :class:`RandomStateCheckpoint`: the random number generators' states in checkpoints, restored on resume.
  Lightning's checkpoints hold the model, the optimizers, the schedulers, the loops' progress and the callbacks'
  states, but not the random states of torch, numpy and Python: a resumed run would continue with the generators
  as ``seed_everything`` left them at the start. The states are stored as tensors and plain lists, so that
  ``torch.load(weights_only=True)`` reads them (Lightning's private ``_collect_rng_states`` keeps numpy's as an
  ``ndarray``, which a ``weights_only`` load refuses; hence this small class).
* :class:`PredictionFileWriter`: ``predictions.npz`` of ``trainer.predict`` (``phs-torch predict``) in the run
  folder. Lightning returns the predictions to the caller and writes nothing, so on the command line they would be
  lost; the writer (a ``BasePredictionWriter``) concatenates the batches of :meth:`PHSLightningModule.predict_step`:
  ``x (N, n)``, ``dx_mean (N, n)``, ``dx_var (N, n)``, ``H_mean (N,)``, ``H_var (N,)`` (N: the points of
  ``predict_dataloader``, the training trajectories in file order).
"""

from __future__ import annotations

import json
import math
import random
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from lightning.pytorch.utilities import rank_zero_only

from ..dynamics import time_grid
from ..errors import ConfigError
from ..systems import KnownCase, get_case
from .base import PHSLightningModule
from .runs import run_directory

__all__ = ["KnownSystemMetrics", "PredictionFileWriter", "RandomStateCheckpoint", "get_random_state", "known_system_metrics",
           "set_random_state"]


def known_system_metrics(module: PHSLightningModule, case: KnownCase, t_end: float | None = None) -> dict[str, float]:
    """The case's evaluation of a trained module (see :mod:`phs_torch.systems.cases`):

    * ``R_ii`` learned diagonal of R (``R_ii_true`` the truth);
    * ``h_rmse``: RMSE of H on the evaluation points, true and learned both centred on their mean;
    * ``trajectory_mse``: MSE over all time steps and components of the posterior-mean rollout from
      the case's ``x0`` with u = 0, against the true system, over the case's test times (``0..t_end`` at the
      case's step with ``t_end``).
    """
    system = case.system()
    model = module._eval_model()
    ref = next(model.parameters())
    X = case.eval_points().to(ref)
    out: dict[str, float] = {}
    with torch.no_grad():
        R = module.structure.dissipation()
        if R.dim() == 2:
            for i, true in enumerate(case.true_dissipation):
                out[f"R_{i + 1}{i + 1}"] = float(R[i, i])
                out[f"R_{i + 1}{i + 1}_true"] = float(true)
        H = module.predict_hamiltonian(X)
        H_true = system.hamiltonian(X.cpu()).to(ref)
        out["h_rmse"] = float(((H - H.mean()) - (H_true - H_true.mean())).pow(2).mean().sqrt())
        t = case.test_times() if t_end is None else time_grid(t_end, case.dt)
        x0 = torch.tensor(case.x0, dtype=torch.float64)
        x_true = system.simulate(x0, t)
        x_pred = module.rollout(x0.to(ref), t.to(ref)).cpu()
        out["trajectory_mse"] = float((x_pred - x_true).pow(2).mean())
    return out


class KnownSystemMetrics(pl.Callback):
    """At the end of ``fit``: learned R, H RMSE and trajectory MSE against a known system.

    Prints the figures, logs them to the trainer's logger (step = last global step) and writes
    ``known_system_metrics.json`` next to the logs (or to ``path``).

    Args:
        system: ``"auto"`` (default): the system the datamodule simulated its data from
            (``data.source`` without ``data.path``); for data from a file the callback does nothing and
            says so once. A case name of :mod:`phs_torch.systems.cases` (``"magnet"``,
            ``"coupled_msd"``) evaluates against that system whatever the data (use it for a file that
            holds data of that system); ``"none"`` turns the evaluation off.
        path: where to write the JSON (default: the run's folder, the logger's ``log_dir``).
        t_end: the trajectory MSE's horizon (default: the case's, e.g. 100 s for the magnet).
    """

    def __init__(self, system: str = "auto", path: str | None = None, t_end: float | None = None) -> None:
        super().__init__()
        if system not in ("auto", "none"):
            get_case(system, "KnownSystemMetrics.system")  # a bad name fails at construction
        self.system = system
        self.path = path
        if t_end is not None and not (isinstance(t_end, (int, float)) and math.isfinite(t_end) and t_end > 0):
            raise ConfigError(f"KnownSystemMetrics.t_end: must be a positive number of seconds or null; got {t_end!r}")
        self.t_end = t_end
        self.case: KnownCase | None = None
        self.metrics: dict[str, float] = {}
        self.skipped: str | None = None
        self._start = 0.0
        self._train_seconds = 0.0

    def _resolve(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> KnownCase | None:
        if self.system == "none":
            return None
        dm = trainer.datamodule
        if self.system == "auto":
            case = getattr(dm, "known_case", None)
            if case is None:
                source = getattr(getattr(dm, "trajectories", None), "source", "the given data")
                self.skipped = (f"[phs_torch] known-system metrics skipped: the data come from {source}, not from a "
                                "simulated known system (for a file of a known system's data: --known_system.system NAME)")
            return case
        case = get_case(self.system, "KnownSystemMetrics.system")
        n = getattr(pl_module, "structure_spec", {}).get("n")
        if n is not None and n != case.system().n:
            raise ConfigError(f"KnownSystemMetrics.system: {case.name!r} has n = {case.system().n} states but the "
                              f"model has n = {n}; use system: auto")
        return case

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._start = time.perf_counter()
        self.case = self._resolve(trainer, pl_module)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._train_seconds = time.perf_counter() - self._start

    @rank_zero_only
    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not isinstance(pl_module, PHSLightningModule):
            raise TypeError(f"KnownSystemMetrics needs a PHSLightningModule; got {type(pl_module).__name__}")
        if self.case is None:
            if self.skipped:
                print(self.skipped, flush=True)
            return
        start = time.perf_counter()
        metrics = known_system_metrics(pl_module, self.case, self.t_end)
        metrics["fit_seconds"] = self._train_seconds
        metrics["evaluation_seconds"] = time.perf_counter() - start
        dm = trainer.datamodule
        if dm is not None and getattr(dm, "setup_seconds", None) is not None:
            metrics["data_setup_seconds"] = float(dm.setup_seconds)
        self.metrics = metrics
        self._report(trainer, self.case, metrics)

    def _report(self, trainer: pl.Trainer, case: KnownCase, metrics: dict[str, float]) -> None:
        lines = [f"[phs_torch] known system '{case.name}' ({case.description}):"]
        for i, _ in enumerate(case.true_dissipation):
            key = f"R_{i + 1}{i + 1}"
            if key in metrics and (metrics[f"{key}_true"] != 0 or abs(metrics[key]) > 0):
                lines.append(f"  learned R[{i + 1},{i + 1}] = {metrics[key]:.4f}   (true {metrics[f'{key}_true']:g})")
        lines.append(f"  H RMSE (centred)  = {metrics['h_rmse']:.4f}")
        x0 = list(case.x0)
        lines.append(f"  trajectory MSE    = {metrics['trajectory_mse']:.4f}   (x0 = {x0}, u = 0, 0..{self.t_end or case.t_end:g} s)")
        lines.append(f"  fit {metrics['fit_seconds']:.1f} s, evaluation {metrics['evaluation_seconds']:.1f} s")
        print("\n".join(lines), flush=True)
        for logger in trainer.loggers:
            logger.log_metrics({f"known/{k}": v for k, v in metrics.items()}, step=trainer.global_step)
            logger.save()
        path = Path(self.path) if self.path else run_directory(trainer) / "known_system_metrics.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"system": case.name, **metrics}, indent=2) + "\n")
        print(f"  metrics written to {path}", flush=True)


# ------------------------------------------------------------------ random states in checkpoints
def get_random_state() -> dict[str, Any]:
    """The states of torch's CPU (and CUDA) generators, numpy's global generator and Python's ``random``."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": version, "internal": list(internal), "gauss": gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["torch.cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_random_state(state: dict[str, Any]) -> None:
    """Set the generators to ``state`` (from :func:`get_random_state`)."""
    torch.set_rng_state(state["torch"].cpu())
    npy = state["numpy"]
    np.random.set_state((npy["kind"], npy["keys"].numpy().astype(np.uint32), npy["pos"], npy["has_gauss"],
                         npy["cached_gaussian"]))
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss"]))
    if "torch.cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["torch.cuda"]])


class RandomStateCheckpoint(pl.Callback):
    """Saves the random states with every checkpoint and restores them when training resumes from one."""

    def state_dict(self) -> dict[str, Any]:
        return get_random_state()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict:
            set_random_state(state_dict)


# ------------------------------------------------------------------ predictions.npz
class PredictionFileWriter(BasePredictionWriter):
    """Write the predictions of ``trainer.predict`` to ``<run folder>/predictions.npz`` (or ``path``)."""

    def __init__(self, path: str | None = None) -> None:
        super().__init__(write_interval="epoch")
        self._path = path
        self.path: Path | None = None

    def write_on_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, predictions: Sequence[Any],
                           batch_indices: Sequence[Any]) -> None:
        batches = predictions[0] if predictions and isinstance(predictions[0], list) else predictions
        batches = [b for b in batches if isinstance(b, dict)]
        if not batches or not trainer.is_global_zero:
            return
        arrays = {key: torch.cat([b[key].detach().cpu() for b in batches]).numpy() for key in batches[0]}
        path = Path(self._path) if self._path else run_directory(trainer) / "predictions.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **arrays)
        self.path = path
