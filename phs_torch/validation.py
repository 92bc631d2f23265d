"""Input checks shared by the public API.

Every check raises a ``ValueError`` (or ``TypeError``) whose message names the argument and what
was expected, so that bad input never reaches gpytorch or torchdiffeq as a silent wrong answer or
a stack trace from deep inside them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

DEFAULT_DTYPE = torch.float64

#: the one tolerance of the structure checks: J + J^T, R - R^T and the most negative eigenvalue of R
#: must not exceed it, relative to max(1, the largest entry)
STRUCTURE_TOLERANCE = 1e-10


def as_tensor(
    value: Any,
    name: str,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Convert ``value`` (tensor, array, list, number) to a floating tensor (float64 by default)."""
    if dtype is not None:
        check_float_dtype(dtype)
    if isinstance(value, Tensor):
        out = value
    else:
        try:
            out = torch.as_tensor(np.asarray(value, dtype=np.float64))
        except (TypeError, ValueError) as err:
            raise TypeError(f"`{name}` must be numeric (tensor, array or list); got {type(value).__name__}") from err
    if not (out.is_floating_point() or out.dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)):
        raise TypeError(f"`{name}` must hold real numbers; got dtype {out.dtype}")
    if dtype is None:
        dtype = out.dtype if out.is_floating_point() else DEFAULT_DTYPE
    return out.to(dtype=dtype, device=device)


def check_float_dtype(dtype: Any, name: str = "dtype") -> torch.dtype:
    """``dtype`` if it is a floating torch dtype (the library computes in floating point)."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"`{name}` must be a floating torch dtype (e.g. torch.float64); got {dtype!r}")
    return dtype


def check_positive(value: Any, name: str, allow_zero: bool = False) -> float:
    """``value`` as a float if it is a finite real number > 0 (>= 0 with ``allow_zero``)."""
    bad = isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating))
    if not bad:
        value = float(value)
        bad = not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero)
    if bad:
        raise ValueError(f"`{name}` must be a finite number {'>=' if allow_zero else '>'} 0; got {value!r}")
    return value


def check_int(value: Any, name: str, minimum: int = 1) -> int:
    """``value`` if it is an int (not a bool) >= ``minimum``, else a ValueError naming ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"`{name}` must be an integer >= {minimum}; got {value!r}")
    return int(value)


def check_finite(x: Tensor, name: str) -> Tensor:
    """Refuse NaN or infinite entries, saying how many and where the first one is."""
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        first = tuple(int(i) for i in torch.nonzero(bad)[0].tolist())
        raise ValueError(f"`{name}` contains {int(bad.sum())} NaN/inf value(s), the first at index {first}")
    return x


def check_states(x: Any, name: str, n: int | None = None, **kw: Any) -> Tensor:
    """States as an (N, n) float tensor with finite entries (and ``n`` columns when given)."""
    x = as_tensor(x, name, **kw)
    if x.dim() != 2:
        want = f"(N, {n})" if n is not None else "(N, n)"
        raise ValueError(f"`{name}` must have shape {want}; got shape {tuple(x.shape)}")
    if n is not None and x.shape[-1] != n:
        raise ValueError(f"`{name}` must have {n} columns (the state dimension); got shape {tuple(x.shape)}")
    if x.shape[0] == 0:
        raise ValueError(f"`{name}` holds no points (shape {tuple(x.shape)})")
    return check_finite(x, name)


def check_times(t: Any, name: str = "t", *, min_points: int = 1, **kw: Any) -> Tensor:
    """A 1-D, finite, strictly increasing time grid."""
    t = as_tensor(t, name, **kw)
    if t.dim() != 1:
        raise ValueError(f"`{name}` must be 1-D (N,); got shape {tuple(t.shape)}")
    if t.numel() < min_points:
        raise ValueError(f"`{name}` needs at least {min_points} time points; got {t.numel()}")
    check_finite(t, name)
    if t.numel() > 1:
        steps = t[1:] - t[:-1]
        if bool((steps == 0).any()):
            i = int(torch.nonzero(steps == 0)[0])
            raise ValueError(f"`{name}` has a repeated time {float(t[i])} at indices {i} and {i + 1}")
        if bool((steps < 0).any()):
            i = int(torch.nonzero(steps < 0)[0])
            raise ValueError(
                f"`{name}` must be strictly increasing (sorted); t[{i}] = {float(t[i])} > t[{i + 1}] = {float(t[i + 1])}"
            )
    return t


def as_trajectory_list(value: Any, name: str = "x", refuse_rows: bool = False) -> list[Any]:
    """A list/tuple of arrays or tensors is several trajectories; anything else is one. With
    ``refuse_rows`` (states), a list of 1-D arrays of one length (rows of one trajectory's states, not
    trajectories) is refused with a message saying so."""
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, (Tensor, np.ndarray)) for v in value):
        if refuse_rows and len(value) > 1 and all(v.ndim == 1 for v in value) and len({v.shape[0] for v in value}) == 1:
            raise ValueError(
                f"`{name}` is a list of {len(value)} 1-D arrays of length {value[0].shape[0]}: a list means one "
                f"(N_k, n) array per trajectory. Pass one trajectory's states as a single (N, n) array (e.g. "
                "np.stack of the rows)"
            )
        return list(value)
    return [value]


def check_skew_symmetric(J: Tensor, name: str = "J") -> Tensor:
    """Refuse a matrix (or batch of matrices, (..., n, n)) that is not skew-symmetric."""
    if J.dim() < 2 or J.shape[-1] != J.shape[-2]:
        raise ValueError(f"`{name}` must be square (..., n, n); got shape {tuple(J.shape)}")
    check_finite(J, name)
    err = (J + J.transpose(-1, -2)).abs().max() if J.numel() else torch.tensor(0.0)
    scale = max(1.0, float(J.abs().max())) if J.numel() else 1.0
    if float(err) > STRUCTURE_TOLERANCE * scale:
        raise ValueError(f"`{name}` must be skew-symmetric (J = -J^T); max |J + J^T| = {float(err):.3g}")
    return J


def check_psd(R: Tensor, name: str = "R") -> Tensor:
    """Refuse a matrix (or batch) that is not symmetric positive semi-definite."""
    if R.dim() < 2 or R.shape[-1] != R.shape[-2]:
        raise ValueError(f"`{name}` must be square (..., n, n); got shape {tuple(R.shape)}")
    check_finite(R, name)
    scale = max(1.0, float(R.abs().max())) if R.numel() else 1.0
    asym = (R - R.transpose(-1, -2)).abs().max() if R.numel() else torch.tensor(0.0)
    if float(asym) > STRUCTURE_TOLERANCE * scale:
        raise ValueError(f"`{name}` must be symmetric; max |R - R^T| = {float(asym):.3g}")
    min_eig = torch.linalg.eigvalsh(0.5 * (R + R.transpose(-1, -2))).min()
    if float(min_eig) < -STRUCTURE_TOLERANCE * scale:
        raise ValueError(f"`{name}` must be positive semi-definite; its smallest eigenvalue is {float(min_eig):.3g}")
    return R


def load_failure_reason(err: BaseException) -> str:
    """A short reason for a failed ``torch.load(weights_only=True)``, for a message that names the file: never
    torch's advice to retry with ``weights_only=False`` (that would run whatever code the file holds)."""
    text = str(err).strip()
    if "weights_only" in text or "Unsupported global" in text or "GLOBAL" in text or "pickle" in text.lower():
        return "it holds Python objects other than tensors and plain containers, which are never loaded"
    return text.splitlines()[0][:200] if text else type(err).__name__
