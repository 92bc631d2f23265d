"""YAML-friendly specifications of a port-Hamiltonian structure (J, R, G).

A structure spec is a plain mapping (what a YAML config gives), turned into a
:class:`~phs_torch.structure.PHSStructure` by :func:`build_structure`::

    structure:
      n: 2
      J: [[0, 1], [-1, 0]]                                  # a fixed skew matrix
      R: {diagonal: [0, 1.0], learnable: [false, true]}     # diag(0, r), r learned from 1.0
      G: [[0], [1]]                                         # (n, m) input matrix

Fields (``n`` is required, everything else optional):

``n``
    state dimension (positive int).
``J`` (default: zeros)
    * a skew ``(n, n)`` matrix: fixed;
    * ``{matrix: [[...]], learnable: B}`` or ``{upper: [...], learnable: B}``: a
      :class:`~phs_torch.structure.SkewSymmetricMatrix` from a skew matrix or its strict upper
      triangle (row-major, ``n(n-1)/2`` numbers); ``B`` is one bool or one per upper entry.
``R`` (default: zeros)
    * a symmetric PSD ``(n, n)`` matrix: fixed;
    * ``{diagonal: [...], learnable: B}``: a :class:`~phs_torch.structure.DiagonalDissipation`
      (non-negative diagonal; ``B`` one bool or one per entry);
    * ``{factor: [[...]] | null}``: a fully learned :class:`~phs_torch.structure.FactorDissipation`
      ``R = L L^T`` from an initial PSD matrix (null: ``0.1 I``).
``G`` (default: no input)
    * an ``(n, m)`` matrix (a flat list of n numbers is one input, m = 1): fixed;
    * ``{matrix: [[...]], learnable: B}``: learnable entries (an unknown input gain), ``B`` one bool
      or an ``(n, m)`` nested list (or ``n * m`` row-major list) of bools; the values are the start.

Every error is a ``ValueError`` whose message starts with the field's path, e.g.
``structure.R.diagonal: ...``.

:func:`structure_spec` is the inverse: the spec of a built structure (its current values, its learnable entries),
so that a structure built in code can be stored in a checkpoint, which rebuilds its model from a spec.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from gpytorch.constraints import Positive

from ..errors import StructureSpecError
from ..validation import DEFAULT_DTYPE, check_psd, check_skew_symmetric
from .inputs import InputMatrix
from .matrices import ConstantMatrix, DiagonalDissipation, FactorDissipation, SkewSymmetricMatrix
from .phs import PHSStructure

__all__ = ["build_structure", "structure_spec", "validate_structure_spec"]

_TOP_FIELDS = ("n", "J", "R", "G")
_J_FORMS = ("matrix", "upper", "learnable")
_R_FORMS = ("diagonal", "factor", "learnable")
_G_FORMS = ("matrix", "learnable")


def _fail(path: str, message: str) -> StructureSpecError:
    return StructureSpecError(f"{path}: {message}")


def _numbers(value: Any, path: str) -> torch.Tensor:
    if isinstance(value, (str, bytes)) or isinstance(value, Mapping):
        raise _fail(path, f"expected numbers (a list or nested list); got {type(value).__name__} {value!r}")
    try:
        out = torch.as_tensor(value, dtype=DEFAULT_DTYPE)
    except (TypeError, ValueError, RuntimeError) as err:
        raise _fail(path, f"expected numbers (a list or nested list of equal-length rows); got {value!r}") from err
    if not bool(torch.isfinite(out).all()):
        raise _fail(path, f"must be finite; got {value!r}")
    return out


def _matrix(value: Any, path: str, shape: tuple[int, int]) -> torch.Tensor:
    out = _numbers(value, path)
    if tuple(out.shape) != shape:
        raise _fail(path, f"expected a {shape[0]} x {shape[1]} matrix; got shape {tuple(out.shape)} from {value!r}")
    return out


def _checked(check: Any, matrix: torch.Tensor, path: str) -> torch.Tensor:
    """``matrix`` after the library's skew / PSD check (one tolerance), errors prefixed by ``path``."""
    try:
        return check(matrix, path)
    except ValueError as err:
        raise _fail(path, str(err).replace(f"`{path}` ", "", 1)) from err


