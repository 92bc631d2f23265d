"""Saving and loading an :class:`~phs_torch.training.Identification`: the file rebuilds it exactly.

:func:`save_identification` writes one ``torch.save`` archive of tensors, numbers and strings only (read back
with ``torch.load(weights_only=True)``, so a file runs no pickled code):

* the standardised model's training data and ``state_dict`` (gpytorch's ``ExactGP`` keeps its data outside
  the state dict; :meth:`~phs_torch.models.ExactPHSModel.training_payload`), with the errors-in-variables
  covariance as its per-trajectory diagonal blocks (it is block diagonal: trajectories are independent);
* the standardisation ``(mu, D, T, c)``, the derivative estimate, the warnings, timings and ``info``;
* the structure's spec (:func:`~phs_torch.structure.build_structure`) when one is given, so that
  :func:`load_identification` can rebuild the structure itself.

A structure built in code (a state-dependent J/R module, say) is not pickled: pass a new one of the same form
to :func:`load_identification`, as with ``module.load_state_dict``; its learned values come from the file.
Predictions of the loaded identification equal the saved one's bit for bit (``tests/test_identify_storage.py``).
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import fields
from pathlib import Path
from typing import Any, get_args

import numpy as np
import torch
from torch import Tensor

from ..derivatives import DerivativeEstimate
from ..errors import ConfigError
from ..kernels.closed_form import RadialKind, radial_kind
from ..models import ExactPHSModel
from ..noise import DenseNoiseGaussianLikelihood
from ..structure import PHSStructure, Standardisation, StandardisedStructure, build_structure
from .identification import Identification
from ..validation import load_failure_reason
from .recipe import hamiltonian_base_kernel

__all__ = ["IDENTIFICATION_FORMAT", "IdentificationFileError", "load_identification", "read_identification_file",
           "save_identification"]

#: the ``format`` entry of an identification file (a later layout gets a new number)
IDENTIFICATION_FORMAT = "phs_torch.identification/1"


class IdentificationFileError(ConfigError):
    """A file that is not a saved identification, or one that does not fit the structure it is loaded into."""


def save_identification(ident: Identification, path: str | Path, *, structure_spec: dict[str, Any] | None = None,
                        source: str | None = None) -> Path:
    """Write ``ident`` to ``path`` (see the module doc) and return the path.

    Args:
        structure_spec: the spec ``ident.structure`` was built from (:func:`~phs_torch.structure.build_structure`);
            stored so that :func:`load_identification` needs no structure. It is checked against the structure.
        source: where the data came from (e.g. a file name or a known system), kept for the reader.
    """
    if not isinstance(ident, Identification):
        raise TypeError(f"`ident` must be an Identification (from phs_torch.training.identify); got {type(ident).__name__}")
    model = ident.model
    kernel = radial_kind(model.covar_module.base_kernel)
    if kernel not in get_args(RadialKind):
        raise ValueError(f"`ident`: its prior on H ({type(model.covar_module.base_kernel).__name__}) is none of the kernels "
                         f"an identification file stores ({', '.join(get_args(RadialKind))})")
    if structure_spec is not None:
        structure_spec = _plain(structure_spec, lists=True)
        _check_spec(structure_spec, model.structure.original)
    prefix = next(name for name, module in model.named_modules() if module is model.structure.original)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    payload = {k: v if not isinstance(v, Tensor) else v.cpu() for k, v in model.training_payload().items()}
    archive = {
        "format": IDENTIFICATION_FORMAT,
        "payload": payload,
        "state_dict": state,
        "hamiltonian_kernel": kernel,
        "standardisation": {"mu": ident.standardisation.mu.cpu(), "D": ident.standardisation.D.cpu(),
                            "T": float(ident.standardisation.T), "c": float(ident.standardisation.c)},
        "estimate": {f.name: _cpu(getattr(ident.estimate, f.name)) for f in fields(DerivativeEstimate)},
        "structure_spec": structure_spec,
        "structure": {"n": model.n, "m": model.structure.m, "constant": model.structure.is_constant, "prefix": prefix},
        "source": None if source is None else str(source),
        "warnings": [str(w) for w in ident.warnings],
        "seconds": float(ident.seconds),
        "info": _plain(ident.info),
    }
    path = Path(path)
    torch.save(archive, path)
    return path


_KEYS = ("payload", "state_dict", "hamiltonian_kernel", "standardisation", "estimate",
         "structure_spec", "structure", "warnings", "seconds", "info")
#: the entries of an archive's dicts, as save_identification writes them
_OPTIONAL_KEYS = ("format", "source")
_STANDARDISATION_KEYS = ("mu", "D", "T", "c")
_STRUCTURE_KEYS = ("n", "m", "constant", "prefix")


def _check_archive(archive: dict[str, Any], path: Path) -> None:
    """Every entry of the archive as :func:`save_identification` writes it: no unknown key, the kernel one the
    library has, the sizes integers, the scales finite and positive (an IdentificationFileError naming the file)."""
    def damaged(what: str) -> IdentificationFileError:
        return IdentificationFileError(f"{path} is a damaged identification file: {what}")

    missing = [k for k in _KEYS if k not in archive]
    if missing:
        raise damaged(f"it lacks {missing}")
    unknown = sorted(str(k) for k in archive if k not in _KEYS and k not in _OPTIONAL_KEYS)
    if unknown:
        raise damaged(f"unknown entr{'y' if len(unknown) == 1 else 'ies'} {unknown} (save_identification writes "
                      f"{', '.join(_OPTIONAL_KEYS + _KEYS)})")
    kernels = get_args(RadialKind)
    if archive["hamiltonian_kernel"] not in kernels:
        raise damaged(f"its hamiltonian_kernel is {archive['hamiltonian_kernel']!r}, none of the kernels the library "
                      f"stores ({', '.join(kernels)})")
    for entry, keys in (("standardisation", _STANDARDISATION_KEYS), ("structure", _STRUCTURE_KEYS),
                        ("estimate", tuple(f.name for f in fields(DerivativeEstimate)))):
        value = archive[entry]
        if not isinstance(value, dict) or set(value) - set(keys) or (entry != "estimate" and set(keys) - set(value)):
            found = sorted(value) if isinstance(value, dict) else type(value).__name__
            raise damaged(f"its {entry} must be a dict of {', '.join(keys)}; found {found}")
    saved = archive["structure"]
    for key in ("n", "m"):
        if type(saved[key]) is not int or saved[key] < (1 if key == "n" else 0):
            raise damaged(f"its structure's {key} must be an integer >= {1 if key == 'n' else 0}; found {saved[key]!r}")
    stz = archive["standardisation"]
    for key in _STANDARDISATION_KEYS:
        value = torch.as_tensor(stz[key]) if isinstance(stz[key], (Tensor, int, float)) else None
        ok = value is not None and value.is_floating_point() or isinstance(stz[key], int)
        if not ok or not bool(torch.isfinite(value).all()) or (key != "mu" and not bool((value > 0).all())):
            raise damaged(f"its standardisation's {key} must be {'finite' if key == 'mu' else 'finite and > 0'}; "
                          f"found {stz[key]!r}")
    if not isinstance(archive["seconds"], (int, float)) or not math.isfinite(archive["seconds"]):
        raise damaged(f"its seconds must be a number; found {archive['seconds']!r}")
    if not isinstance(archive["warnings"], list) or not all(isinstance(w, str) for w in archive["warnings"]):
        raise damaged("its warnings must be a list of strings")
    if not isinstance(archive["payload"], dict) or not isinstance(archive["state_dict"], dict):
        raise damaged("its payload and state_dict must be dicts")
    for key, value in archive["state_dict"].items():  # (constraint bounds may be infinite)
        if not isinstance(value, Tensor):
            raise damaged(f"its state_dict entry {key!r} is no tensor")
        if value.is_floating_point() and not key.endswith("_bound") and not bool(torch.isfinite(value).all()):
            raise damaged(f"its state_dict entry {key!r} has NaN/inf values")


def read_identification_file(path: str | Path, *, mmap: bool = False) -> dict[str, Any]:
    """The archive of an identification file, checked to be one (no model is built). ``mmap``: the tensors stay
    in the file and are read when used (a cheap look at the small entries; the file must not change meanwhile)."""
    path = Path(path)
    if not path.is_file():
        raise IdentificationFileError(f"identification file not found: {path}")
    if not zipfile.is_zipfile(path):
        raise IdentificationFileError(f"{path} is not an identification file (not a torch.save archive)")
    try:
        archive = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as err:  # noqa: BLE001  (a damaged archive, or objects weights_only refuses: say which file)
        raise IdentificationFileError(f"{path} is not an identification file, or a damaged one: "
                                      f"{load_failure_reason(err)}") from None
    if not isinstance(archive, dict) or archive.get("format") != IDENTIFICATION_FORMAT:
        found = archive.get("format") if isinstance(archive, dict) else type(archive).__name__
        raise IdentificationFileError(f"{path} is not an identification file of format {IDENTIFICATION_FORMAT!r} "
                                      f"(found {found!r}; a Lightning checkpoint is read by load_phs_checkpoint)")
    _check_archive(archive, path)
    return archive


def load_identification(path: str | Path, structure: PHSStructure | None = None, *,
                        map_location: str | torch.device | None = None) -> Identification:
    """The :class:`~phs_torch.training.Identification` saved in ``path``.

    Args:
        structure: a new structure of the same form as the saved one: its values, fixed and learned, are
            overwritten by the file's (so do not pass one a live model uses); None: built from the spec saved
            with the file (an error if there is none).
        map_location: the device to load onto (default: CPU).
    """
    device = None
    if map_location is not None:
        try:
            device = torch.device(map_location)
        except (RuntimeError, TypeError) as err:
            raise ValueError(f"`map_location` must name a torch device (e.g. 'cpu', 'cuda:0'); got {map_location!r}") from err
    archive = read_identification_file(path)
    saved = archive["structure"]
    if structure is None:
        if archive["structure_spec"] is None:
            raise IdentificationFileError(f"`structure`: {path} was saved without a structure spec; pass a new "
                                          "structure of the same form as the one identified")
        structure = build_structure(archive["structure_spec"])
    if not isinstance(structure, PHSStructure):
        raise TypeError(f"`structure` must be a PHSStructure; got {type(structure).__name__}")
    if (structure.n, structure.m, structure.is_constant) != (saved["n"], saved["m"], saved["constant"]):
        raise IdentificationFileError(
            f"`structure`: n = {structure.n}, m = {structure.m}, constant = {structure.is_constant}; the identification "
            f"in {path} has n = {saved['n']}, m = {saved['m']}, constant = {saved['constant']}")
    stz = archive["standardisation"]
    try:
        st = Standardisation(stz["mu"], stz["D"], stz["T"], stz["c"])
    except ValueError as err:
        raise IdentificationFileError(f"{path} is a damaged identification file: {err}") from None
    state = dict(archive["state_dict"])
    prefix = saved["prefix"] + "."
    own = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    try:  # first: the model's targets dx - G u are computed from the structure's (fixed) values when it is built
        structure.load_state_dict(own, strict=True)
    except RuntimeError as err:
        raise IdentificationFileError(f"`structure` does not have the form of the identified one in {path}: {err}") from None
    try:
        likelihood = DenseNoiseGaussianLikelihood.from_payload(archive["payload"]["dense_noise"])
    except (KeyError, TypeError, ValueError) as err:
        raise IdentificationFileError(f"{path} is a damaged identification file: its noise covariance: {err}") from None
    n = saved["n"]
    base = hamiltonian_base_kernel(archive["hamiltonian_kernel"], n, stz["mu"])
    try:
        model = ExactPHSModel.from_payload(archive["payload"], StandardisedStructure(structure, st),
                                           likelihood=likelihood, base_kernel=base)
    except (KeyError, TypeError, ValueError) as err:
        raise IdentificationFileError(f"{path} is a damaged identification file: its training data: {err}") from None
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise IdentificationFileError(f"`structure` does not have the form of the identified one in {path}: {err}") from None
    for name, module in model.named_modules(remove_duplicate=False):  # each copy in the state_dict: the file's one
        for key in _STANDARDISATION_KEYS if isinstance(module, Standardisation) else ():
            stored = state.get(f"{name}.{key}")
            if stored is None or not torch.equal(stored, torch.as_tensor(stz[key], dtype=stored.dtype)):
                raise IdentificationFileError(f"{path} is a damaged identification file: its state_dict entry "
                                              f"{name}.{key} differs from its standardisation's {key}")
    try:
        estimate = DerivativeEstimate(**archive["estimate"])
    except (TypeError, ValueError) as err:
        raise IdentificationFileError(f"{path} is a damaged identification file: its derivative estimate: {err}") from None
    ident = Identification(model.eval(), structure, st, estimate, list(archive["warnings"]), archive["seconds"],
                           dict(archive["info"]))
    if device is not None and device.type != "cpu":
        ident.to(device)
    return ident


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
