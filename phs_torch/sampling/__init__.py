"""Posterior sample paths of the Hamiltonian (pathwise conditioning): a Fourier-feature prior path plus
update paths, drawn from the exact or the sparse model, as differentiable functions and vector fields."""

from .draw import DEFAULT_NUM_FEATURES, draw_paths, sample_hamiltonians
from .fourier import FourierPrior
from .mean import BasisWeightPath, MeanPath
from .paths import GradientMethod, HamiltonianSamples, SampledPHS, SampleVectorField
from .updates import DerivativeDataUpdate, InducingValueUpdate, UpdatePath

__all__ = [
    "DEFAULT_NUM_FEATURES",
    "BasisWeightPath",
    "DerivativeDataUpdate",
    "FourierPrior",
    "GradientMethod",
    "HamiltonianSamples",
    "InducingValueUpdate",
    "MeanPath",
    "SampleVectorField",
    "SampledPHS",
    "UpdatePath",
    "draw_paths",
    "sample_hamiltonians",
]
