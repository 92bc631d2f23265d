"""GP-PHS models: exact and sparse variational, with one prediction interface (:class:`PHSPredictive`)."""

from .exact import ExactPHSModel
from .hyperparameters import hyperparameter_values
from .inducing import HamiltonianInducingStrategy, select_inducing_points
from .mean import (
    HamiltonianMean,
    KineticEnergy,
    ModuleMean,
    PolynomialMean,
    as_hamiltonian_mean,
)
from .polynomial import PolynomialBasis
from .posterior import PHSPredictive
from .start import linear_start
from .variational import VariationalPHSModel

__all__ = [
    "ExactPHSModel",
    "HamiltonianInducingStrategy",
    "HamiltonianMean",
    "KineticEnergy",
    "ModuleMean",
    "PHSPredictive",
    "PolynomialBasis",
    "PolynomialMean",
    "VariationalPHSModel",
    "as_hamiltonian_mean",
    "hyperparameter_values",
    "linear_start",
    "select_inducing_points",
]
