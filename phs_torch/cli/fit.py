"""``phs-torch fit | validate | test | predict``: LightningCLI with phs_torch's defaults and its runs.

On top of Lightning's CLI (float64, seed 0, the model chosen by ``model.class_path``):

* every run gets its own folder ``lightning_logs/<run name>/version_<k>/`` (the run name: the config's
  name, plus the data file's stem when ``data.path`` is given; ``--run_name`` overrides it), taken
  atomically (:func:`phs_torch.lightning.allocate_version`); the logs, ``config.yaml``, the fit
  summary and ``checkpoints/<run name>.ckpt`` go there, and the command prints where;
* ``fit --ckpt_path`` checks the checkpoint before any data are read; a checkpoint of a run in this
  layout continues that run's folder and log (rows logged after the checkpoint are dropped);
  ``--ckpt_path last`` takes the newest checkpoint of the run's latest version;
* forced callbacks: ``checkpoint`` (a ``ModelCheckpoint``), ``known_system``
  (:class:`~phs_torch.lightning.KnownSystemMetrics`, ``system: auto``), and always the fit summary,
  the random states in checkpoints and, for ``predict``, ``predictions.npz``;
* ``--num_threads`` (or ``PHS_TORCH_NUM_THREADS``): torch's CPU threads (:mod:`phs_torch.settings`).
"""

from __future__ import annotations

import logging
import os
import re
import warnings
from pathlib import Path
from typing import Any

from jsonargparse import Namespace
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningCLI

from ..errors import ConfigError
from ..lightning import (
    FitSummaryWriter,
    KnownSystemMetrics,
    PHSDataModule,
    PredictionFileWriter,
    PHSLightningModule,
    RandomStateCheckpoint,
    allocate_version,
    checkpoint_class,
    is_rank_zero_process,
    latest_checkpoint,
    read_checkpoint,
    version_of,
)
from ..settings import NUM_THREADS_ENV, apply_thread_policy

__all__ = ["PHSCLI", "RUN_DIR_ENV", "TRAINER_DEFAULTS", "default_run_name", "next_command"]

#: set by rank 0 for the processes a DDP launcher starts, so that they use the same run folder
RUN_DIR_ENV = "PHS_TORCH_RUN_DIR"
_CSV_LOGGERS = ("lightning.pytorch.loggers.CSVLogger", "lightning.pytorch.loggers.csv_logs.CSVLogger")
_RUN_LOGGER = "phs_torch.lightning.RunCSVLogger"

TRAINER_DEFAULTS: dict[str, Any] = {
    "precision": "64-true",
    "logger": {"class_path": _RUN_LOGGER, "init_args": {"save_dir": "lightning_logs"}},
    "log_every_n_steps": 1,
    "enable_model_summary": False,  # a table of one module; the fit summary after training says what was learned
}

#: Lightning's loggers of start-up lines that say nothing to a phs-torch user (the seed, "GPU available: False",
#: tips about other packages): shown from WARNING up. ``--trainer.enable_model_summary true`` brings the model table back.
_QUIET_LOGGERS = ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.seed",
                  "lightning.fabric.utilities.rank_zero")


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "run"


def default_run_name(cfg: Namespace) -> str:
    """``<first config's name>[-<data file stem>]`` (no config: the model class and the data's name)."""
    configs = cfg.get("config") or []
    data = cfg.get("data") or Namespace()
    path = data.get("path")
    if configs:
        parts = [Path(str(configs[0])).stem]
    else:
        model = cfg.get("model")
        class_path = model.get("class_path", "model") if isinstance(model, Namespace) else "model"
        parts = [class_path.rsplit(".", 1)[-1].replace("PHSLightningModule", "").lower() or "model"]
        if path is None and data.get("source"):
            parts.append(str(data.get("source")))
    if path is not None:
        parts.append(Path(str(path)).stem)
    return _safe("-".join(parts))


