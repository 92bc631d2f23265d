"""The fit summary: what was learned, how well determined it is, how the optimisation ended.

:func:`fit_summary` collects, for a trained :class:`PHSLightningModule`, the learned J/R/G entries
with their standard errors (:func:`learned_entries`), the kernel scalars and the learned
noise, the final loss and the optimiser's counts, and warnings (an entry at its bound, L-BFGS stopped
by its budget, a learned noise at its lower bound). :class:`FitSummary` renders it as a text table
in the style of a statsmodels/scikit-learn summary and as JSON. The callback :class:`FitSummaryWriter`
prints it at the end of ``fit`` and writes ``summary.txt`` and ``summary.json`` next to the logs.

Entries are named as matrix entries with indices from 1, like the states x1, x2, ...: ``J[1,2]``, ``R[2,2]``,
``G[2,1]``. Standard errors (exact model only) come from the Laplace approximation of the marginal likelihood
over the raw parameters (a Gaussian over the unconstrained values, e.g. the softplus pre-image of a damping),
carried to the entries by the delta method (:func:`phs_torch.training.entry_standard_errors`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_only
from torch import nn

from ..likelihoods import learned_noise_covar
from ..models import ExactPHSModel
from ..structure import PHSStructure, named_entries
from ..training import AT_BOUND_RTOL, StructurePosterior, entry_standard_errors
from .base import PHSLightningModule
from .runs import run_directory

__all__ = ["AT_BOUND_TOLERANCE", "FitSummary", "FitSummaryWriter", "LearnedEntry", "fit_summary", "learned_entries"]

_WIDTH = 78
_Z95 = 1.959963984540054  # the 97.5 % quantile of the standard normal


#: a learned entry with a lower bound (a damping, bound 0) closer to it than this is reported at its bound
#: (the tolerance of the training layer's bound warnings)
AT_BOUND_TOLERANCE = AT_BOUND_RTOL


@dataclass(frozen=True)
class LearnedEntry:
    """One learned entry: ``name`` (e.g. ``"R[2,2]"``), ``value``, ``std_error`` (None where no
    Laplace approximation is available) and ``lower_bound`` (0 for a damping, None if unbounded)."""

    name: str
    value: float
    std_error: float | None
    lower_bound: float | None

    @property
    def at_bound(self) -> bool:
        return self.lower_bound is not None and self.value - self.lower_bound < AT_BOUND_TOLERANCE


def learned_entries(model: nn.Module, posterior: StructurePosterior | None = None
                    ) -> tuple[list[LearnedEntry], list[str], list[str]]:
    """The learned entries of ``model.structure``, warnings (entries at a bound, a Laplace approximation
    that failed) and notes (standard errors not defined for the model, state-dependent parts not listed). The
    standard errors come from the model's J/R ``posterior`` where one is given (a variational model's, computed
    with its fit), else from an exact model's marginal likelihood."""
    structure: PHSStructure = getattr(model, "data_structure", model.structure)  # (the user's, in the data's units)
    warnings: list[str] = []
    notes: list[str] = []
    with torch.enable_grad():
        found, skipped, _ = named_entries(structure)
        notes.extend(skipped)
        errors: list[float | None] = [None] * len(found)
        if found and (isinstance(model, ExactPHSModel) or posterior is not None) and structure.is_constant:
            try:
                se = entry_standard_errors(model, posterior)
            except ValueError as err:
                warnings.append(f"no standard errors: {err}")
            else:
                errors = [se[name][1] for name, _, _ in found]
        elif found and not isinstance(model, ExactPHSModel):
            notes.append("standard errors need the exact model's marginal likelihood or the J/R posterior of the one "
                         f"recipe's fit (Laplace approximation); not available for this {type(model).__name__}")
    entries = [LearnedEntry(name, float(v.detach()), se, bound) for (name, v, bound), se in zip(found, errors)]
    for k, e in enumerate(entries):
        if e.at_bound:  # a maximum on the boundary has no Gaussian approximation: no standard error
            entries[k] = LearnedEntry(e.name, e.value, None, e.lower_bound)
            warnings.append(f"{e.name} = {e.value:.3g} is at its lower bound {e.lower_bound:g}: the data do not identify "
                            "it (no dissipation seen there, or too little excitation); no standard error")
    return entries, warnings, notes


