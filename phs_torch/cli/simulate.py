"""``phs-torch simulate``: drive a checkpoint's learned system with a recorded input signal.

Example::

    phs-torch simulate --ckpt_path CKPT --input signal.npz --out response.npz --num_samples 64

The input ``.npz`` holds ``t (T,)`` (strictly increasing) and ``u (T, m)`` (``(T,)`` for m = 1; no
``u`` for a model without input), and optionally ``x0 (n,)``, the initial state (default: the state
at rest, x = 0; ``--x0`` overrides it). Between the samples u is interpolated
(``--interpolation``: ``cubic``, the default of :class:`phs_torch.dynamics.RecordedInput`, ``linear``
or ``zoh``); where an adaptive solver's last step evaluates the system past the last sample, u holds
its last value. The output ``.npz`` holds

* ``t (T,)``: the input's times;
* ``mean (T, n)``: the posterior-mean model's response;
* ``lower``, ``upper`` ``(T, n)``: the central ``level`` band (95 %) of the sampled responses
  (equal to ``mean`` for ``--num_samples 0``);
* ``samples (T, S, n)``: the sampled responses (time first, as ``rollout`` and
  :func:`phs_torch.bands.sample_rollout` hold them; ``(T, 0, n)`` for 0 samples);
* ``x0 (n,)``, ``level``, ``num_samples``, ``interpolation``, and ``truth (T, n)`` when the
  checkpoint's data were simulated from a known system;
* ``band``: what the samples carry (H samples, and the learned equation error as process noise when the model has
  one and ``--process_noise`` is on, the default), also printed;
* ``input_warning``: empty, or the warning given when the input leaves the training inputs' range by more than
  :data:`~phs_torch.cli.integration.INPUT_RANGE_FACTOR` (:func:`~phs_torch.cli.integration.check_input_range`):
  there the response is the prior's extrapolation.

For a model trained on position-only data (``data.order: 2``) the state is ``(q, q')`` in the data's
units (state 0 is the measured position), whatever units the model was trained in: ``t``, ``u``,
``x0`` and every output are converted at the boundary.

A PNG as ``rollout`` writes it goes next to it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from ..dynamics import INTERPOLATIONS, RecordedInput
from ..errors import ConfigError
from ..lightning import load_phs_checkpoint
from .checks import check_device, check_memory, check_sampling, check_solver, check_states
from ..trajectories import read_npz_file
from .integration import (
    CheckpointInfo,
    check_input_range,
    inspect_checkpoint,
    check_posterior,
    integrate,
    sample_options,
    true_trajectory,
    write_outputs,
)
from .options import build_parser, claimed, parse_command
from .overlay import read_overlay

__all__ = ["InputFile", "main", "read_input_file", "simulate_checkpoint"]

_OWN: list[tuple[str, Any, Any, str]] = [
    ("ckpt_path", str, ..., "a checkpoint written by phs-torch fit (or phs_torch.save_identification)"),
    ("input", str, ..., "an .npz with t (T,), u (T, m) (or (T,) for m = 1) and optionally x0 (n,)"),
    ("x0", list[float] | None, None, "the initial state, n numbers (default: the file's x0, else x = 0)"),
    ("interpolation", Literal["zoh", "linear", "cubic"] | None, None,
     f"how u is interpolated between its samples: {', '.join(INTERPOLATIONS)} (default: RecordedInput's, cubic)"),
]

InputFile = dict[str, np.ndarray]


def read_input_file(path: str, info: CheckpointInfo) -> InputFile:
    """The checked arrays ``t (T,)``, ``u (T, m)`` (absent for m = 0) and ``x0 (n,)`` (if present)."""
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"input: file not found: {path}")
    arrays = read_npz_file(file, "input: ")
    where = f"input {path}"
    if "t" not in arrays:
        raise ConfigError(f"{where}: missing key `t` (the sample times); found {sorted(arrays)}")
    if info.m and "u" not in arrays:
        raise ConfigError(f"{where}: missing key `u` (the input samples, (T, {info.m})); found {sorted(arrays)}")
    if not info.m and "u" in arrays:
        raise ConfigError(f"{where}: has `u` but the model has no input (no G)")
    out: InputFile = {}
    for key in ("t", "u", "x0"):
        if key not in arrays:
            continue
        value = arrays[key]
        if not np.issubdtype(value.dtype, np.number) or np.iscomplexobj(value):
            raise ConfigError(f"{where}: `{key}` must hold real numbers; got dtype {value.dtype}")
        value = value.astype(np.float64)
        bad = ~np.isfinite(value)
        if bad.any():
            raise ConfigError(f"{where}: `{key}` has {int(bad.sum())} NaN/inf value(s), the first at index "
                              f"{tuple(int(i) for i in np.argwhere(bad)[0])}")
        out[key] = value
    t = out["t"]
    if t.ndim != 1 or t.shape[0] < 2:
        raise ConfigError(f"{where}: `t` must have shape (T,) with T >= 2; got {t.shape}")
    steps = np.diff(t)
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0))
        raise ConfigError(f"{where}: `t` must be strictly increasing; t[{k}] = {t[k]:g} >= t[{k + 1}] = {t[k + 1]:g}")
    if "u" in out:
        u = out["u"][:, None] if out["u"].ndim == 1 else out["u"]
        if u.ndim != 2 or u.shape[0] != t.shape[0]:
            raise ConfigError(f"{where}: `u` must have shape (T, m) = ({t.shape[0]}, {info.m}) like `t`; got {out['u'].shape}")
        if u.shape[1] != info.m:
            raise ConfigError(f"{where}: `u` has {u.shape[1]} input channel(s) but the model has m = {info.m}")
        out["u"] = u
    if "x0" in out and out["x0"].shape != (info.n,):
        raise ConfigError(f"{where}: `x0` must have shape ({info.n},) for this n = {info.n} model; got {out['x0'].shape}")
    return out


def simulate_checkpoint(
    ckpt_path: str,
    input: str,
    x0: list[float] | None = None,
    interpolation: str | None = None,
    num_samples: int = 0,
    seed: int = 0,
    level: float = 0.95,
    structure_posterior: str = "auto",
    num_features: int | None = None,
    method: str = "dopri5",
    rtol: float | None = None,
    atol: float | None = None,
    steps_per_sample: int = 1,
    device: str = "cpu",
    progress: bool = False,
    process_noise: bool = True,
) -> dict[str, np.ndarray]:
    """The response of a checkpoint to the recorded input of ``input``: the arrays of the module docstring."""
    check_sampling(num_samples, level, num_features, structure_posterior)
    solver = check_solver(method, rtol, atol, steps_per_sample)
    if interpolation is not None and interpolation not in INTERPOLATIONS:
        raise ConfigError(f"interpolation: must be one of {', '.join(INTERPOLATIONS)}; got {interpolation!r}")
    dev = check_device(device)
    info = inspect_checkpoint(ckpt_path)
    check_posterior(structure_posterior, info, num_samples)
    arrays = read_input_file(input, info)
    if x0 is not None:
        start = check_states(x0, info.n)
        if start.dim() != 1:
            raise ConfigError(f"x0: must be one state of {info.n} numbers; got {x0!r}")
    else:
        start = torch.as_tensor(arrays.get("x0", np.zeros(info.n)), dtype=torch.float64)
    t = torch.as_tensor(arrays["t"], dtype=torch.float64)
    check_memory(t.shape[0], 1, info.n, num_samples, dev, what=f"input {input}")
    kwargs = {} if interpolation is None else {"interpolation": interpolation}
    u = model_u = None
    outside = None
    if info.m:
        recorded = torch.as_tensor(arrays["u"], dtype=torch.float64)
        outside = check_input_range(info, recorded, f"input {input}")
        u = RecordedInput(t, recorded, **kwargs)
        # a model trained in standardised units sees the input in them: its time and values converted
        model_u = u if info.units is None else RecordedInput(info.model_time(t), info.model_inputs(recorded), **kwargs)
    module = load_phs_checkpoint(ckpt_path, map_location=dev)
    result = integrate(module, info.model_states(start), info.model_time(t), None if model_u is None else model_u.to(dev),
                       num_samples=num_samples, seed=seed, level=level,
                       sample_options=sample_options(structure_posterior, num_features), solver=solver, progress=progress,
                       process_noise=process_noise)
    out = {
        "t": arrays["t"],
        "mean": info.data_states(result.mean).cpu().numpy(),
        "lower": info.data_states(result.lower).cpu().numpy(),
        "upper": info.data_states(result.upper).cpu().numpy(),
        "samples": info.data_states(result.samples).cpu().numpy(),  # (T, S, n)
        "x0": start.numpy(),
        "level": np.asarray(level),
        "num_samples": np.asarray(num_samples),
        "band": np.asarray(result.band),
        "interpolation": np.asarray(u.interpolation if u is not None else "none"),
        "input_warning": np.asarray(outside or ""),
    }
    truth = true_trajectory(info, start, t, u)
    if truth is not None:
        out["truth"] = truth.numpy()
    return out


def main(argv: list[str] | None = None) -> Path:
    """Entry point of ``phs-torch simulate``."""
    parser = build_parser(
        "phs-torch simulate",
        "Drive a checkpoint's learned system with a recorded input signal (an .npz with t and u) and write its response "
        "(.npz with t, mean, lower, upper, samples (T, S, n)) and a PNG.",
        _OWN,
        "simulation.npz",
    )
    options, outputs = parse_command(parser, argv)
    with claimed(outputs):
        measured = None
        if outputs["overlay"] is not None:  # checked before the work, also without a plot
            measured = read_overlay(outputs["overlay"], outputs["overlay_trajectory"], inspect_checkpoint(options["ckpt_path"]))
        arrays = simulate_checkpoint(**options)
        return write_outputs(arrays, arrays, outputs["out"], outputs["png"], plot=outputs["plot"],
                             info=inspect_checkpoint(options["ckpt_path"]), truth=arrays.get("truth"), what="simulation",
                             title=f"response to {Path(options['input']).name} from x(0) = {arrays['x0'].tolist()}",
                             measured=measured)
