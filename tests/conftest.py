"""Shared test settings and fixtures: one CPU thread, and one trained magnet-oscillator model."""

from __future__ import annotations

import warnings

import pytest
import torch

torch.set_num_threads(1)  # the CPU is shared; also keeps reductions (and so the fits) bit-reproducible

D64 = torch.float64

#: the magnet-oscillator training set of the fixture: 201 points on [0, 40] s, noise std 0.1
MAGNET_POINTS, MAGNET_T_END, MAGNET_NOISE = 201, 40.0, 0.1


def _magnet_structure(r0: float = 0.5):
    """J = [[0, 1], [-1, 0]], R = diag(0, r) with r learned (initial r0), G = [0, 1]^T."""
    from phs_torch import DiagonalDissipation, PHSStructure, SkewSymmetricMatrix

    return PHSStructure(
        2, J=SkewSymmetricMatrix(2, [1.0]), R=DiagonalDissipation(2, [0.0, r0], [False, True]), G=[[0.0], [1.0]]
    )


@pytest.fixture(scope="session")
def magnet_fit():
    """``(model, trajectory)``: an exact GP-PHS fitted (time-GP derivatives, default settings) to a
    noisy magnet-oscillator trajectory; the model is in eval mode. Do not modify it."""
    from phs_torch import ExactPHSModel, fit_exact, prepare_data
    from phs_torch.systems import magnet_training_data

    traj = magnet_training_data(num_points=MAGNET_POINTS, noise_std=MAGNET_NOISE, t_end=MAGNET_T_END, seed=0)
    data = prepare_data(traj.t, traj.x, u=traj.u)
    model = ExactPHSModel.from_data(data, _magnet_structure())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit_exact(model)
    return model, traj


@pytest.fixture(scope="session")
def suite_case():
    """``suite_case(name)``: the generalisation-suite case ``name``, one instance per session, so that its clean
    training trajectories (tight-tolerance simulations, the slow part) are simulated once for all test files.
    Do not modify the case (fresh structures come from ``case.make_structure()``)."""
    from phs_torch.systems.suite import get_suite_case

    cache: dict = {}

    def get(name: str):
        if name not in cache:
            cache[name] = get_suite_case(name)
        return cache[name]

    return get
