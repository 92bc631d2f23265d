"""State derivatives from (noisy) trajectories: time-GP estimators (exact, windowed; first order, or
positions only with the second derivative), measured derivatives, the smoothing error's autocorrelation
time, the joint posterior of smoothed states and derivatives (SE or Matern-5/2 time-GP; the one recipe's
estimate with its error model), and the
standardised units of second-order data."""

from .banded import DEFAULT_BAND, BandedJoint, banded_joint_posterior
from .autocorrelation import smoothing_autocorrelation_time
from .error_model import TIME_KERNELS, TimeKernel, estimate_with_error_model
from .estimate import DerivativeEstimate
from .exact import estimate_derivatives
from .joint import TimeGPJoint, joint_posterior, se_joint, stationary_terms
from .matern import estimate_derivatives_matern
from .measured import measured_derivatives
from .units import SecondOrderUnits
from .windowed import estimate_derivatives_windowed

__all__ = [
    "DEFAULT_BAND",
    "BandedJoint",
    "banded_joint_posterior",
    "DerivativeEstimate",
    "SecondOrderUnits",
    "TIME_KERNELS",
    "TimeGPJoint",
    "TimeKernel",
    "estimate_derivatives",
    "estimate_derivatives_matern",
    "estimate_derivatives_windowed",
    "estimate_with_error_model",
    "joint_posterior",
    "measured_derivatives",
    "se_joint",
    "smoothing_autocorrelation_time",
    "stationary_terms",
]
