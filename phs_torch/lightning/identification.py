"""An :class:`~phs_torch.training.Identification` saved as a phs_torch checkpoint: one file format for every fit.

:func:`save_identification` writes the checkpoint that the one recipe's LightningModule would write at the end of
``phs-torch fit`` (:class:`~phs_torch.lightning.ExactPHSLightningModule` for an exact model,
:class:`~phs_torch.lightning.VariationalPHSLightningModule` for a variational one, ``recipe: robust``): the module's
hyperparameters (the structure spec and the recipe's settings among them), its ``state_dict`` (the model with its
units transform and the learned J/R/G entries), the model's training payload (an exact model's data and its
errors-in-variables covariance by trajectory blocks) -- plus an ``identification`` entry: the derivative estimate,
the warnings, the seconds and the fit's ``info``, and the J/R posterior of the bands (its Laplace approximation,
:func:`~phs_torch.training.laplace_structure`) where it was computed, always for a variational model, whose
needs the fit's bound. So ``phs-torch rollout``, ``simulate`` and ``compose`` and
:func:`~phs_torch.lightning.load_phs_checkpoint` read it like any fit's checkpoint, and :func:`load_identification`
rebuilds the identification: its predictions equal the saved one's bit for bit (``tests/test_identify_storage.py``).

The file holds tensors, numbers and strings only (read with ``torch.load(weights_only=True)``). Its structure is
stored as a spec (:func:`~phs_torch.structure.structure_spec`), so a structure a spec cannot describe (a
state-dependent J, R or G) and a prior mean of H given as a function of one's own are refused by name: keep such a
model with ``torch.save(ident.model.state_dict(), ...)`` and rebuild it in code.
"""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path
from typing import Any, get_args

import lightning
import numpy as np
import torch
from torch import Tensor

from ..derivatives import DerivativeEstimate
from ..errors import ConfigError
from ..kernels.closed_form import RadialKind, radial_kind
from ..models import ExactPHSModel
from ..structure import PHSStructure, build_structure, structure_spec
from ..training import Identification
from .base import CHECKPOINT_KEY, PHSLightningModule
from .checkpoint import CheckpointError, load_phs_checkpoint, read_checkpoint
from .exact import ExactPHSLightningModule
from .variational import VariationalPHSLightningModule

__all__ = ["load_identification", "save_identification"]

#: identify()'s options that are hyperparameters of the module the identification is saved as (info["options"])
_MODULE_OPTIONS = {
    ExactPHSLightningModule: ("max_iter", "tolerance", "tolerance_nats", "start", "noise", "coarse_points", "degree", "warn_rel_std",
                              "disagreement"),
    VariationalPHSLightningModule: ("max_iter", "start", "noise", "coarse_points", "degree", "warn_rel_std",
                                    "disagreement", "window", "band"),
}


