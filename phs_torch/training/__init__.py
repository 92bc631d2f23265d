"""Fitting GP-PHS models: exact marginal likelihood (full batch), the variational ELBO (minibatches),
the collapsed sparse bound (full data, L-BFGS), multi-start, the Laplace approximation of J/R and the entries'
standard errors, warnings for entries at a bound, the polynomial pre-fit start, explicit polynomial basis
functions of H, and :func:`identify` (the one recipe from Python; its result is saved as a checkpoint by
:func:`phs_torch.lightning.save_identification`)."""

from .basis import BasisPrior, basis_design, basis_marginal_loss, condition_on_basis
from .bounds import AT_BOUND_RTOL, boundary_messages, warn_at_bounds
from .collapsed import (
    collapsed_bound,
    collapsed_warm_start,
    fit_collapsed,
    set_optimal_variational_distribution,
)
from .exact import exact_mll_loss, fit_exact, marginal_closure
from .identify import Identification, identify
from .laplace import StructurePosterior, entry_standard_errors, laplace_structure
from .optimizers import (
    best_of_starts,
    LBFGSMemory,
    lbfgs,
    lbfgs_memory,
    warm_start_lbfgs,
    VARIATIONAL_DEFAULTS,
    VariationalDefaults,
    split_variational_parameters,
    variational_optimizers,
)
from .prefit import PrefitResult, prefit_start, prefit_structure, structure_parameters
from .recipe import (
    NOISE_MODELS,
    CoarseFit,
    RecipeProblem,
    attach_basis_prior,
    basis_prior,
    coarse_fit,
    entry_disagreements,
    entry_values,
    final_tolerance,
    hamiltonian_base_kernel,
    recipe_model,
    standardised_problem,
    start_entries,
    start_hyperparameters,
    variational_recipe_model,
)
from .results import FitResult, VariationalFitResult
from .variational import fit_variational, variational_elbo_loss
from .refine import RefineResult, ShootingWindows, refine_simulation, shooting_windows  # simulation-error refinement

__all__ = [
    "AT_BOUND_RTOL",
    "NOISE_MODELS",
    "CoarseFit",
    "LBFGSMemory",
    "RecipeProblem",
    "VARIATIONAL_DEFAULTS",
    "BasisPrior",
    "FitResult",
    "Identification",
    "PrefitResult",
    "start_hyperparameters",
    "variational_recipe_model",
    "RefineResult",
    "ShootingWindows",
    "StructurePosterior",
    "VariationalDefaults",
    "VariationalFitResult",
    "attach_basis_prior",
    "basis_design",
    "basis_prior",
    "basis_marginal_loss",
    "best_of_starts",
    "boundary_messages",
    "coarse_fit",
    "collapsed_bound",
    "collapsed_warm_start",
    "condition_on_basis",
    "entry_disagreements",
    "entry_standard_errors",
    "entry_values",
    "exact_mll_loss",
    "final_tolerance",
    "fit_collapsed",
    "fit_exact",
    "fit_variational",
    "hamiltonian_base_kernel",
    "identify",
    "laplace_structure",
    "lbfgs",
    "lbfgs_memory",
    "marginal_closure",
    "prefit_start",
    "prefit_structure",
    "recipe_model",
    "refine_simulation",
    "set_optimal_variational_distribution",
    "shooting_windows",
    "split_variational_parameters",
    "standardised_problem",
    "start_entries",
    "structure_parameters",
    "variational_elbo_loss",
    "variational_optimizers",
    "warn_at_bounds",
    "warm_start_lbfgs",
]
