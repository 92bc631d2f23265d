"""Known port-Hamiltonian systems: closed-form Hamiltonians with their structure, simulation with
noise, the registered case studies the configs simulate and evaluate against, and measured data sets
(the Silverbox benchmark); and the generalisation suite of literature systems (:mod:`.suite`)."""

from .cases import CASES, KnownCase, get_case, magnet_data
from .coupled_msd import MSD_PARAMETERS, coupled_msd, coupled_msd_data
from .known import KnownPHS, Trajectory, simulate
from .magnet import magnet_gradient, magnet_hamiltonian, magnet_input, magnet_oscillator, magnet_training_data
from .measured import MEASURED
from .silverbox import SilverboxData, load_silverbox
from .suite import HELDOUT, HELDOUT_CASES, SUITE, SUITE_CASES, get_suite_case

__all__ = [
    "CASES",
    "KnownCase",
    "KnownPHS",
    "MEASURED",
    "MSD_PARAMETERS",
    "HELDOUT",
    "HELDOUT_CASES",
    "SUITE",
    "SUITE_CASES",
    "SilverboxData",
    "Trajectory",
    "coupled_msd",
    "coupled_msd_data",
    "get_case",
    "get_suite_case",
    "load_silverbox",
    "magnet_data",
    "magnet_gradient",
    "magnet_hamiltonian",
    "magnet_input",
    "magnet_oscillator",
    "magnet_training_data",
    "simulate",
]
