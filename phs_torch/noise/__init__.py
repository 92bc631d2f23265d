"""The noise of the GP-PHS regression: known per-output variances, learned per-row variances and AR(p)
equation error (:class:`RegressionNoise`), its dense and whitened forms, the exact model's likelihood, and the errors-in-variables covariance of the
time-GP's joint error model with its dense-noise likelihood, and for long trajectories its banded form with
its block innovations filter."""

from .ar import ar_to_pacf, autocovariance, innovation_ratios, predictor_table, yule_walker
from .banded import BandedNoise, block_innovations, errors_in_variables_band, past_blocks
from .errors_in_variables import DenseNoiseGaussianLikelihood, diagonal_blocks, errors_in_variables_covariance
from .likelihood import RegressionNoiseLikelihood
from .regression import RegressionNoise, Whitening, trajectory_positions

__all__ = [
    "BandedNoise",
    "DenseNoiseGaussianLikelihood",
    "RegressionNoise",
    "RegressionNoiseLikelihood",
    "Whitening",
    "ar_to_pacf",
    "autocovariance",
    "block_innovations",
    "diagonal_blocks",
    "errors_in_variables_band",
    "errors_in_variables_covariance",
    "innovation_ratios",
    "past_blocks",
    "predictor_table",
    "trajectory_positions",
    "yule_walker",
]
