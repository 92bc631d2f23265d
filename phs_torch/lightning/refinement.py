"""The ``model.refine`` block of a config: simulation-error refinement at the end of a Lightning fit.

With ``refine: {window_length: 32, windows_per_batch: 128, steps: 60}`` a module runs
:func:`~phs_torch.training.refine_simulation` on its training data once the last training epoch is done
(in ``on_train_epoch_end``, which Lightning calls before the checkpoint callback writes the epoch's checkpoint),
so the checkpoint holds the refined posterior and ``phs-torch simulate`` simulates it. What the refinement did
(the windows' simulation RMSE before and after, its seconds) is logged as ``refine/*`` and kept in the
checkpoint's ``phs_torch`` payload (``"refinement"``).

The refinement scores simulations of the training record, so it needs the paper recipe's data (the record's
own rows and units, ``model.recipe: paper``) and a fit that ends by epochs (``trainer.max_epochs``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from ..data import PHSData
from ..errors import ConfigError
from ..training import refine_simulation

__all__ = ["RefineSettings", "refine_settings", "run_refinement"]


@dataclass(frozen=True)
class RefineSettings:
    """The arguments of :func:`~phs_torch.training.refine_simulation` a config may set (its defaults)."""

    window_length: int = 64
    windows_per_batch: int = 64
    steps: int = 200
    lr: float = 3e-3
    equation_rows: int = 4096
    equation_weight: float = 1.0
    substeps: int = 2
    seed: int = 0
    schedule: str = "cosine"
    start_states: str = "smoothed"


_CHOICES = {"schedule": ("cosine", "constant"), "start_states": ("smoothed", "fitted")}
_INTEGER = {"window_length": 2, "windows_per_batch": 1, "steps": 1, "equation_rows": 1, "substeps": 1, "seed": 0}


def refine_settings(spec: Mapping[str, Any] | None, recipe: str) -> RefineSettings | None:
    """``model.refine`` checked (at construction, before any data are read): None (no refinement) or the
    settings, each refused with a :class:`~phs_torch.errors.ConfigError` that names it."""
    if spec is None:
        return None
    if recipe != "paper":
        raise ConfigError("model.refine: the refinement scores simulations of the training record in the data's own "
                          "rows and units; it runs with model.recipe: paper")
    if not isinstance(spec, Mapping):
        raise ConfigError(f"model.refine: must be a mapping of {sorted(RefineSettings.__dataclass_fields__)} or null; "
                          f"got {spec!r}")
    unknown = sorted(set(spec) - set(RefineSettings.__dataclass_fields__))
    if unknown:
        raise ConfigError(f"model.refine: unknown setting(s) {unknown}; known: {sorted(RefineSettings.__dataclass_fields__)}")
    for name, value in spec.items():
        if name in _CHOICES:
            if value not in _CHOICES[name]:
                raise ConfigError(f"model.refine.{name}: must be one of {list(_CHOICES[name])}; got {value!r}")
        elif name in _INTEGER:
            if isinstance(value, bool) or not isinstance(value, int) or value < _INTEGER[name]:
                raise ConfigError(f"model.refine.{name}: must be an int >= {_INTEGER[name]}; got {value!r}")
        elif isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0 or (name == "lr" and value == 0):
            raise ConfigError(f"model.refine.{name}: must be a {'positive' if name == 'lr' else 'non-negative'} number; "
                              f"got {value!r}")
    return RefineSettings(**spec)


def run_refinement(module: Any, data: PHSData, settings: RefineSettings) -> dict[str, float]:
    """Refine ``module.model`` on ``data`` (with the module's ``regression_noise`` when it has one) and return
    what the refinement did: ``rmse_before``/``rmse_after`` (the windows' simulation RMSE in the model's output
    units), ``output_noise_std``, ``seconds``, ``steps`` and the final ``loss``."""
    result = refine_simulation(module.model, data, regression_noise=getattr(module, "regression_noise", None),
                               **asdict(settings))
    return {"rmse_before": result.rmse_before, "rmse_after": result.rmse_after,
            "output_noise_std": result.output_noise_std, "seconds": result.seconds, "steps": float(len(result.losses)),
            "loss": result.losses[-1] if result.losses else float("nan")}