class PHSCLI(LightningCLI):
    """LightningCLI with phs_torch's defaults and run folders (see the module docstring)."""

    def __init__(self, args: list[str] | None = None, run: bool = True, **kwargs: Any) -> None:
        for name in _QUIET_LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)
        self.run_dir: Path | None = None
        self.run_name: str | None = None
        kwargs.setdefault("subclass_mode_model", True)
        kwargs.setdefault("seed_everything_default", 0)
        kwargs.setdefault("trainer_defaults", {**TRAINER_DEFAULTS, "callbacks": self._always_callbacks()})
        kwargs.setdefault("save_config_kwargs", {"overwrite": True})
        kwargs.setdefault("parser_kwargs", {"prog": "phs-torch"})
        try:
            super().__init__(PHSLightningModule, PHSDataModule, args=args, run=run, **kwargs)
        except BaseException:
            self._discard_empty_run()
            raise

    def _discard_empty_run(self) -> None:
        """Remove the run folder (and its empty parents) of a command that failed before writing anything
        (a bad data file, say): ``os.rmdir`` removes nothing that holds a file."""
        if self.run_dir is None:
            return
        for folder in (self.run_dir, self.run_dir.parent, self.run_dir.parent.parent):
            try:
                folder.rmdir()
            except OSError:
                return

    @staticmethod
    def _always_callbacks() -> list[Any]:
        return [FitSummaryWriter(), RandomStateCheckpoint(), PredictionFileWriter()]

    def add_arguments_to_parser(self, parser: Any) -> None:
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
        parser.set_defaults({"checkpoint.enable_version_counter": False})
        parser.add_lightning_class_args(KnownSystemMetrics, "known_system")
        parser.add_argument("--num_threads", type=int | None, default=None,
                            help=f"torch CPU threads (default: ${NUM_THREADS_ENV}, else 1 on machines with <= 2 cores)")
        parser.add_argument("--run_name", type=str | None, default=None,
                            help="the run's folder name under the logger's save_dir (default: config name + data file stem)")

    # ------------------------------------------------------------------ before anything is instantiated
    def _parse_ckpt_path(self) -> None:
        """Check ``ckpt_path`` (exists, is a phs_torch checkpoint of an allowed class) before any data
        are read, resolve ``last``, then let Lightning merge the checkpoint's hyperparameters."""
        subcommand = self.config.get("subcommand")
        if not subcommand:
            return
        cfg = self.config[subcommand]
        ckpt_path = cfg.get("ckpt_path")
        if ckpt_path == "last":
            root = self._log_root(cfg) / (cfg.run_name or default_run_name(cfg))
            found = latest_checkpoint(root)
            if found is None:
                raise ConfigError(f"ckpt_path: 'last': no checkpoint of this run under {root}")
            cfg.ckpt_path = ckpt_path = str(found)
        if ckpt_path:
            checkpoint_class(read_checkpoint(ckpt_path), ckpt_path)
        super()._parse_ckpt_path()

    def before_instantiate_classes(self) -> None:
        cfg = self.config[self.subcommand]
        try:
            threads = apply_thread_policy(cfg.get("num_threads"))
        except ValueError as err:
            raise ConfigError(str(err)) from None
        cfg.num_threads = threads
        self.run_name = cfg.run_name or default_run_name(cfg)
        root = self._log_root(cfg) / self.run_name
        ckpt_path = cfg.get("ckpt_path")
        version = version_of(ckpt_path, root) if self.subcommand == "fit" and ckpt_path else None
        resume_step = int(read_checkpoint(ckpt_path).get("global_step", 0)) if version is not None else None
        inherited = os.environ.get(RUN_DIR_ENV)
        if not is_rank_zero_process():
            version = int(Path(inherited).name.split("_")[-1]) if inherited else None  # a DDP process of a run
        elif version is None:
            version = allocate_version(root)
        if version is not None:
            self.run_dir = root / f"version_{version}"
        self._configure_logger(cfg, version, resume_step)
        if cfg.checkpoint.dirpath is None and self.run_dir is not None:
            cfg.checkpoint.dirpath = str(self.run_dir / "checkpoints")
        if cfg.trainer.get("default_root_dir") is None and self.run_dir is not None:
            cfg.trainer.default_root_dir = str(self.run_dir)  # where anything without a logger writes
        if cfg.checkpoint.filename is None:
            cfg.checkpoint.filename = self.run_name
        if resume_step is not None:  # keep the interrupted run's config.yaml
            self.save_config_kwargs = {**self.save_config_kwargs, "config_filename": f"config_resumed_step{resume_step}.yaml"}
        if self.subcommand == "fit" and self.run_dir is not None and is_rank_zero_process():  # the first line, at once
            data = cfg.data.get("path") or f"data.source={cfg.data.get('source')}"
            print(f"[phs_torch] fit: {data} -> run folder {_shown(self.run_dir)} (reading the data, estimating the "
                  "derivatives)", flush=True)

    @staticmethod
    def _log_root(cfg: Namespace) -> Path:
        for logger in _loggers(cfg):
            save_dir = logger.init_args.get("save_dir") if isinstance(logger.get("init_args"), Namespace) else None
            if save_dir is not None:
                return Path(str(save_dir))
        return Path("lightning_logs")

    def _configure_logger(self, cfg: Namespace, version: int | None, resume_step: int | None) -> None:
        if cfg.trainer.logger is True:  # Lightning's default logger: ours, in the run folder
            cfg.trainer.logger = Namespace(class_path=_RUN_LOGGER, init_args=Namespace(save_dir="lightning_logs"))
        for logger in _loggers(cfg):
            if logger.class_path in _CSV_LOGGERS:
                logger.class_path = _RUN_LOGGER
            args = logger.init_args
            if "name" in args or logger.class_path == _RUN_LOGGER:
                args.name = self.run_name
                args.version = version
            if logger.class_path == _RUN_LOGGER:
                args.resume_step = resume_step

    def _instantiate_trainer(self, config: dict[str, Any], callbacks: list[Any]) -> Any:
        own = [c for c in (config.get("callbacks") or []) if isinstance(c, ModelCheckpoint)]
        if self.subcommand != "fit" or config.get("enable_checkpointing") is False or own:
            # only fit saves checkpoints; the user may have turned them off or configured their own
            callbacks = [c for c in callbacks if not isinstance(c, ModelCheckpoint)]
        for checkpoint in own:
            if checkpoint.dirpath is not None and self.run_dir is not None and is_rank_zero_process():
                warnings.warn(f"trainer.callbacks: this ModelCheckpoint writes to {checkpoint.dirpath}, outside the run "
                              f"folder {self.run_dir}: other runs may overwrite its files. Leave its dirpath unset (it "
                              "then writes into the run folder), or use the checkpoint.* options", stacklevel=2)
        return super()._instantiate_trainer(config, callbacks)

    def after_instantiate_classes(self) -> None:
        """The data's n and m against the model's structure: before any derivative is estimated."""
        if isinstance(self.model, PHSLightningModule) and isinstance(self.datamodule, PHSDataModule):
            self.model.check_data_dimensions(self.datamodule.n, self.datamodule.m)

    # ------------------------------------------------------------------ running
    def _run_subcommand(self, subcommand: str) -> None:
        if self.run_dir is not None and is_rank_zero_process():
            os.environ[RUN_DIR_ENV] = str(self.run_dir)
        try:
            super()._run_subcommand(subcommand)
        finally:
            if is_rank_zero_process():
                os.environ.pop(RUN_DIR_ENV, None)

    def after_fit(self) -> None:
        if not self.trainer.is_global_zero:
            return
        checkpoint = self._get(self.config_init, "checkpoint") or self.trainer.checkpoint_callback
        path = _shown(getattr(checkpoint, "best_model_path", "") or getattr(checkpoint, "last_model_path", ""))
        lines = [f"[phs_torch] run folder: {_shown(self.run_dir or self.trainer.log_dir)} (metrics.csv, config, summary)"]
        if path:
            lines.append(f"[phs_torch] checkpoint: {path}")
            if self.datamodule.hparams.order == 2:  # a driven measured system: replay a recorded input
                lines.append(f"[phs_torch] next: {next_command(path, self.datamodule)} "
                             "(IN.npz: t (T,), u (T, m); the output's state is (q, q') in the data's units)")
            else:
                lines.append(f"[phs_torch] next: {next_command(path, self.datamodule)}")
        print("\n".join(lines), flush=True)

    def after_predict(self) -> None:
        for callback in self.trainer.callbacks:
            if isinstance(callback, PredictionFileWriter) and callback.path is not None and self.trainer.is_global_zero:
                print(f"[phs_torch] predictions written to {_shown(callback.path)}", flush=True)

    def after_validate(self) -> None:
        if self.trainer.is_global_zero:
            print(f"[phs_torch] metrics written to {_shown(self.run_dir or self.trainer.log_dir)}/metrics.csv", flush=True)

    after_test = after_validate


