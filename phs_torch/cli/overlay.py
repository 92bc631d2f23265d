"""``--overlay`` of ``rollout`` and ``simulate``: the measured trajectory drawn over the plot.

``--overlay PATH`` reads a trajectory file (the layout of ``phs-torch fit``'s ``data.path``: ``t``, ``x`` and
optionally ``trajectory``, ``.npz`` or ``.csv``); ``--overlay training`` takes the data the checkpoint was trained
on (its ``data.path``, or the known or measured data set ``data.source`` with its ``source_options``). The first
trajectory (``--overlay_trajectory`` another) is drawn as points, in the data's units, on its time axis.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..lightning import read_trajectory_source
from .integration import CheckpointInfo

__all__ = ["read_overlay"]


def read_overlay(overlay: str | None, trajectory: int, info: CheckpointInfo) -> tuple[np.ndarray, np.ndarray] | None:
    """``(t (T',), x (T', c))`` of ``--overlay`` (see the module doc; None without one), checked against the model."""
    if overlay is None:
        return None
    if overlay == "training":
        data = info.training_data
        if not data or (data.get("path") is None and data.get("source") is None):
            raise ConfigError(f"overlay: 'training' needs a checkpoint of phs-torch fit that names its data; {info.path} "
                              "does not: give the measured trajectory's file (--overlay PATH)")
        trajs = read_trajectory_source(data.get("path"), data.get("source"), dict(data.get("source_options") or {}))
    else:
        if not Path(overlay).is_file():
            raise ConfigError(f"overlay: file not found: {overlay} (a trajectory file with t, x, or 'training')")
        trajs = read_trajectory_source(overlay, None, {})
    if not 0 <= trajectory < len(trajs.t):
        raise ConfigError(f"overlay_trajectory: {trajs.source} has {len(trajs.t)} trajectories (0..{len(trajs.t) - 1}); "
                          f"got {trajectory}")
    if trajs.n > info.n:
        raise ConfigError(f"overlay: {trajs.source} has {trajs.n} state columns, more than the model's n = {info.n}")
    return trajs.t[trajectory], trajs.x[trajectory]
