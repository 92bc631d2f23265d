"""Fitting GP-PHS models: exact marginal likelihood (full batch), the variational ELBO (minibatches),
the collapsed sparse bound (full data, L-BFGS), multi-start, the Laplace approximation of J/R, warnings for
entries at a bound, the polynomial pre-fit start, and :func:`identify` (the robust default pipeline)."""

from .collapsed import collapsed_bound, collapsed_warm_start, fit_collapsed, set_optimal_variational_distribution
from .bounds import AT_BOUND_RTOL, boundary_messages, warn_at_bounds
from .exact import exact_mll_loss, fit_exact
from .identify import Identification, identify
from .laplace import StructurePosterior, entry_standard_errors, laplace_structure
from .lbfgs import lbfgs
from .multistart import best_of_starts
from .prefit import PrefitResult, prefit_start, prefit_structure, structure_parameters
from .optimizers import VARIATIONAL_DEFAULTS, VariationalDefaults, split_variational_parameters, variational_optimizers
from .results import FitResult, VariationalFitResult
from .variational import fit_variational, variational_elbo_loss

__all__ = [
    "AT_BOUND_RTOL",
    "VARIATIONAL_DEFAULTS",
    "FitResult",
    "Identification",
    "PrefitResult",
    "StructurePosterior",
    "VariationalDefaults",
    "VariationalFitResult",
    "best_of_starts",
    "boundary_messages",
    "collapsed_bound",
    "collapsed_warm_start",
    "entry_standard_errors",
    "exact_mll_loss",
    "fit_collapsed",
    "fit_exact",
    "fit_variational",
    "identify",
    "laplace_structure",
    "lbfgs",
    "prefit_start",
    "prefit_structure",
    "set_optimal_variational_distribution",
    "split_variational_parameters",
    "structure_parameters",
    "variational_elbo_loss",
    "variational_optimizers",
    "warn_at_bounds",
]
