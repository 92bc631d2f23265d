"""Dynamics: input signals (recorded, callable, constant), port-Hamiltonian vector fields and their
integration (torchdiffeq)."""

from .integrate import model_time_options, rollout, time_grid
from .signals import (
    INTERPOLATIONS,
    InputSignal,
    RecordedInput,
    TimeScaledSignal,
    as_input_signal,
    model_time_signal,
    sample_inputs,
)
from .vector_field import PHSVectorField

__all__ = [
    "INTERPOLATIONS",
    "InputSignal",
    "PHSVectorField",
    "RecordedInput",
    "TimeScaledSignal",
    "as_input_signal",
    "model_time_options",
    "model_time_signal",
    "rollout",
    "sample_inputs",
    "time_grid",
]
