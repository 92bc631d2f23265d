"""The rollout figure: states named x1, x2, ... (or a known system's names and units), the truth drawn
where known, the band and the samples, the title's initial state."""

from __future__ import annotations

import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")

from phs_torch.plotting import plot_rollout, rollout_figure  # noqa: E402
from phs_torch.systems import get_case  # noqa: E402


def _result(S: int = 3) -> dict[str, np.ndarray]:
    t = np.linspace(0, 2, 21)
    mean = np.stack([np.sin(t), np.cos(t)], -1)
    samples = mean[:, None, :] + np.linspace(-0.1, 0.1, S)[None, :, None]
    return {"t": t, "mean": mean, "lower": mean - 0.1, "upper": mean + 0.1, "samples": samples,
            "x0": np.array([-3.0, 0.0]), "level": np.asarray(0.9)}


def test_default_names_truth_band_and_title(tmp_path):
    result = _result()
    truth = result["mean"] + 0.05
    fig = rollout_figure(result, truth=truth)
    axes = fig.axes
    assert [ax.get_ylabel() for ax in axes] == ["x1", "x2"]
    assert axes[0].get_title() == "rollout from x(0) = [-3, 0]" and axes[-1].get_xlabel() == "t"
    for j, ax in enumerate(axes):
        lines = {line.get_label(): line for line in ax.get_lines()}
        np.testing.assert_array_equal(lines["true system"].get_ydata(), truth[:, j])
        np.testing.assert_array_equal(lines["posterior-mean model"].get_ydata(), result["mean"][:, j])
        assert len(ax.get_lines()) == 3 + 2  # 3 samples, the mean, the truth
    assert "90 % band (3 samples)" in [t.get_text() for t in axes[0].get_legend().get_texts()]
    path = plot_rollout(result, tmp_path / "sub" / "r.png", truth=truth)
    assert path.stat().st_size > 1000


def test_known_system_labels_units_and_several_initial_states():
    case = get_case("magnet")
    result = _result(0)
    result = {k: (v[:, None] if k in ("mean", "lower", "upper") else v) for k, v in result.items()}
    result["samples"] = np.zeros((21, 0, 1, 2))
    result["x0"] = np.array([[-3.0, 0.0]])
    fig = rollout_figure(result, labels=case.state_labels(), time_label="t [s]")
    assert [ax.get_ylabel() for ax in fig.axes] == ["x1: position of the magnet", "x2: its momentum"]
    assert fig.axes[-1].get_xlabel() == "t [s]" and len(fig.axes[0].get_lines()) == 1
    with pytest.raises(ValueError, match="`labels` must name the 2 states"):
        rollout_figure(_result(), labels=["q"])
    with pytest.raises(ValueError, match="`truth` must have shape"):
        rollout_figure(_result(), truth=np.zeros((5, 2)))


def test_a_band_narrower_than_the_line_is_drawn_as_its_edges():
    """A band far thinner than the axis (width 1e-6 of a span of 2) would hide under the mean's line as an area: its
    two edges are drawn over the mean instead, the legend giving its width; a wide band stays an area."""
    result = _result()
    result["lower"], result["upper"] = result["mean"] - 5e-7, result["mean"] + 5e-7
    fig = rollout_figure(result)
    for j, ax in enumerate(fig.axes):
        assert not ax.collections  # no filled area
        edges = [line for line in ax.get_lines() if line.get_zorder() == 3]
        assert len(edges) == 2
        np.testing.assert_array_equal(edges[0].get_ydata(), result["lower"][:, j])
        np.testing.assert_array_equal(edges[1].get_ydata(), result["upper"][:, j])
    assert "90 % band (3 samples), at most 1e-06 wide" in [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    wide = rollout_figure(_result())
    assert all(len(ax.collections) == 1 for ax in wide.axes)
    assert not any(line.get_zorder() == 3 for ax in wide.axes for line in ax.get_lines())


def test_a_measured_trajectory_is_drawn_as_points_on_its_axes():
    result = _result()
    t = np.linspace(-1.0, 3.0, 41)  # beyond the plotted 0..2 on both sides: only the points inside are drawn
    positions = np.sin(t)[:, None] + 0.01
    fig = rollout_figure(result, measured=(t, positions))
    inside = (t >= 0) & (t <= 2)
    (points,) = [line for line in fig.axes[0].get_lines() if line.get_label() == "measured"]
    np.testing.assert_array_equal(points.get_xdata(), t[inside])
    np.testing.assert_array_equal(points.get_ydata(), positions[inside, 0])
    assert not [line for line in fig.axes[1].get_lines() if line.get_label() == "measured"]  # a position-only trajectory
    with pytest.raises(ValueError, match=r"`measured` must be \(t \(T',\), x \(T', c\)\) with 1 <= c <= n = 2"):
        rollout_figure(result, measured=(t, np.zeros((41, 3))))