def save_identification(ident: Identification, path: str | Path, *, structure_spec: dict[str, Any] | None = None,
                        source: dict[str, Any] | str | None = None) -> Path:
    """Write ``ident`` to ``path`` as a phs_torch checkpoint (see the module doc) and return the path.

    Args:
        structure_spec: the spec ``ident.structure`` was built from (checked against it); None: derived from the
            structure (:func:`~phs_torch.structure.structure_spec`).
        source: where the data came from, as ``phs-torch fit``'s data section says it (``{path, source,
            source_options}``; a string is a known system's name), kept so that the commands can draw the known
            system's true trajectories and overlay the training data; None: not recorded.
    """
    if not isinstance(ident, Identification):
        raise TypeError(f"`ident` must be an Identification (from phs_torch.training.identify); got {type(ident).__name__}")
    model = ident.model
    kernel = radial_kind(model.covar_module.base_kernel)
    if kernel not in get_args(RadialKind):
        raise ValueError(f"`ident`: its prior on H ({type(model.covar_module.base_kernel).__name__}) is none of the kernels "
                         f"a checkpoint stores ({', '.join(get_args(RadialKind))}); a basis prior (basis_degree) is one")
    mean = model.hamiltonian_mean
    if mean is not None and mean.spec() is None:
        raise ValueError("`ident`: its prior mean of H (hamiltonian_mean) is a function of your own, which a checkpoint "
                         "cannot store; keep the model with torch.save(ident.model.state_dict(), ...)")
    spec = _plain(structure_spec_of(ident.structure) if structure_spec is None else structure_spec, lists=True)
    _check_spec(spec, ident.structure)
    exact = isinstance(model, ExactPHSModel)
    cls = ExactPHSLightningModule if exact else VariationalPHSLightningModule
    options = dict(ident.info.get("options") or {})
    hparams: dict[str, Any] = {"structure": spec, "recipe": "robust", "hamiltonian_kernel": kernel,
                               **{k: options[k] for k in _MODULE_OPTIONS[cls] if k in options}}
    if not exact:
        hparams.update(num_inducing=model.num_inducing, fit_mode="collapsed", learn_inducing_locations=False)
    module = cls(**hparams)
    module.model = model
    module.fit_warnings = list(ident.warnings)
    module.input_range = ident.info.get("input_range")
    if not exact:
        module.num_data = ident.estimate.x_smooth.shape[0]
    module.structure_posterior = _posterior_to_keep(ident, exact)
    checkpoint: dict[str, Any] = {
        "state_dict": {k: v.detach().cpu().clone() for k, v in module.state_dict().items()},
        "hyper_parameters": dict(module.hparams),
        "pytorch-lightning_version": lightning.__version__,
    }
    if source is not None:
        data = {"path": None, "source": source, "source_options": {}} if isinstance(source, str) else dict(source)
        checkpoint["datamodule_hyper_parameters"] = _plain(data)
    module.on_save_checkpoint(checkpoint)
    payload = checkpoint[CHECKPOINT_KEY]
    for key, value in payload.items():
        if isinstance(value, Tensor):
            payload[key] = value.detach().cpu()
    payload["identification"] = {
        "estimate": {f.name: _cpu(getattr(ident.estimate, f.name)) for f in fields(DerivativeEstimate)},
        "warnings": [str(w) for w in ident.warnings],
        "seconds": float(ident.seconds),
        "info": _plain(ident.info),
    }
    path = Path(path)
    torch.save(checkpoint, path)
    return path


def structure_spec_of(structure: PHSStructure) -> dict[str, Any]:
    """:func:`~phs_torch.structure.structure_spec`, its ValueError naming ``structure_spec`` as the way out."""
    try:
        return structure_spec(structure)
    except ValueError as err:
        raise ValueError(f"{err}: a checkpoint rebuilds its structure from a spec, so this identification cannot be "
                         "saved; keep the model with torch.save(ident.model.state_dict(), ...)") from None


def load_identification(path: str | Path, *, map_location: str | torch.device | None = None) -> Identification:
    """The :class:`~phs_torch.training.Identification` saved in ``path`` by :func:`save_identification` (a checkpoint
    of ``phs-torch fit`` holds no identification: :func:`~phs_torch.lightning.load_phs_checkpoint` reads it), on the
    device ``map_location`` (default: CPU). Errors (:class:`~phs_torch.lightning.CheckpointError`) name the file and
    what is wrong with it."""
    device = torch.device("cpu")
    if map_location is not None:
        try:
            device = torch.device(map_location)
        except (RuntimeError, TypeError) as err:
            raise ValueError(f"`map_location` must name a torch device (e.g. 'cpu', 'cuda:0'); got {map_location!r}") from err
    record = read_checkpoint(path)[CHECKPOINT_KEY].get("identification")
    if not isinstance(record, dict):
        raise CheckpointError(f"{path} holds no identification (a checkpoint of phs-torch fit: load it with "
                              "load_phs_checkpoint)")
    _check_record(record, path)
    module: PHSLightningModule = load_phs_checkpoint(path, map_location=device)
    model = module.model
    try:
        estimate = DerivativeEstimate(**record["estimate"]).to(device)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path} is a damaged identification file: its derivative estimate: {err}") from None
    ident = Identification(model, model.data_structure, model.transform, estimate, list(record["warnings"]),
                           float(record["seconds"]), dict(record["info"]))
    ident._posterior = module.structure_posterior  # (a variational model's: the one its fit's bound gave)
    return ident


