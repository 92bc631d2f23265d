"""Fitting GP-PHS models: exact marginal likelihood (full batch), the variational ELBO (minibatches)
and the collapsed sparse bound (full data, L-BFGS)."""

from .collapsed import collapsed_bound, collapsed_warm_start, fit_collapsed, set_optimal_variational_distribution
from .exact import FitResult, exact_mll_loss, fit_exact
from .variational import VariationalFitResult, fit_variational, variational_elbo_loss

__all__ = [
    "FitResult",
    "VariationalFitResult",
    "collapsed_bound",
    "collapsed_warm_start",
    "exact_mll_loss",
    "fit_collapsed",
    "fit_exact",
    "fit_variational",
    "set_optimal_variational_distribution",
    "variational_elbo_loss",
]