#: the samples of the band the "next:" command draws
NEXT_SAMPLES = 32


def next_command(checkpoint: str, datamodule: Any) -> str:
    """The command ``fit`` suggests after a fit: a rollout of the checkpoint from the first training state with a
    band of :data:`NEXT_SAMPLES` posterior samples and the training data drawn over it (second-order data: a
    simulation of a recorded input, ``IN.npz``, with the band)."""
    if datamodule.hparams.order == 2:  # a driven measured system: replay a recorded input
        return (f"phs-torch simulate --ckpt_path {checkpoint} --input IN.npz --num_samples {NEXT_SAMPLES} "
                "--out OUT.npz")
    x0 = [round(float(v), 3) for v in datamodule.trajectories.x[0][0]]
    t0 = float(datamodule.trajectories.t[0][0])
    start = "" if t0 == 0 else f" --t_start {t0:g}"
    return (f'phs-torch rollout --ckpt_path {checkpoint} --x0 "{x0}"{start} --t_end {t0 + 20:g} --num_samples {NEXT_SAMPLES} '
            "--overlay training")


def _shown(path: Any) -> str:
    """``path`` relative to the working directory when it lies below it (shorter to read and to paste)."""
    if not path:
        return ""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _loggers(cfg: Namespace) -> list[Namespace]:
    logger = cfg.trainer.get("logger")
    items = logger if isinstance(logger, list) else [logger]
    return [item for item in items if isinstance(item, Namespace) and item.get("class_path")]