def _learnable(value: Any, path: str, size: int) -> bool | list[bool]:
    if isinstance(value, bool):
        return value
    if isinstance(value, Sequence) and not isinstance(value, (str, bytes)) and all(isinstance(v, bool) for v in value):
        if len(value) != size:
            raise _fail(path, f"expected one bool or {size} bools; got {len(value)}: {list(value)!r}")
        return list(value)
    raise _fail(path, f"expected true/false or a list of {size} of them; got {value!r}")


def _check_keys(spec: Mapping[str, Any], path: str, allowed: Sequence[str]) -> None:
    unknown = [k for k in spec if k not in allowed]
    if unknown:
        raise _fail(path, f"unknown field(s) {unknown!r}; allowed: {list(allowed)!r}")


def _build_matrix(spec: Any, n: int, field: str) -> Any:
    """J or R (``field``): None, a plain fixed matrix (checked), or a learnable module from a mapping."""
    path = f"structure.{field}"
    if spec is None:
        return None
    check, forms, from_mapping = _MATRIX_FORMS[field]
    if not isinstance(spec, Mapping):
        return _checked(check, _matrix(spec, path, (n, n)), path)
    _check_keys(spec, path, forms)
    return from_mapping(spec, path, n)


def _skew_from_mapping(spec: Mapping[str, Any], path: str, n: int) -> SkewSymmetricMatrix:
    num = n * (n - 1) // 2
    if ("matrix" in spec) == ("upper" in spec):
        raise _fail(path, "give exactly one of `matrix` (a skew n x n matrix) or `upper` (its strict upper triangle)")
    if "matrix" in spec:
        values = _checked(check_skew_symmetric, _matrix(spec["matrix"], f"{path}.matrix", (n, n)), f"{path}.matrix")
    else:
        values = _numbers(spec["upper"], f"{path}.upper").reshape(-1)
        if values.numel() != num:
            raise _fail(f"{path}.upper", f"expected the {num} strict upper-triangle entries (n = {n}); got {values.numel()}")
    learnable = _learnable(spec.get("learnable", False), f"{path}.learnable", num)
    return SkewSymmetricMatrix(n, values=values, learnable=learnable)


def _dissipation_from_mapping(spec: Mapping[str, Any], path: str, n: int) -> DiagonalDissipation | FactorDissipation:
    if ("diagonal" in spec) == ("factor" in spec):
        raise _fail(path, "give exactly one of `diagonal` (a learnable diagonal) or `factor` (a learned full R = L L^T)")
    if "diagonal" in spec:
        diag = _numbers(spec["diagonal"], f"{path}.diagonal").reshape(-1)
        if diag.numel() != n:
            raise _fail(f"{path}.diagonal", f"expected {n} numbers (n = {n}); got {diag.numel()}: {spec['diagonal']!r}")
        if bool((diag < 0).any()):
            raise _fail(f"{path}.diagonal", f"entries must be >= 0 (R is PSD); got {spec['diagonal']!r}")
        learnable = _learnable(spec.get("learnable", False), f"{path}.learnable", n)
        return DiagonalDissipation(n, values=diag, learnable=learnable)
    if "learnable" in spec and spec["learnable"] is not True:
        raise _fail(f"{path}.learnable", "a `factor` R is always learned; give a fixed R as a plain matrix instead")
    init = spec["factor"]
    if init is not None:
        init = _matrix(init, f"{path}.factor", (n, n))
        try:
            return FactorDissipation(n, value=init)
        except ValueError as err:
            raise _fail(f"{path}.factor", str(err)) from err
    return FactorDissipation(n)


_MATRIX_FORMS = {
    "J": (check_skew_symmetric, _J_FORMS, _skew_from_mapping),
    "R": (check_psd, _R_FORMS, _dissipation_from_mapping),
}


def _build_G(spec: Any, n: int) -> InputMatrix | None:
    path = "structure.G"
    if spec is None:
        return None
    learnable: Any = False
    if isinstance(spec, Mapping):
        _check_keys(spec, path, _G_FORMS)
        if "matrix" not in spec:
            raise _fail(path, "give `matrix` (the n x m input matrix; its values start the learnable entries)")
        learnable, spec, path = spec.get("learnable", False), spec["matrix"], f"{path}.matrix"
    G = _numbers(spec, path)
    if G.dim() == 1:
        G = G.unsqueeze(-1)
    if G.dim() != 2 or G.shape[0] != n:
        raise _fail(path, f"expected an n x m = {n} x m matrix (n = {n} rows); got shape {tuple(G.shape)} from {spec!r}")
    try:
        return InputMatrix(G, n, learnable=learnable)
    except ValueError as err:
        raise _fail("structure.G.learnable", str(err)) from err


