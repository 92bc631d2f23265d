"""The shared base of the GP-PHS LightningModules and the prediction interface they expose.

A :class:`PHSLightningModule` holds one GP-PHS model (``self.model``), built lazily: in ``setup``
from the ``PHSDataModule``'s training data, by :meth:`PHSLightningModule.attach` outside a
Trainer, or in ``on_load_checkpoint`` from what the checkpoint carries. The structure (J, R, G) is
given as a YAML-friendly spec (:mod:`phs_torch.structure.spec`), so that a checkpoint's hyperparameters
rebuild the model without code.

Subclasses implement :meth:`build_model`, :meth:`checkpoint_payload`, :meth:`restore_model`,
``training_step`` and ``configure_optimizers``. Every model plugged in offers the prediction interface
of :class:`~phs_torch.models.PHSPredictive` (what the exact and the variational model share).
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import fields
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor, nn

from ..data import PHSData
from ..derivatives import DerivativeEstimate
from ..errors import ConfigError
from ..models import hyperparameter_values
from ..sampling import HamiltonianSamples, sample_hamiltonians
from ..structure import PHSStructure, build_structure, validate_structure_spec
from ..training import StructurePosterior
from .one_recipe import recipe_checks
from .refinement import RefineSettings, run_refinement

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_KEY", "IDENTIFICATION_KEYS", "PHSLightningModule", "evaluation_step",
           "plain_values"]

#: the key of this package's extra state in a Lightning checkpoint
CHECKPOINT_KEY = "phs_torch"
CHECKPOINT_FORMAT = 1
#: the entries of a checkpoint's identification record (the one recipe's fits; :mod:`.identification` reads it)
IDENTIFICATION_KEYS = ("estimate", "warnings", "seconds", "info")


def evaluation_step(step: Callable[..., Any]) -> Callable[..., Any]:
    """Run a ``validation_step``/``test_step``/``predict_step`` outside inference mode (under ``no_grad``).

    Lightning evaluates under ``torch.inference_mode()``, whose tensors cannot enter the models'
    cached computations (version counters) nor later autograd; the batch is cloned into normal tensors.
    """

    @functools.wraps(step)
    def wrapper(self: Any, batch: dict[str, Tensor], *args: Any, **kwargs: Any) -> Any:
        with torch.inference_mode(False), torch.no_grad():
            batch = {key: value.clone() for key, value in batch.items()}
            return step(self, batch, *args, **kwargs)

    return wrapper


class PHSLightningModule(pl.LightningModule):
    """Base class: structure spec, lazy model, checkpoint payload, the shared prediction interface.

    Args:
        structure: the structure spec ``{n, J, R, G}`` (see :mod:`phs_torch.structure.spec`); checked at
            construction, so a bad config fails before any data is read.
    """

    def __init__(self, structure: dict[str, Any]) -> None:
        super().__init__()
        self.structure_spec = validate_structure_spec(structure)
        build_structure(self.structure_spec)  # fail fast: every field is checked here
        # the training inputs' per-channel range ``{"low": (m,), "high": (m,)}`` in the model's units, kept in the
        # checkpoint so that a command driving the model can say when an input leaves it (None: no input)
        self.input_range: dict[str, list[float]] | None = None
        self.model: nn.Module | None = None
        self._pending_initial_fit: PHSData | None = None  # see setup / on_fit_start
        self._recipe_state: dict[str, Any] | None = None  # the one recipe's problem, pre-fit Jacobian and values
        self.fit_warnings: list[str] = []
        self.refine_settings: RefineSettings | None = None  # model.refine (phs_torch.lightning.refinement)
        self.refinement: dict[str, float] | None = None  # what the refinement did (kept in the checkpoint)
        # the J/R posterior of the bands (Laplace), kept in the checkpoint where it was computed with the fit (a
        # variational model's needs its fit's bound, which a checkpoint does not hold)
        self.structure_posterior: StructurePosterior | None = None
        # the one recipe's identification record: its derivative estimate, seconds and info (the checkpoint keeps them
        # with the warnings, so that phs_torch.load_identification reads every fit of the one recipe)
        self.derivative_estimate: DerivativeEstimate | None = None
        self.fit_seconds: float | None = None
        self.fit_info: dict[str, Any] = {}
        self._fit_began: float | None = None
        self._checked = False  # whether this fit's step-5 checks ran

    # ------------------------------------------------------------------ subclass API
    def build_model(self, data: PHSData) -> nn.Module:
        """A new, untrained model on ``data`` (float64)."""
        raise NotImplementedError

    def initial_fit(self, data: PHSData) -> None:
        """Fitting done once on a newly built model before minibatch training (default: none).
        Skipped when the Trainer restores a checkpoint instead."""

    def checkpoint_payload(self) -> dict[str, Any]:
        """Extra tensors the checkpoint needs to rebuild the model before ``load_state_dict``."""
        return {}

    def restore_model(self, payload: Mapping[str, Any]) -> None:
        """Build ``self.model`` (or update the existing one) from :meth:`checkpoint_payload`'s output."""
        raise NotImplementedError

    def fit_record(self) -> dict[str, Any]:
        """How the training went, for the fit summary: ``objective`` (what the loss is), ``loss`` (its
        final value), ``optimizer`` and counts (``evaluations``, ``iterations``, ``epochs``),
        ``converged`` (True/False, None when the optimizer has no such notion). Default: nothing."""
        return {}

    @property
    def needs_error_model(self) -> bool:
        """Whether the model's training data must carry the derivatives' joint error model
        (:attr:`~phs_torch.data.PHSData.joint`): the one recipe's modules say yes."""
        return False

    @property
    def error_model_options(self) -> dict[str, int | None]:
        """With :attr:`needs_error_model`, the ``window`` (time-GP windows, points) and ``band`` (lags) of a banded
        error model (the variational model's, :class:`~phs_torch.derivatives.BandedJoint`); empty: the dense one."""
        return {}

    @property
    def recipe(self) -> str:
        """``"robust"`` (the one recipe) or ``"paper"`` (a module without the option, or an older checkpoint)."""
        return self.hparams.get("recipe", "paper")

    @contextlib.contextmanager
    def recording_warnings(self) -> Iterator[None]:
        """The warnings (but deprecations) a step of the fit issues inside this context join :attr:`fit_warnings` (so
        the fit summary and the checkpoint's identification keep them, as :func:`~phs_torch.training.identify` keeps its
        own) and are issued again as they were."""
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield
        for w in caught:
            if not issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning)):
                self.fit_warnings = list(dict.fromkeys([*self.fit_warnings, str(w.message)]))
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)

    def check_after_last_epoch(self) -> None:
        """The one recipe's checks (step 5) once the last epoch is done, before the checkpoint callback writes it (so
        the checkpoint's warnings hold them): entries at a bound, entries the fit moved far from the pre-fit
        (:func:`~phs_torch.lightning.one_recipe.recipe_checks`); nothing for the paper recipe. Subclasses call it in
        ``on_train_epoch_end`` after their own last steps; a fit that ends otherwise (``max_steps``, a callback) is
        checked in ``on_fit_end``."""
        if self.last_epoch_done:
            self._recipe_checks()

    def on_fit_end(self) -> None:
        if not self._checked:
            self._recipe_checks()

    def _recipe_checks(self) -> None:
        self._checked = True
        if self.recipe != "robust" or self.model is None:
            return
        prefit = None if self._recipe_state is None else self._recipe_state["prefit"]
        messages = recipe_checks(self.model.structure, self.model.data_structure, prefit, self.hparams.disagreement,
                                 warn=self._trainer is None or self.trainer.is_global_zero)
        self.fit_warnings = list(dict.fromkeys(self.fit_warnings + messages))

    # ------------------------------------------------------------------ building
    def new_structure(self) -> PHSStructure:
        """A fresh float64 :class:`PHSStructure` from the spec."""
        return build_structure(self.structure_spec)

    def attach(self, data: PHSData) -> "PHSLightningModule":
        """Build the model on ``data`` and run :meth:`initial_fit` (outside a Trainer, or before ``trainer.fit``)."""
        self._build(data)
        self.initial_fit(data)
        return self

    def check_data_dimensions(self, n: int, m: int) -> None:
        """Refuse data with ``n`` state components and ``m`` inputs that the structure cannot model (a
        ConfigError naming ``structure.n`` or ``structure.G``); the CLI calls it before any data are prepared."""
        expected = self.structure_spec["n"]
        if n != expected:
            raise ConfigError(f"structure.n: is {expected} but the data have {n} state components")
        if m and self.structure_spec.get("G") is None:
            raise ConfigError(f"structure.G: missing, but the data have an input `u` with {m} column(s)")

    def _build(self, data: PHSData) -> None:
        if not isinstance(data, PHSData):
            raise TypeError(f"`data` must be a PHSData (from phs_torch.prepare_data); got {type(data).__name__}")
        self.check_data_dimensions(data.x.shape[1], 0 if data.u is None else data.u.shape[1])
        self.input_range = None if data.u is None else {"low": data.u.amin(0).tolist(), "high": data.u.amax(0).tolist()}
        self._fit_began = time.perf_counter()
        self.model = self.build_model(data)
        self.derivative_estimate = data.estimate if self.recipe == "robust" else None

    def setup(self, stage: str) -> None:
        if self.model is not None:
            return
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        training_data = getattr(datamodule, "training_data", None)
        options = self.error_model_options  # (only when banded: a data module of one's own need not know them)
        data = None if training_data is None else training_data(error_model=self.needs_error_model, **options)
        if data is None:
            raise RuntimeError(
                f"{type(self).__name__} builds its model from a PHSDataModule's `train_data`; pass "
                "`datamodule=PHSDataModule(...)` to the Trainer, call `attach(data)` first, or load a checkpoint"
            )
        # Lightning calls setup before it restores a checkpoint (ckpt_path=...): build the skeleton
        # here and leave the initial fit to on_fit_start, which a restore cancels.
        self._build(data)
        self._pending_initial_fit = data

    def on_fit_start(self) -> None:
        if self.refine_settings is not None and self._trainer is not None and (
                self.trainer.max_epochs is None or self.trainer.max_epochs < 1 or self.trainer.max_steps != -1):
            raise ConfigError("model.refine: runs after the last epoch, so the fit must end by trainer.max_epochs (a "
                              f"positive int; got {self.trainer.max_epochs!r}) with trainer.max_steps unset "
                              f"(got {self.trainer.max_steps!r})")
        data, self._pending_initial_fit = self._pending_initial_fit, None
        if data is not None:
            self.initial_fit(data)

    def _require_model(self) -> nn.Module:
        if self.model is None:
            raise RuntimeError(f"{type(self).__name__} has no model yet: train it, `attach(data)` or load a checkpoint")
        return self.model

    def on_train_start(self) -> None:
        # Lightning keeps each submodule's train/eval mode as it finds it; a GP in eval mode would
        # train on its predictive distribution (exact) or on stale cached factors (variational).
        self._require_model().train()
        self._checked = False
        if self.fit_seconds is not None:  # training goes on from a checkpoint: its seconds and counts are this run's
            self._fit_began, self.fit_seconds = time.perf_counter() - self.fit_seconds, None
            self.fit_info = {k: v for k, v in self.fit_info.items() if k not in ("evaluations", "loss")}

    @property
    def last_epoch_done(self) -> bool:
        """Whether the epoch ending now is the Trainer's last (``trainer.max_epochs``; False without a bound)."""
        trainer = self._trainer
        return trainer is not None and trainer.max_epochs is not None and self.current_epoch + 1 >= trainer.max_epochs

    def refine_after_last_epoch(self) -> None:
        """With ``model.refine``: once the last epoch is done, the simulation-error refinement of the model on the
        training data (:func:`~phs_torch.lightning.refinement.run_refinement`), logged as ``refine/*``. Subclasses
        call it first in ``on_train_epoch_end`` (before the checkpoint callback writes the epoch's checkpoint)."""
        if self.refine_settings is None or not self.last_epoch_done:
            return
        data = getattr(self.trainer.datamodule, "train_data", None)
        if not isinstance(data, PHSData):
            raise RuntimeError("model.refine: the refinement needs the training data of a PHSDataModule")
        with torch.inference_mode(False), torch.enable_grad():
            self.refinement = run_refinement(self, data, self.refine_settings)
        self.log_dict({f"refine/{k}": torch.tensor(v, dtype=torch.float64) for k, v in self.refinement.items()})

    # ------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self._require_model()
        cls = type(self)
        checkpoint[CHECKPOINT_KEY] = {
            "format": CHECKPOINT_FORMAT,
            "class_path": f"{cls.__module__}.{cls.__qualname__}",
            "input_range": self.input_range,
            **self.checkpoint_payload(),
        }
        if self.refinement is not None:
            checkpoint[CHECKPOINT_KEY]["refinement"] = dict(self.refinement)
        if self.structure_posterior is not None:
            checkpoint[CHECKPOINT_KEY]["structure_posterior"] = self.structure_posterior.to_dict()
        record = self.identification_record()
        if record is not None:
            checkpoint[CHECKPOINT_KEY]["identification"] = record

    def identification_record(self) -> dict[str, Any] | None:
        """The checkpoint's identification record of a fit by the one recipe (None for the paper recipe, or without
        the derivative estimate): ``estimate`` (the :class:`~phs_torch.derivatives.DerivativeEstimate`'s fields),
        ``warnings``, ``seconds`` (since the model was built) and ``info`` (the recipe's settings as
        ``options``, the inputs' range, the fit's evaluations and loss; what :attr:`fit_info` holds replaces
        them, e.g. an identification's own ``info``)."""
        if self.recipe != "robust" or self.derivative_estimate is None:
            return None
        seconds = self.fit_seconds
        if seconds is None:
            seconds = 0.0 if self._fit_began is None else time.perf_counter() - self._fit_began
        record = self.fit_record()
        info = {"options": {k: v for k, v in self.hparams.items() if k != "structure"}, "input_range": self.input_range,
                "evaluations": record.get("evaluations"), "loss": record.get("loss"), **self.fit_info}
        estimate = self.derivative_estimate
        return {"estimate": {f.name: plain_values(getattr(estimate, f.name)) for f in fields(DerivativeEstimate)},
                "warnings": [str(w) for w in self.fit_warnings], "seconds": float(seconds), "info": plain_values(info)}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        payload = checkpoint.get(CHECKPOINT_KEY)
        if not isinstance(payload, dict):
            raise ConfigError(f"ckpt_path: this checkpoint has no `{CHECKPOINT_KEY}` entry: it was not written by a "
                              "PHSLightningModule")
        if payload.get("format") != CHECKPOINT_FORMAT:
            raise ConfigError(f"ckpt_path: unsupported {CHECKPOINT_KEY} checkpoint format {payload.get('format')!r} "
                              f"(this version reads format {CHECKPOINT_FORMAT})")
        self.input_range = payload.get("input_range")
        self._pending_initial_fit = None  # the checkpoint's state replaces any initial fit
        self.refinement = payload.get("refinement")
        self.restore_model(payload)
        self._restore_identification(payload.get("identification"))
        record = payload.get("structure_posterior")
        try:
            self.structure_posterior = None if record is None else StructurePosterior.from_dict(record, self.model.structure)
        except (KeyError, TypeError, ValueError) as err:
            raise ConfigError(f"its J/R posterior (structure_posterior): {err}") from None

    def _restore_identification(self, record: Any) -> None:
        """The identification record of a checkpoint back on the module (kept when it is saved again)."""
        if record is None:
            return
        if not isinstance(record, dict) or set(record) != set(IDENTIFICATION_KEYS):
            found = sorted(map(str, record)) if isinstance(record, dict) else type(record).__name__
            raise ConfigError(f"its identification entry must hold {', '.join(IDENTIFICATION_KEYS)}; found {found}")
        names = tuple(f.name for f in fields(DerivativeEstimate))
        if not isinstance(record["estimate"], dict) or set(record["estimate"]) - set(names):
            found = sorted(record["estimate"]) if isinstance(record["estimate"], dict) else type(record["estimate"]).__name__
            raise ConfigError(f"its identification entry: its estimate must be a dict of {', '.join(names)}; found {found}")
        if not isinstance(record["seconds"], (int, float)) or not math.isfinite(record["seconds"]):
            raise ConfigError(f"its identification entry: its seconds must be a number; found {record['seconds']!r}")
        if not isinstance(record["warnings"], list) or not all(isinstance(w, str) for w in record["warnings"]):
            raise ConfigError("its identification entry: its warnings must be a list of strings")
        if not isinstance(record["info"], dict):
            raise ConfigError("its identification entry: its info must be a dict")
        try:
            self.derivative_estimate = DerivativeEstimate(**record["estimate"])
        except (TypeError, ValueError) as err:
            raise ConfigError(f"its identification entry: its derivative estimate: {err}") from None
        self.fit_warnings = list(record["warnings"])
        self.fit_seconds = float(record["seconds"])
        self.fit_info = dict(record["info"])  # (its options and input range are the module's own again)

    # ------------------------------------------------------------------ shared prediction interface
    def _eval_model(self) -> Any:
        model = self._require_model()
        if model.training:
            model.eval()
        return model

    @property
    def structure(self) -> PHSStructure:
        """The (learned) structure of the model, in the data's units (the user's own, also when the model works in
        standardised units inside)."""
        return self._require_model().data_structure

    def predict_hamiltonian(self, x: Any, return_var: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Posterior mean of H at ``x (M, n)`` (and variance); puts the model in eval mode."""
        return self._eval_model().predict_hamiltonian(x, return_var=return_var)

    def predict_derivative(self, x: Any, u: Any = None, return_var: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Posterior mean of dx/dt = f(x) + G(x) u at ``x (M, n)`` (and the variance of f)."""
        return self._eval_model().predict_derivative(x, u=u, return_var=return_var)

    def rollout(self, x0: Any, t: Any, u: Any = None, **odeint_kwargs: Any) -> Tensor:
        """Trajectories of the posterior-mean model: ``(T, ..., n)`` from ``x0 (..., n)`` on ``t (T,)``."""
        return self._eval_model().rollout(x0, t, u, **odeint_kwargs)

    def sample_hamiltonians(self, num_samples: int, seed: int | None = None, **kwargs: Any) -> HamiltonianSamples:
        """Posterior Hamiltonian sample paths (:func:`phs_torch.sampling.sample_hamiltonians`);
        ``kwargs``: e.g. ``num_features``, ``structure_posterior="laplace"``."""
        return sample_hamiltonians(self._eval_model(), num_samples, seed=seed, **kwargs)

    def forward(self, x: Tensor, u: Tensor | None = None) -> Tensor:
        """Posterior-mean state derivative at ``x (M, n)``."""
        return self.predict_derivative(x, u)

    def learned_values(self) -> dict[str, float]:
        """Scalars worth logging: the diagonal of R, the signal variance, the lengthscales, the learned
        noise (:func:`~phs_torch.models.hyperparameter_values`)."""
        return hyperparameter_values(self._require_model())

    @staticmethod
    def batch_input(batch: dict[str, Tensor]) -> Tensor | None:
        """A batch's inputs ``u (B, m)``, or None when the system has none (the datamodule sends ``(B, 0)``)."""
        u = batch.get("u")
        return u if u is not None and u.shape[-1] > 0 else None

    def _log_derivative_rmse(self, batch: dict[str, Tensor], stage: str) -> Tensor:
        pred = self.predict_derivative(batch["x"], self.batch_input(batch))
        rmse = (pred - batch["dx"]).pow(2).mean().sqrt()
        self.log(f"{stage}/derivative_rmse", rmse, prog_bar=stage == "val", batch_size=batch["x"].shape[0], sync_dist=True)
        return rmse

    @evaluation_step
    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        """RMSE of the predicted state derivative against the held-out trajectories' estimates."""
        return self._log_derivative_rmse(batch, "val")

    @evaluation_step
    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        """As :meth:`validation_step`, logged as ``test/derivative_rmse``."""
        return self._log_derivative_rmse(batch, "test")

    @evaluation_step
    def predict_step(self, batch: dict[str, Tensor], batch_idx: int) -> dict[str, Tensor]:
        """Per batch of points: mean and variance of the state derivative, and H's mean and variance."""
        u = self.batch_input(batch)
        mean, var = self.predict_derivative(batch["x"], u, return_var=True)
        H, H_var = self.predict_hamiltonian(batch["x"], return_var=True)
        return {"x": batch["x"], "dx_mean": mean, "dx_var": var, "H_mean": H, "H_var": H_var}


def plain_values(value: Any, lists: bool = False) -> Any:
    """``value`` with only numbers, strings, bools, None, lists, dicts and tensors (what ``torch.load(weights_only=True)``
    reads back): tensors detached onto the CPU (``lists``: as lists), numpy scalars and arrays as numbers and lists,
    tuples as lists, anything else as its ``repr``."""
    if type(value) in (bool, int, float, str) or value is None:
        return value
    if isinstance(value, Tensor):
        return value.detach().cpu().tolist() if lists else value.detach().cpu().clone()
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    for kind in (bool, int, float, str):  # subclasses (an IntEnum, say) as the plain type
        if isinstance(value, kind):
            return kind(value)
    if isinstance(value, (list, tuple)):
        return [plain_values(v, lists) for v in value]
    if isinstance(value, dict):
        return {str(k): plain_values(v, lists) for k, v in value.items()}
    return repr(value)
