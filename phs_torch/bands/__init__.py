"""Trajectory bands: sampled port-Hamiltonian models rolled out in one batched solve, their quantile
bands, coverage and widths; and the sampled trajectories of an identified system in the data's units."""

from .identified import (
    DEFAULT_WARN_DISTANCE,
    DEFAULT_WARN_ENERGY,
    band_structure_posterior,
    sample_identified,
    warn_extrapolated_band,
)
from .rollout import DEFAULT_LEVELS, TrajectoryBands, quantiles, sample_rollout

__all__ = [
    "DEFAULT_LEVELS",
    "DEFAULT_WARN_DISTANCE",
    "DEFAULT_WARN_ENERGY",
    "TrajectoryBands",
    "band_structure_posterior",
    "quantiles",
    "sample_identified",
    "sample_rollout",
    "warn_extrapolated_band",
]
