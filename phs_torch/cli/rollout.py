"""``phs-torch rollout``: load a checkpoint, integrate the learned system from initial states, write
``.npz`` + ``.png``.

Example::

    phs-torch rollout --ckpt_path CKPT --x0 "[-3, 0]" --t_end 100 --dt 0.01 --num_samples 64 --out rollout.npz

The ``.npz`` holds

* ``t`` ``(T,)``: the time grid ``t_start, t_start + dt, ..., t_end``;
* ``mean`` ``(T, n)``: the posterior-mean model's trajectory;
* ``sample_mean`` ``(T, n)``: the mean over the sampled trajectories (``mean`` when there are none);
* ``lower``, ``upper`` ``(T, n)``: the pointwise ``(1 - level) / 2`` and ``(1 + level) / 2``
  quantiles over the sampled trajectories (equal to ``mean`` when ``num_samples`` is 0);
* ``samples`` ``(T, S, n)``: the sampled trajectories (S = ``num_samples``; ``(T, 0, n)`` for 0);
* ``band``: what the samples carry: ``H samples``, or ``H samples + process noise (...)`` for a model with a
  learned equation error (``model.regression_noise``; ``--process_noise false`` leaves it out), also printed;
* ``x0``, ``level``, ``num_samples``;
* ``input_warning``: empty, or the warning given when ``--u`` leaves the training inputs' range
  (:func:`~phs_torch.cli.integration.check_input_range`).

With several initial states (``--x0 "[[-3, 0], [2, 1]]"``, B of them) a ``(B,)`` axis follows the
sample axis: ``mean (T, B, n)``, ``samples (T, S, B, n)``. The PNG shows the first initial state,
with the true system when the checkpoint's data were simulated from a known one. For a model trained
on position-only data (``data.order: 2``), ``x0``, ``--u``, the times and every output are in the
data's units, state ``(q, q')`` (state 0 the measured position).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..dynamics import time_grid
from ..errors import ConfigError
from ..lightning import load_phs_checkpoint
from .checks import check_device, check_grid, check_memory, check_sampling, check_solver, check_states
from .integration import check_input_range, inspect_checkpoint, check_posterior, integrate, sample_options, true_trajectory, write_outputs
from .options import build_parser, claimed, parse_command
from .overlay import read_overlay

__all__ = ["main", "rollout_checkpoint"]

RolloutResult = dict[str, np.ndarray]

_OWN: list[tuple[str, Any, Any, str]] = [
    ("ckpt_path", str, ..., "a checkpoint written by phs-torch fit (or phs_torch.save_identification)"),
    ("x0", list[float] | list[list[float]], ..., 'the initial state, n numbers ("[-3, 0]"), or several ("[[-3, 0], [2, 1]]")'),
    ("t_end", float, 100.0, "the last output time"),
    ("dt", float, 0.01, "the step of the output times t_start, t_start + dt, ..., t_end (the solver's steps are adaptive)"),
    ("t_start", float, 0.0, "the first output time (the time of x0)"),
    ("u", list[float] | None, None, "a constant input, m numbers (default: no input, u = 0)"),
]


def _prepare(ckpt_path: str, x0: Any, t_end: float, dt: float, t_start: float, u: list[float] | None,
             num_samples: int, level: float, num_features: int | None, structure_posterior: str, method: str,
             rtol: float | None, atol: float | None, device: str, steps_per_sample: int = 1) -> dict[str, Any]:
    """Every check that needs no model: the options, the checkpoint's facts, the grid's memory."""
    check_sampling(num_samples, level, num_features, structure_posterior)
    solver = check_solver(method, rtol, atol, steps_per_sample)
    dev = check_device(device)
    points = check_grid(t_end, dt, t_start)
    info = inspect_checkpoint(ckpt_path)
    x0_t = check_states(x0, info.n)
    check_posterior(structure_posterior, info, num_samples)
    u_t = None
    if u is not None:
        if info.m == 0:
            raise ConfigError(f"u: the model has no input (no G); got {u!r}")
        u_t = torch.as_tensor(u, dtype=torch.float64)
        if u_t.shape != (info.m,) or not bool(torch.isfinite(u_t).all()):
            raise ConfigError(f"u: must be {info.m} finite number(s), one per input of this model (m = {info.m}); got {u!r}")
    check_memory(points, 1 if x0_t.dim() == 1 else x0_t.shape[0], info.n, num_samples, dev)
    outside = None if u_t is None else check_input_range(info, u_t, "u")
    return {"solver": solver, "device": dev, "info": info, "x0": x0_t, "u": u_t, "input_warning": outside}


def rollout_checkpoint(
    ckpt_path: str,
    x0: list[float] | list[list[float]],
    t_end: float = 100.0,
    dt: float = 0.01,
    t_start: float = 0.0,
    num_samples: int = 0,
    seed: int = 0,
    level: float = 0.95,
    structure_posterior: str = "auto",
    num_features: int | None = None,
    u: list[float] | None = None,
    method: str = "dopri5",
    rtol: float | None = None,
    atol: float | None = None,
    steps_per_sample: int = 1,
    device: str = "cpu",
    progress: bool = False,
    process_noise: bool = True,
) -> RolloutResult:
    """Roll out a trained checkpoint from ``x0``; the arrays of the module docstring (plus, for the
    plot, ``truth (T, [B,] n)`` when the checkpoint's data came from a known system)."""
    checked = _prepare(ckpt_path, x0, t_end, dt, t_start, u, num_samples, level, num_features, structure_posterior,
                       method, rtol, atol, device, steps_per_sample)
    t = time_grid(t_end, dt, t_start)
    u_t, info = checked["u"], checked["info"]
    module = load_phs_checkpoint(ckpt_path, map_location=checked["device"])
    model_u = None if u_t is None else info.model_inputs(u_t).to(checked["device"])
    result = integrate(module, info.model_states(checked["x0"]), info.model_time(t), model_u,
                       num_samples=num_samples, seed=seed, level=level,
                       sample_options=sample_options(structure_posterior, num_features),
                       solver=checked["solver"], progress=progress, process_noise=process_noise)
    truth = true_trajectory(info, checked["x0"], t, u_t)
    arrays: RolloutResult = {
        "t": t.numpy(),
        "mean": info.data_states(result.mean).cpu().numpy(),
        "sample_mean": info.data_states(result.sample_mean).cpu().numpy(),
        "lower": info.data_states(result.lower).cpu().numpy(),
        "upper": info.data_states(result.upper).cpu().numpy(),
        "samples": info.data_states(result.samples).cpu().numpy(),
        "x0": checked["x0"].numpy(),
        "level": np.asarray(level),
        "num_samples": np.asarray(num_samples),
        "band": np.asarray(result.band),
        "input_warning": np.asarray(checked["input_warning"] or ""),
    }
    if truth is not None:
        arrays["truth"] = truth.numpy()
    return arrays


def main(argv: list[str] | None = None) -> Path:
    """Entry point of ``phs-torch rollout``."""
    parser = build_parser(
        "phs-torch rollout",
        "Integrate a checkpoint's learned system from initial states (constant input) and write an .npz (t, mean, "
        "lower, upper, samples) and a PNG (with the true system when the training data were simulated from one).",
        _OWN,
        "rollout.npz",
    )
    options, outputs = parse_command(parser, argv)
    with claimed(outputs):
        measured = None
        if outputs["overlay"] is not None:  # checked before the work, also without a plot
            measured = read_overlay(outputs["overlay"], outputs["overlay_trajectory"], inspect_checkpoint(options["ckpt_path"]))
        arrays = rollout_checkpoint(**options)
        return write_outputs(arrays, arrays, outputs["out"], outputs["png"], plot=outputs["plot"],
                             info=inspect_checkpoint(options["ckpt_path"]), truth=arrays.get("truth"), what="rollout",
                             measured=measured)
