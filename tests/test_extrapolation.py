"""The extrapolation flag of the one recipe's bands: a band whose median leaves the region of the training states
is flagged in any direction, above the training energies or below and beside them; a band inside is not."""

from __future__ import annotations

import warnings

import pytest
import torch
from torchdiffeq import odeint

from phs_torch import DiagonalDissipation, PHSStructure, identify, sample_identified
from phs_torch.bands import DEFAULT_WARN_DISTANCE, warn_extrapolated_band

D64 = torch.float64


@pytest.fixture(scope="module")
def oscillator():
    """A lightly damped oscillator (H = |x|^2 / 2, r = 0.02) from (2, 0) over 10 s: its states fill the ring of
    radii 1.81..2, so (0.2, 0) lies below every training energy, in the ring's hole (1.2 training stds away)."""
    def field(t, x):
        return torch.stack([x[..., 1], -x[..., 0] - 0.02 * x[..., 1]], -1)

    t = torch.linspace(0, 10, 101, dtype=D64)
    x = odeint(field, torch.tensor([2.0, 0.0], dtype=D64), t, rtol=1e-10, atol=1e-12)
    noisy = x + 0.02 * x.std(0) * torch.randn(x.shape, generator=torch.Generator().manual_seed(0), dtype=D64)
    structure = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, learnable=[False, True]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(t, noisy, structure)
    return ident, x


def _bands(ident, x0, flags=True):
    t = torch.linspace(0, 3, 31, dtype=D64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        samples = sample_identified(ident, torch.as_tensor(x0, dtype=D64), t, num_samples=16, num_features=512,
                                    **({} if flags else {"warn_energy": None, "warn_distance": None}))
    return samples, t, [str(w.message) for w in caught if "sampled trajectories" in str(w.message)]


def test_a_band_below_and_beside_the_training_states_is_flagged(oscillator):
    ident, _ = oscillator
    samples, t, messages = _bands(ident, [0.2, 0.0])
    median = samples.nanmedian(1).values
    assert float(ident.model.relative_energy(median).max()) < 0  # below every training energy: no energy warning
    assert float(ident.model.training_distance(median).max()) > DEFAULT_WARN_DISTANCE
    assert len(messages) == 1 and "away from every training state" in messages[0]


def test_a_band_inside_the_training_states_is_not_flagged(oscillator):
    ident, x = oscillator
    _, _, messages = _bands(ident, x[30])  # a state of the training trajectory
    assert messages == []


def test_a_band_above_the_training_energies_is_flagged_by_both(oscillator):
    ident, _ = oscillator
    _, _, messages = _bands(ident, [4.0, 0.0])
    assert any("energies above the training data" in m for m in messages)
    assert any("away from every training state" in m for m in messages)


def test_the_distance_is_in_training_stds_and_the_checks_can_be_switched_off(oscillator):
    ident, x = oscillator
    model = ident.model
    X = ident.estimate.x_smooth
    # independent: the nearest smoothed training state, in the smoothed states' stds
    probe = torch.tensor([[0.2, 0.0], [5.0, 5.0]], dtype=D64)
    expected = (((probe[:, None] - X[None]) / X.std(0)).pow(2).sum(-1).sqrt()).amin(-1)
    torch.testing.assert_close(model.training_distance(probe), expected, rtol=1e-10, atol=1e-12)
    assert model.training_distance(probe.reshape(1, 2, 2)).shape == (1, 2)
    samples, t, messages = _bands(ident, [0.2, 0.0], flags=False)
    assert messages == []
    peaks = warn_extrapolated_band(model, samples, t, energy=None, distance=1e9)
    assert set(peaks) == {"distance"} and peaks["distance"] > DEFAULT_WARN_DISTANCE
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        model.training_distance(torch.zeros(3))
