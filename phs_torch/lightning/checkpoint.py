"""Loading phs_torch checkpoints safely: tensors only, and only the library's own LightningModules.

A checkpoint names the class that wrote it (``class_path``). That name is looked up in an allowlist of
registered classes (the library's :class:`ExactPHSLightningModule` and
:class:`VariationalPHSLightningModule`, plus any a user registers with :func:`register_checkpoint_class`)
before anything is imported, so a crafted checkpoint cannot make the loader import a module; the file is
read with ``torch.load(weights_only=True)`` (no pickled objects run), and only when it is a zip archive as
``torch.save`` writes (a bare pickle file is refused unread).
"""

from __future__ import annotations

import argparse
import inspect
import re
import sys
import zipfile
from pathlib import Path
from typing import Any

import torch

from ..errors import CheckpointNotFoundError, ConfigError
from ..validation import load_failure_reason
from .base import CHECKPOINT_FORMAT, CHECKPOINT_KEY, PHSLightningModule
from .exact import ExactPHSLightningModule
from .variational import VariationalPHSLightningModule

__all__ = ["CheckpointError", "check_hyperparameter_names", "checkpoint_class", "load_phs_checkpoint", "read_checkpoint", "register_checkpoint_class"]


class CheckpointError(ConfigError):
    """A file that is not a phs_torch checkpoint, or a damaged one."""


def _class_path(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


_ALLOWED: dict[str, type[PHSLightningModule]] = {
    _class_path(cls): cls for cls in (ExactPHSLightningModule, VariationalPHSLightningModule)
}


def register_checkpoint_class(cls: type[PHSLightningModule]) -> type[PHSLightningModule]:
    """Allow :func:`load_phs_checkpoint` to rebuild checkpoints of a user's own ``PHSLightningModule``
    subclass (usable as a class decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, PHSLightningModule)):
        raise TypeError(f"`cls` must be a PHSLightningModule subclass; got {cls!r}")
    _ALLOWED[_class_path(cls)] = cls
    return cls


def read_checkpoint(path: str | Path, map_location: Any = "cpu") -> dict[str, Any]:
    """The checkpoint dict at ``path`` (tensors and plain containers only), or a :class:`CheckpointError`
    that says the file is not a phs_torch checkpoint or is damaged."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"ckpt_path: {path} is a directory, not a checkpoint file")
    if not path.is_file():
        raise CheckpointNotFoundError(f"ckpt_path: checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"ckpt_path: {path} is not a phs_torch checkpoint or is damaged (the file is empty)")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is refused unread
        with path.open("rb") as file:
            pickled = file.read(1) == b"\x80"
        reason = ("it is a bare pickle file: Python objects, which are never loaded" if pickled
                  else "not a complete zip archive as torch.save writes: truncated, or another kind of file")
        raise CheckpointError(f"ckpt_path: {path} is not a phs_torch checkpoint or is damaged ({reason})")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - whatever torch.load fails with, the file is unusable
        raise CheckpointError(f"ckpt_path: {path} is not a phs_torch checkpoint or is damaged ({load_failure_reason(err)})") from None
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get(CHECKPOINT_KEY), dict):
        raise CheckpointError(f"ckpt_path: {path} is not a phs_torch checkpoint (no `{CHECKPOINT_KEY}` entry)")
    payload = checkpoint[CHECKPOINT_KEY]
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"ckpt_path: {path}: unsupported phs_torch checkpoint format {payload.get('format')!r} "
            f"(this version reads format {CHECKPOINT_FORMAT})"
        )
    return checkpoint


def _names_allowed_class(name: Any) -> bool:
    """Whether ``name`` is an allowed class's path, or resolves to one in an already imported module (an
    alias such as ``phs_torch.lightning.ExactPHSLightningModule``); imports nothing."""
    if not isinstance(name, str):
        return False
    if name in _ALLOWED:
        return True
    module, _, attribute = name.rpartition(".")
    loaded = sys.modules.get(module)
    return loaded is not None and getattr(loaded, attribute, None) in set(_ALLOWED.values())