def _posterior_to_keep(ident: Identification, exact: bool) -> Any:
    """The J/R posterior the file keeps: one already computed, and a variational model's (it needs the fit's
    bound, which the file does not hold; None where no Laplace approximation exists). An exact model's is
    recomputed from its training data when needed."""
    if ident._posterior is not None or exact or not ident.model.structure.is_constant:
        return ident._posterior
    try:
        return ident.structure_posterior()
    except ValueError:  # no learnable J/R entry, all at a bound, or a Hessian that is not positive definite
        return None


def _check_record(record: dict[str, Any], path: str | Path) -> None:
    def damaged(what: str) -> CheckpointError:
        return CheckpointError(f"{path} is a damaged identification file: {what}")

    keys = ("estimate", "warnings", "seconds", "info")
    if set(record) != set(keys):
        raise damaged(f"its identification entry must hold {', '.join(keys)}; found {sorted(map(str, record))}")
    names = tuple(f.name for f in fields(DerivativeEstimate))
    if not isinstance(record["estimate"], dict) or set(record["estimate"]) - set(names):
        found = sorted(record["estimate"]) if isinstance(record["estimate"], dict) else type(record["estimate"]).__name__
        raise damaged(f"its estimate must be a dict of {', '.join(names)}; found {found}")
    if not isinstance(record["seconds"], (int, float)) or not math.isfinite(record["seconds"]):
        raise damaged(f"its seconds must be a number; found {record['seconds']!r}")
    if not isinstance(record["warnings"], list) or not all(isinstance(w, str) for w in record["warnings"]):
        raise damaged("its warnings must be a list of strings")
    if not isinstance(record["info"], dict):
        raise damaged("its info must be a dict")


def _check_spec(spec: dict[str, Any], structure: PHSStructure) -> None:
    try:
        built = build_structure(spec)
    except ConfigError as err:
        raise ValueError(f"`structure_spec` is not a valid structure spec: {err}") from None
    mine, theirs = structure.state_dict(), built.state_dict()
    learned = {name for name, _ in structure.named_parameters()}
    same = (built.n, built.m) == (structure.n, structure.m) and mine.keys() == theirs.keys() and all(
        mine[k].shape == theirs[k].shape and (k in learned or torch.equal(mine[k], theirs[k].to(mine[k]))) for k in mine)
    if not same:
        raise ValueError("`structure_spec` does not describe the identified structure (a different n, m, fixed value "
                         "or set of learnable entries)")


def _cpu(value: Any) -> Any:
    if isinstance(value, Tensor):
        return value.detach().cpu().clone()
    if isinstance(value, list):
        return [_cpu(v) for v in value]
    if isinstance(value, dict):
        return {k: _cpu(v) for k, v in value.items()}
    return value


def _plain(value: Any, lists: bool = False) -> Any:
    """``value`` with only numbers, strings, bools, None, lists, dicts and tensors (what ``weights_only`` reads
    back; numpy scalars and arrays become numbers and lists; ``lists``: tensors too)."""
    if type(value) in (bool, int, float, str) or value is None:
        return value
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    if isinstance(value, Tensor):
        return value.detach().cpu().tolist() if lists else value.detach().cpu().clone()
    for kind in (bool, int, float, str):  # subclasses (an IntEnum, say) as the plain type
        if isinstance(value, kind):
            return kind(value)
    if isinstance(value, (list, tuple)):
        return [_plain(v, lists) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v, lists) for k, v in value.items()}
    return repr(value)
