"""phs_torch: Gaussian-process port-Hamiltonian systems (GP-PHS) on PyTorch and GPyTorch.

Learn the Hamiltonian H of dx/dt = (J - R) grad H(x) + G(x) u from trajectories with a GP prior on
H, so that every prediction is a physically valid port-Hamiltonian system. The recommended path is
:func:`identify` (the one recipe, :mod:`phs_torch.training.recipe`), whose model predicts, samples and rolls
out in the data's units.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: the public names and the subpackage each comes from; a name's subpackage is imported when the name
#: is first used (PEP 562), so that ``import phs_torch`` and the command line's ``--help`` load no torch
_SOURCES: dict[str, str] = {
    **dict.fromkeys(['TrajectoryBands', 'sample_identified', 'sample_rollout'], "bands"),
    **dict.fromkeys(['Composite', 'KnownPart', 'LearnedPart', 'energy_balance', 'feedback', 'junction'], "composition"),
    **dict.fromkeys(['PHSData', 'as_dataset', 'prepare_data'], "data"),
    **dict.fromkeys([
        'DerivativeEstimate', 'estimate_derivatives', 'estimate_derivatives_windowed',
        'measured_derivatives', 'smoothing_autocorrelation_time',
    ], "derivatives"),
    **dict.fromkeys(['PHSVectorField', 'rollout'], "dynamics"),
    **dict.fromkeys(['PHSKernel'], "kernels"),
    **dict.fromkeys(['KnownNoiseGaussianLikelihood'], "likelihoods"),
    **dict.fromkeys([
        'ExactPHSModel', 'KineticEnergy', 'VariationalPHSModel', 'linear_start',
        'select_inducing_points',
    ], "models"),
    **dict.fromkeys(['RegressionNoise'], "noise"),
    **dict.fromkeys(['HamiltonianSamples', 'sample_hamiltonians'], "sampling"),
    **dict.fromkeys([
        'ConstantMatrix', 'DiagonalDissipation', 'FactorDissipation', 'InputMatrix', 'PHSStructure',
        'SkewSymmetricMatrix', 'Standardisation', 'build_structure',
    ], "structure"),
    **dict.fromkeys([
        'FitResult', 'Identification', 'StructurePosterior', 'VariationalFitResult',
        'collapsed_bound', 'exact_mll_loss', 'fit_collapsed', 'fit_exact', 'fit_variational',
        'identify', 'laplace_structure', 'variational_elbo_loss',
    ], "training"),
    **dict.fromkeys(['load_identification', 'load_phs_checkpoint', 'save_identification'], "lightning"),
}

if TYPE_CHECKING:  # what static checkers and IDEs see: the same names, imported eagerly
    from .bands import TrajectoryBands, sample_identified, sample_rollout
    from .composition import Composite, KnownPart, LearnedPart, energy_balance, feedback, junction
    from .data import PHSData, as_dataset, prepare_data
    from .derivatives import (
        DerivativeEstimate,
        estimate_derivatives,
        estimate_derivatives_windowed,
        measured_derivatives,
        smoothing_autocorrelation_time,
    )
    from .dynamics import PHSVectorField, rollout
    from .kernels import PHSKernel
    from .likelihoods import KnownNoiseGaussianLikelihood
    from .models import ExactPHSModel, KineticEnergy, VariationalPHSModel, linear_start, select_inducing_points
    from .noise import RegressionNoise
    from .sampling import HamiltonianSamples, sample_hamiltonians
    from .structure import (
        ConstantMatrix,
        DiagonalDissipation,
        FactorDissipation,
        InputMatrix,
        PHSStructure,
        SkewSymmetricMatrix,
        Standardisation,
        build_structure,
    )
    from .training import (
        FitResult,
        Identification,
        StructurePosterior,
        VariationalFitResult,
        collapsed_bound,
        exact_mll_loss,
        fit_collapsed,
        fit_exact,
        fit_variational,
        identify,
        laplace_structure,
        variational_elbo_loss,
    )
    from .lightning import load_identification, load_phs_checkpoint, save_identification


def __getattr__(name: str) -> Any:
    source = _SOURCES.get(name)
    if source is None:
        raise AttributeError(f"module 'phs_torch' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{source}", __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_SOURCES})


__all__ = [
    "Composite",
    "ConstantMatrix",
    "DerivativeEstimate",
    "DiagonalDissipation",
    "ExactPHSModel",
    "FactorDissipation",
    "FitResult",
    "HamiltonianSamples",
    "Identification",
    "InputMatrix",
    "KineticEnergy",
    "KnownPart",
    "KnownNoiseGaussianLikelihood",
    "LearnedPart",
    "PHSData",
    "PHSKernel",
    "PHSStructure",
    "PHSVectorField",
    "RegressionNoise",
    "SkewSymmetricMatrix",
    "Standardisation",
    "StructurePosterior",
    "TrajectoryBands",
    "VariationalFitResult",
    "VariationalPHSModel",
    "as_dataset",
    "build_structure",
    "collapsed_bound",
    "energy_balance",
    "estimate_derivatives",
    "estimate_derivatives_windowed",
    "exact_mll_loss",
    "feedback",
    "fit_collapsed",
    "fit_exact",
    "fit_variational",
    "identify",
    "junction",
    "laplace_structure",
    "linear_start",
    "load_identification",
    "load_phs_checkpoint",
    "measured_derivatives",
    "prepare_data",
    "rollout",
    "save_identification",
    "sample_hamiltonians",
    "sample_identified",
    "sample_rollout",
    "select_inducing_points",
    "smoothing_autocorrelation_time",
    "variational_elbo_loss",
]