def checkpoint_class(checkpoint: dict[str, Any], path: str | Path) -> type[PHSLightningModule]:
    """The registered class a checkpoint names (nothing is imported): its ``phs_torch.class_path``, and
    the hyperparameters' ``_class_path`` when LightningCLI wrote one, must both be allowed."""
    name = checkpoint[CHECKPOINT_KEY].get("class_path")
    cls = _ALLOWED.get(name) if isinstance(name, str) else None
    if cls is None:
        raise CheckpointError(
            f"ckpt_path: {path}: its class {name!r} is not a phs_torch LightningModule; allowed: {sorted(_ALLOWED)} "
            "(a subclass of your own: phs_torch.lightning.register_checkpoint_class)"
        )
    # LightningCLI reads the model class from the hyperparameters (`_class_path`, written by its
    # instantiator) and would import it: it must name an allowed class too
    hparams = checkpoint.get("hyper_parameters")
    other = hparams.get("_class_path") if isinstance(hparams, dict) else None
    if other is not None and not _names_allowed_class(other):
        raise CheckpointError(f"ckpt_path: {path}: its hyperparameters name the class {other!r}, which is not a phs_torch "
                              f"LightningModule; allowed: {sorted(_ALLOWED)}")
    return cls


def check_hyperparameter_names(checkpoint: dict[str, Any], cls: type[PHSLightningModule], path: str | Path) -> None:
    """Refuse hyperparameters that ``cls`` does not take (LightningCLI's instantiator would drop them unread):
    the checkpoint was written by another version of the class, or edited."""
    hparams = checkpoint.get("hyper_parameters")
    if not isinstance(hparams, dict):
        return
    accepted = set(inspect.signature(cls.__init__).parameters) - {"self"}
    unknown = sorted(str(key) for key in hparams if not str(key).startswith("_") and key not in accepted)
    if unknown:
        raise CheckpointError(f"ckpt_path: {path} is damaged: its hyperparameter(s) {unknown} are not arguments of "
                              f"{cls.__name__} (it takes {sorted(accepted)})")


def hyperparameter_parse_failure(err: argparse.ArgumentError) -> str:
    """jsonargparse's message for a hyperparameter that does not parse (``Parser key "module.max_iter":
    Expected a <class 'int'>. Got value: abc``) as one clause naming the key and what was expected."""
    text = " ".join(str(err).split())
    key = re.search(r'key "(?:[^".]+\.)?([^"]+)"', text)
    expected = re.search(r"Expected a (?:<class ')?(.+?)(?:'>)?\. Got value: (.*?)(?: - |$)", text)
    if key is None:
        return f"its hyperparameters do not parse ({text[:200]})"
    what = f"expected {expected.group(1)}, got {expected.group(2)!r}" if expected else text.split(":", 1)[-1].strip()[:200]
    return f"its hyperparameter `{key.group(1)}` does not parse ({what})"


def load_phs_checkpoint(path: str | Path, map_location: Any = "cpu", **kwargs: Any) -> PHSLightningModule:
    """Load a phs_torch checkpoint (its class read from the checkpoint, resolved by the allowlist).

    The module comes back in float64 and eval mode, predicting what it predicted when saved.
    """
    checkpoint = read_checkpoint(path, map_location)
    cls = checkpoint_class(checkpoint, path)
    check_hyperparameter_names(checkpoint, cls, path)
    _check_state_values(checkpoint, path)
    try:
        module = cls.load_from_checkpoint(path, map_location=map_location, weights_only=True, **kwargs)
    except ConfigError as err:  # a hyperparameter or payload the module refuses: say which file
        if str(err).startswith("ckpt_path:"):
            raise
        raise CheckpointError(f"ckpt_path: {path} is damaged: {err}") from None
    except argparse.ArgumentError as err:  # LightningCLI's instantiator parses the hyperparameters with jsonargparse
        raise CheckpointError(f"ckpt_path: {path} is damaged: {hyperparameter_parse_failure(err)}") from None
    except (RuntimeError, KeyError, ValueError, TypeError, AttributeError) as err:
        raise CheckpointError(f"ckpt_path: {path} is damaged: its content does not rebuild a {cls.__name__} "
                              f"({load_failure_reason(err)})") from None
    module.double()  # Lightning may build modules in the default dtype: the library works in float64
    module.eval()
    transform = getattr(module.model, "transform", None)
    if transform is not None:
        for key, value in transform.values().items():
            value = torch.as_tensor(value)
            if not bool(torch.isfinite(value).all()) or (key != "mu" and not bool((value > 0).all())):
                raise CheckpointError(f"ckpt_path: {path} is damaged: its units transform's {key} must be "
                                      f"{'finite' if key == 'mu' else 'finite and > 0'}; found {value.tolist()}")
    return module


def _check_state_values(checkpoint: dict[str, Any], path: str | Path) -> None:
    """Refuse a state dict entry with NaN/inf values (constraint bounds may be infinite)."""
    for key, value in (checkpoint.get("state_dict") or {}).items():
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not key.endswith("_bound") \
                and not bool(torch.isfinite(value).all()):
            raise CheckpointError(f"ckpt_path: {path} is damaged: its state_dict entry {key!r} has NaN/inf values")
