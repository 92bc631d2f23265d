"""Checks of the ``rollout``/``simulate`` options, all done before the checkpoint is loaded or anything
is integrated; each failure is a :class:`~phs_torch.errors.ConfigError` that names the option."""

from __future__ import annotations

import math
import os
from typing import Any

import torch
from torchdiffeq._impl.odeint import SOLVERS  # torchdiffeq exposes its method table only here
from torchdiffeq._impl.solvers import FixedGridODESolver  # (and its fixed-step base class only here)

from ..errors import ConfigError

__all__ = [
    "MEMORY_FRACTION",
    "available_memory",
    "check_device",
    "check_grid",
    "check_memory",
    "check_sampling",
    "check_solver",
    "check_states",
    "format_bytes",
]

#: an output may take at most this fraction of the memory available when the command starts
MEMORY_FRACTION = 0.5


def check_solver(method: str, rtol: float | None, atol: float | None, steps_per_sample: int = 1) -> dict[str, Any]:
    """torchdiffeq keyword arguments from ``--method``, ``--rtol``, ``--atol`` (None: the library's defaults), with
    ``steps_per_sample`` > 1 of a fixed-step solver as the key ``steps_per_sample`` (the command's integration turns it
    into the step size of its time grid)."""
    if method not in SOLVERS:
        raise ConfigError(f"method: unknown ODE solver {method!r}; choose one of {sorted(SOLVERS)}")
    out: dict[str, Any] = {"method": method}
    if isinstance(steps_per_sample, bool) or not isinstance(steps_per_sample, int) or steps_per_sample < 1:
        raise ConfigError(f"steps_per_sample: must be a positive int; got {steps_per_sample!r}")
    if steps_per_sample > 1:
        if not issubclass(SOLVERS[method], FixedGridODESolver):
            fixed = sorted(k for k, v in SOLVERS.items() if issubclass(v, FixedGridODESolver))
            raise ConfigError(f"steps_per_sample: applies to the fixed-step solvers ({', '.join(fixed)}); {method} "
                              "chooses its own steps (set --rtol / --atol)")
        out["steps_per_sample"] = steps_per_sample
    for name, value in (("rtol", rtol), ("atol", atol)):
        if value is None:
            continue
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f"{name}: must be a positive tolerance; got {value!r}")
        out[name] = float(value)
    return out


def check_sampling(num_samples: int, level: float, num_features: int | None, structure_posterior: str) -> None:
    """``--num_samples`` >= 0, ``--level`` in (0, 1), ``--num_features`` positive and even,
    ``--structure_posterior`` auto, none or laplace."""
    if num_samples < 0:
        raise ConfigError(f"num_samples: must be >= 0; got {num_samples}")
    if not 0 < level < 1:
        raise ConfigError(f"level: must be in (0, 1), e.g. 0.95; got {level}")
    if num_features is not None and (num_features < 2 or num_features % 2):
        raise ConfigError(f"num_features: must be a positive even number (cosine and sine pairs); got {num_features}")
    if structure_posterior not in ("auto", "none", "laplace"):
        raise ConfigError(f"structure_posterior: must be 'auto', 'none' or 'laplace'; got {structure_posterior!r}")


def check_device(device: str) -> torch.device:
    """The torch device ``--device`` names, if this machine has it."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"device: not a torch device: {device!r} ({err}); e.g. cpu, cuda, cuda:1") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device: {device!r} but CUDA is not available on this machine; use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device: {device!r} but this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type != "cpu":
        raise ConfigError(f"device: {device!r} is not supported; use cpu or cuda[:k]")
    return dev


def check_states(x0: Any, n: int, name: str = "x0") -> torch.Tensor:
    """``x0`` as one state ``(n,)`` or several ``(B, n)``, float64, finite."""
    rows = x0 if isinstance(x0, (list, tuple)) and x0 and all(isinstance(r, (list, tuple)) for r in x0) else None
    if rows is not None and len({len(r) for r in rows}) > 1:
        raise ConfigError(f"{name}: every initial state needs n = {n} numbers; got rows of lengths {[len(r) for r in rows]}")
    try:
        out = torch.as_tensor(x0, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise ConfigError(f"{name}: expected {n} numbers (or a list of such states); got {x0!r}") from None
    if out.dim() not in (1, 2) or out.shape[-1] != n or out.numel() == 0:
        raise ConfigError(f"{name}: must be {n} numbers (or a list of such states) for this n = {n} model; got {x0!r}")
    if not bool(torch.isfinite(out).all()):
        raise ConfigError(f"{name}: must be finite; got {x0!r}")
    return out


def check_grid(t_end: float, dt: float, t_start: float) -> int:
    """The number of points of the grid ``t_start, t_start + dt, ..., t_end`` (checked, not built)."""
    for name, value in (("t_end", t_end), ("dt", dt), ("t_start", t_start)):
        if not math.isfinite(value):
            raise ConfigError(f"{name}: must be finite; got {value}")
    if not dt > 0:
        raise ConfigError(f"dt: must be positive; got {dt}")
    if not t_end > t_start:
        raise ConfigError(f"t_end: must be larger than t_start = {t_start}; got {t_end}")
    return int(math.floor((t_end - t_start) / dt + 1e-9)) + 1


def available_memory(device: torch.device) -> int:
    """Bytes of memory available for new tensors on ``device`` (the OS's estimate for the CPU)."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as file:
            for line in file:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))


def format_bytes(size: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if size < 1000 or unit == "PB":
            return f"{size:.3g} {unit}"
        size /= 1000
    return f"{size:.3g} PB"  # pragma: no cover


def check_memory(points: int, states: int, n: int, num_samples: int, device: torch.device, what: str = "t_end, dt") -> None:
    """Refuse an output of ``points`` times x ``states`` initial states x ``n`` that would not fit:
    the samples (``num_samples`` trajectories, their sorted copy and the bands) and the mean, in float64."""
    needed = 8.0 * points * states * n * (3 * num_samples + 8)
    limit = MEMORY_FRACTION * available_memory(device)
    if needed > limit:
        raise ConfigError(
            f"{what}: the time grid has {points:.3g} points; the outputs would need about {format_bytes(needed)} of "
            f"memory, more than {100 * MEMORY_FRACTION:g} % of the {format_bytes(limit / MEMORY_FRACTION)} available "
            "on this machine; use a larger dt, a shorter span or fewer samples"
        )