@dataclass
class FitSummary:
    """A trained model's summary (see the module docstring); ``text()`` and ``to_dict()`` render it."""

    model: str
    data: str
    points: int
    n: int
    m: int
    entries: list[LearnedEntry]
    kernel: dict[str, float]
    noise: float | None
    fit: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    seconds: float | None = None

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["entries"] = [{**asdict(e), "at_bound": e.at_bound} for e in self.entries]
        return out

    def text(self) -> str:
        rule, thin = "=" * _WIDTH, "-" * _WIDTH
        fit = self.fit
        lines = [rule, "phs_torch fit summary".center(_WIDTH), rule]
        lines.append(_pair("Model:", self.model, "States n, inputs m:", f"{self.n}, {self.m}"))
        lines.append(_pair("Data:", self.data, "Training points:", str(self.points)))
        if fit.get("loss") is not None:
            lines.append(_pair("Objective:", str(fit.get("objective", "loss")), "Final loss:", f"{fit['loss']:.6g}"))
        counts = [f"{fit[k]} {k}" for k in ("evaluations", "iterations", "epochs") if fit.get(k) is not None]
        converged = {True: "yes", False: "no", None: "n/a"}[fit.get("converged")]
        lines.append(_pair("Optimizer:", f"{fit.get('optimizer', '?')}, " + ", ".join(counts), "Converged:", converged))
        recipe = {"robust": "the one recipe (as identify)", "paper": "the GP-PHS paper's"}.get(fit.get("recipe"))
        if self.seconds is not None or recipe is not None:
            lines.append(_pair("Training time:", "n/a" if self.seconds is None else f"{self.seconds:.1f} s",
                               "Recipe:" if recipe else "", recipe or ""))
        lines += [thin, f"{'learned entry':<16}{'value':>14}{'std err':>12}{'95 % interval':>30}", thin]
        if not self.entries:
            lines.append("(no learnable entries of J, R or G)")
        for e in self.entries:
            if e.std_error is None:
                se, interval = "n/a", ""
            else:
                lo, hi = e.value - _Z95 * e.std_error, e.value + _Z95 * e.std_error
                se, interval = f"{e.std_error:.4g}", f"[{lo:.4g}, {hi:.4g}]"
            lines.append(f"{e.name:<16}{e.value:>14.6g}{se:>12}{interval:>30}")
        lines += [thin, f"{'kernel and noise':<16}{'value':>14}", thin]
        for name, value in self.kernel.items():
            lines.append(f"{name:<16}{value:>14.6g}")
        if self.noise is not None:
            lines.append(f"{'noise variance':<16}{self.noise:>14.6g}   (learned, on top of the derivative variances)")
        lines.append(rule)
        if any(e.std_error is not None for e in self.entries):
            lines.append("Std err: Laplace approximation of the marginal likelihood over the raw (unconstrained) entries,")
            lines.append("carried to the entries by the delta method; intervals are value +- 1.96 std err.")
        for title, items in (("Warnings:", self.warnings), ("Notes:", self.notes)):
            if items:
                lines.append(title)
                lines += [f"  [{i}] {item}" for i, item in enumerate(items, 1)]
        return "\n".join(lines)

    def write(self, directory: str | Path) -> tuple[Path, Path]:
        """Write ``summary.txt`` and ``summary.json`` into ``directory``; returns both paths."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        text, js = directory / "summary.txt", directory / "summary.json"
        text.write_text(self.text() + "\n")
        js.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return text, js


def _pair(k1: str, v1: str, k2: str, v2: str) -> str:
    left = f"{k1:<15}{v1}"
    right = f"{k2} {v2}" if k2 else ""
    pad = max(1, _WIDTH - len(left) - len(right))
    return left + " " * pad + right if right else left


def _kernel_values(values: dict[str, float]) -> dict[str, float]:
    out: dict[str, float] = {}
    if "outputscale" in values:
        out["outputscale"] = values["outputscale"]
    for key, value in values.items():
        if key.startswith("lengthscale_"):
            out[f"lengthscale x{int(key.split('_')[1]) + 1}"] = value
    return out


def fit_summary(module: PHSLightningModule, datamodule: Any = None, seconds: float | None = None) -> FitSummary:
    """The :class:`FitSummary` of a trained module (``datamodule``: where its data came from;
    ``seconds``: the training time)."""
    model = module._eval_model()
    values = module.learned_values()
    entries, warnings, notes = learned_entries(model, module.structure_posterior)
    warnings = list(dict.fromkeys(list(getattr(module, "fit_warnings", [])) + warnings))  # (the recipe's checks first)
    record = module.fit_record()
    if record.get("converged") is False:
        warnings.append(f"{record.get('optimizer', 'the optimizer')} stopped at its iteration/evaluation budget, not "
                        "by its tolerance: raise model.max_iter or check the loss curve in metrics.csv")
    noise_covar = learned_noise_covar(model.likelihood)
    noise = values.get("noise")
    if noise_covar is not None and noise is not None:
        lower = float(noise_covar.raw_noise_constraint.lower_bound)
        if noise <= lower * (1 + 1e-3):
            notes.append(f"the learned noise variance is at its lower bound {lower:g}: the derivative variances alone "
                         "explain the residuals")
    trajectories = getattr(datamodule, "trajectories", None)
    data = trajectories.source if trajectories is not None else "(data given directly)"
    points = int(getattr(getattr(datamodule, "train_data", None), "num_points", 0) or 0)
    n = module.structure_spec["n"]
    m = module.structure.m
    return FitSummary(model=type(module).__name__, data=str(data), points=points, n=n, m=m, entries=entries,
                      kernel=_kernel_values(values), noise=noise, fit=record, warnings=warnings, notes=notes,
                      seconds=seconds)


class FitSummaryWriter(pl.Callback):
    """At the end of ``fit``: print the :class:`FitSummary` and write ``summary.txt``/``summary.json``
    into the run's directory (the logger's ``log_dir``, else the checkpoint's folder's parent)."""

    def __init__(self) -> None:
        super().__init__()
        self.summary: FitSummary | None = None
        self.paths: tuple[Path, Path] | None = None
        self._start = 0.0
        self._seconds: float | None = None

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._start = time.perf_counter()
        self._seconds = None

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._seconds = time.perf_counter() - self._start

    @rank_zero_only
    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not isinstance(pl_module, PHSLightningModule):
            return
        self.summary = fit_summary(pl_module, trainer.datamodule, self._seconds)
        print(self.summary.text(), flush=True)
        self.paths = self.summary.write(run_directory(trainer))
        print(f"[phs_torch] summary written to {self.paths[0]} and {self.paths[1].name}", flush=True)