def validate_structure_spec(spec: Any) -> dict[str, Any]:
    """Check the top level of a spec (a mapping with a positive int ``n``); returns it as a dict."""
    if isinstance(spec, PHSStructure):
        raise _fail("structure", "expected a YAML-style mapping {n, J, R, G}, not a built PHSStructure")
    if not isinstance(spec, Mapping):
        raise _fail("structure", f"expected a mapping with fields {list(_TOP_FIELDS)!r}; got {type(spec).__name__} {spec!r}")
    _check_keys(spec, "structure", _TOP_FIELDS)
    if "n" not in spec:
        raise _fail("structure.n", "missing: give the state dimension")
    n = spec["n"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise _fail("structure.n", f"must be a positive int (the state dimension); got {n!r}")
    return dict(spec)


def build_structure(spec: Mapping[str, Any]) -> PHSStructure:
    """Build a float64 :class:`PHSStructure` from a spec (see the module docstring)."""
    spec = validate_structure_spec(spec)
    n = spec["n"]
    J = _build_matrix(spec.get("J"), n, "J")
    R = _build_matrix(spec.get("R"), n, "R")
    G = _build_G(spec.get("G"), n)
    try:
        return PHSStructure(n, J=J, R=R, G=G)
    except ValueError as err:  # a residual check of PHSStructure
        raise _fail("structure", str(err)) from err


def structure_spec(structure: PHSStructure) -> dict[str, Any]:
    """The spec (lists of floats and bools) from which :func:`build_structure` builds a structure of the same form as
    ``structure``: its fixed values, the same learnable entries at the values they started from (a checkpoint's
    state dict then sets the learned ones), so that the built structure's buffers equal ``structure``'s. A ValueError names the part that no spec describes: a state-dependent J, R or G (a module or callable
    of the state), or a diagonal R whose entries have another constraint than the default ``Positive``."""
    if not isinstance(structure, PHSStructure):
        raise TypeError(f"`structure` must be a PHSStructure; got {type(structure).__name__}")
    spec: dict[str, Any] = {"n": structure.n}
    with torch.no_grad():
        for field, module in (("J", structure.J), ("R", structure.R)):
            spec[field] = _matrix_spec(field, module)
        G = structure.G
        if G is not None:
            if not G.is_constant:
                raise ValueError("`structure`: its G depends on the state (a callable or module), which a structure "
                                 "spec cannot describe")
            if G.entries is None:
                spec["G"] = G.value.detach().cpu().tolist()
            else:
                spec["G"] = {"matrix": G.entries.fixed_values.reshape(G.n, G.m).cpu().tolist(),
                             "learnable": G.entries.learnable_mask.reshape(G.n, G.m).cpu().tolist()}
    return spec


def _matrix_spec(field: str, module: Any) -> Any:
    if isinstance(module, ConstantMatrix):
        return module.value.detach().cpu().tolist()
    if isinstance(module, SkewSymmetricMatrix):
        return {"upper": module.entries.fixed_values.cpu().tolist(),
                "learnable": module.entries.learnable_mask.cpu().tolist()}
    if isinstance(module, DiagonalDissipation):
        constraint = getattr(module.entries, "raw_learned_constraint", None)
        if type(constraint) is not Positive:
            raise ValueError(f"`structure`: its diagonal {field} has the constraint {type(constraint).__name__} on its "
                             "learnable entries; a structure spec builds them with the default Positive")
        return {"diagonal": module.entries.fixed_values.cpu().tolist(),
                "learnable": module.entries.learnable_mask.cpu().tolist()}
    if isinstance(module, FactorDissipation):
        return {"factor": module().detach().cpu().tolist()}
    raise ValueError(f"`structure`: its {field} is a {type(module).__name__} (state-dependent, or a module of your own), "
                     "which a structure spec cannot describe")
