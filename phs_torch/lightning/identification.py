"""An :class:`~phs_torch.training.Identification` saved as a phs_torch checkpoint: one file format for every fit.

:func:`save_identification` writes the checkpoint that the one recipe's LightningModule would write at the end of
``phs-torch fit`` (:class:`~phs_torch.lightning.ExactPHSLightningModule` for an exact model,
:class:`~phs_torch.lightning.VariationalPHSLightningModule` for a variational one, ``recipe: robust``): the module's
hyperparameters (the structure spec and the recipe's settings among them), its ``state_dict`` (the model with its
units transform and the learned J/R/G entries), the model's training payload (an exact model's data and its
errors-in-variables covariance by trajectory blocks) and the ``identification`` entry that every fit by the one
recipe keeps (:meth:`~phs_torch.lightning.PHSLightningModule.identification_record`: the derivative estimate, the
warnings, the seconds and the fit's ``info``), and the J/R posterior of the bands (its Laplace approximation,
:func:`~phs_torch.training.laplace_structure`) where it was computed, always for a variational model, whose
needs the fit's bound. So ``phs-torch rollout``, ``simulate`` and ``compose`` and
:func:`~phs_torch.lightning.load_phs_checkpoint` read it like any fit's checkpoint, and :func:`load_identification`
rebuilds the identification from it or from a ``phs-torch fit`` checkpoint of the one recipe: its predictions equal
the saved one's bit for bit (``tests/test_identify_storage.py``).

The file holds tensors, numbers and strings only (read with ``torch.load(weights_only=True)``). Its structure is
stored as a spec (:func:`~phs_torch.structure.structure_spec`), so a structure a spec cannot describe (a
state-dependent J, R or G) and a prior mean of H given as a function of one's own are refused by name: keep such a
model with ``torch.save(ident.model.state_dict(), ...)`` and rebuild it in code.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, get_args

import lightning
import torch
from torch import Tensor

from ..errors import ConfigError
from ..kernels.closed_form import RadialKind, radial_kind
from ..models import ExactPHSModel
from ..structure import PHSStructure, build_structure, structure_spec
from ..training import Identification
from .base import CHECKPOINT_KEY, PHSLightningModule, plain_values
from .checkpoint import CheckpointError, load_phs_checkpoint, read_checkpoint
from .exact import ExactPHSLightningModule
from .variational import VariationalPHSLightningModule

__all__ = ["load_identification", "save_identification"]

#: identify()'s options that are hyperparameters of the module the identification is saved as (info["options"])
_MODULE_OPTIONS = {
    ExactPHSLightningModule: ("max_iter", "tolerance", "tolerance_nats", "start", "noise", "coarse_points", "degree", "warn_rel_std",
                              "disagreement", "noise_scale", "iterate", "basis_degree", "basis_variance",
                              "learn_basis_variance"),
    VariationalPHSLightningModule: ("max_iter", "start", "noise", "coarse_points", "degree", "warn_rel_std",
                                    "disagreement", "window", "band"),
}


#: identify()'s options whose module hyperparameter has another name (the data module's noise_scale is another option)
_HYPERPARAMETER = {"noise_scale": "error_model_scale"}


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
    spec = plain_values(structure_spec_of(ident.structure) if structure_spec is None else structure_spec, lists=True)
    _check_spec(spec, ident.structure)
    exact = isinstance(model, ExactPHSModel)
    cls = ExactPHSLightningModule if exact else VariationalPHSLightningModule
    options = dict(ident.info.get("options") or {})
    hparams: dict[str, Any] = {"structure": spec, "recipe": "robust", "hamiltonian_kernel": kernel,
                               **{_HYPERPARAMETER.get(k, k): options[k] for k in _MODULE_OPTIONS[cls] if k in options}}
    if not exact:
        hparams.update(num_inducing=model.num_inducing, fit_mode="collapsed", learn_inducing_locations=False)
    module = cls(**hparams)
    module.model = model
    module.input_range = ident.info.get("input_range")
    module.derivative_estimate = ident.estimate
    module.fit_warnings, module.fit_seconds, module.fit_info = list(ident.warnings), float(ident.seconds), dict(ident.info)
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
        checkpoint["datamodule_hyper_parameters"] = plain_values(data)
    module.on_save_checkpoint(checkpoint)
    payload = checkpoint[CHECKPOINT_KEY]
    for key, value in payload.items():
        if isinstance(value, Tensor):
            payload[key] = value.detach().cpu()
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
    """The :class:`~phs_torch.training.Identification` in ``path``: a checkpoint of :func:`save_identification` or
    of any fit by the one recipe (``phs-torch fit``, ``recipe: robust``; a fit by the paper recipe holds no
    identification: :func:`~phs_torch.lightning.load_phs_checkpoint` reads it), on the device ``map_location``
    (default: CPU). Errors (:class:`~phs_torch.lightning.CheckpointError`) name the file and
    what is wrong with it."""
    device = torch.device("cpu")
    if map_location is not None:
        try:
            device = torch.device(map_location)
        except (RuntimeError, TypeError) as err:
            raise ValueError(f"`map_location` must name a torch device (e.g. 'cpu', 'cuda:0'); got {map_location!r}") from err
    if not isinstance(read_checkpoint(path)[CHECKPOINT_KEY].get("identification"), dict):
        raise CheckpointError(f"{path} holds no identification (a checkpoint of the paper recipe: load it with "
                              "load_phs_checkpoint)")
    module: PHSLightningModule = load_phs_checkpoint(path, map_location=device)  # (it checks the record too)
    model = module.model
    estimate = module.derivative_estimate.to(device)
    ident = Identification(model, model.data_structure, model.transform, estimate, list(module.fit_warnings),
                           float(module.fit_seconds), dict(module.fit_info))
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
