"""Plots of trajectory bands, the posterior Hamiltonian and calibration curves (matplotlib, optional).

matplotlib is imported only when a function here is called (``pip install phs-torch[plot]``). Every
function draws into given axes or a new figure and returns the figure, so it works headless (Agg).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .bands import TrajectoryBands
from .models import ExactPHSModel
from .validation import as_tensor

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["plot_calibration", "plot_hamiltonian", "plot_rollout", "plot_trajectory_bands", "rollout_figure"]


def _pyplot() -> Any:
    try:
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("plotting needs matplotlib: pip install 'phs-torch[plot]'") from err
    return plt


def _numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _axes(axes: Any, count: int, figsize: tuple[float, float]) -> tuple[Any, list[Any]]:
    plt = _pyplot()
    if axes is None:
        fig, ax = plt.subplots(1, count, figsize=figsize, squeeze=False)
        return fig, list(ax[0])
    axes = list(np.atleast_1d(axes).ravel())
    if len(axes) != count:
        raise ValueError(f"`axes` must hold {count} axes; got {len(axes)}")
    return axes[0].figure, axes


def plot_trajectory_bands(
    bands: TrajectoryBands,
    truth: Any = None,
    *,
    batch_index: int = 0,
    levels: Sequence[float] | None = None,
    num_paths: int = 0,
    labels: Sequence[str] | None = None,
    axes: Any = None,
    color: str = "C0",
) -> "Figure":
    """Quantile bands, sample mean (and optionally sample paths and the truth) per state component.

    Args:
        bands: a :class:`~phs_torch.bands.TrajectoryBands`.
        truth: reference trajectory ``(T, n)`` or ``(T, B, n)`` on ``bands.t``.
        batch_index: which initial state b to draw.
        levels: the bands to shade (default all computed levels; wider bands lighter).
        num_paths: draw this many sample trajectories as thin lines.
        labels: component names (default ``x1, x2, ...``).
        axes: n axes to draw into (default a new 1 x n figure).
    """
    n = bands.mean.shape[-1]
    B = bands.mean.shape[-2]
    if not 0 <= batch_index < B:
        raise ValueError(f"`batch_index` must be in [0, {B}); got {batch_index}")
    levels = sorted(bands.levels if levels is None else levels, reverse=True)
    labels = list(labels) if labels is not None else [f"x{i + 1}" for i in range(n)]
    if len(labels) != n:
        raise ValueError(f"`labels` must name the {n} components; got {len(labels)}")
    fig, axs = _axes(axes, n, (5.0 * n, 3.2))
    t = _numpy(bands.t)
    if truth is not None:
        truth = _numpy(as_tensor(truth, "truth"))
        truth = truth if truth.ndim == 3 else truth[:, None, :]
        if truth.shape[0] != t.shape[0]:
            raise ValueError(f"`truth` must have {t.shape[0]} times (those of the bands); got shape {truth.shape}")
    for i, ax in enumerate(axs):
        for j, level in enumerate(levels):
            lo, hi = bands.band(level)
            alpha = 0.15 + 0.45 * j / max(1, len(levels) - 1)
            ax.fill_between(t, _numpy(lo[:, batch_index, i]), _numpy(hi[:, batch_index, i]), color=color, alpha=alpha,
                            lw=0, label=f"{100 * level:g} % band")
        for s in range(min(num_paths, bands.num_samples)):
            ax.plot(t, _numpy(bands.trajectories[:, s, batch_index, i]), color=color, lw=0.4, alpha=0.5)
        ax.plot(t, _numpy(bands.mean[:, batch_index, i]), color=color, lw=1.2, label="sample mean")
        if truth is not None:
            ax.plot(t, truth[:, batch_index, i], "k--", lw=1.0, label="truth")
        ax.set_xlabel("t")
        ax.set_ylabel(labels[i])
    axs[0].legend(loc="best", fontsize="small")
    fig.tight_layout()
    return fig


def plot_hamiltonian(
    model: ExactPHSModel,
    *,
    bounds: Sequence[Sequence[float]] = ((-4.0, 4.0), (-4.0, 4.0)),
    dims: Sequence[int] = (0, 1),
    fixed: Any = None,
    resolution: int = 81,
    shift: bool = True,
    axes: Any = None,
) -> "Figure":
    """Posterior mean and standard deviation of H over a 2-D slice of the state space.

    Args:
        model: a fitted :class:`~phs_torch.models.ExactPHSModel`.
        bounds: ``((lo, hi), (lo, hi))`` of the two plotted components.
        dims: the two state components on the axes.
        fixed: values ``(n,)`` of the other components (default zeros).
        resolution: grid points per axis.
        shift: shift the mean so that its minimum on the slice is 0 (H is known up to a constant).
        axes: two axes to draw into (default a new 1 x 2 figure).
    """
    n = model.n
    d0, d1 = (int(d) for d in dims)
    if len(dims) != 2 or d0 == d1 or not (0 <= d0 < n and 0 <= d1 < n):
        raise ValueError(f"`dims` must be two different components in [0, {n}); got {tuple(dims)}")
    if len(bounds) != 2 or any(len(b) != 2 or not b[0] < b[1] for b in bounds):
        raise ValueError(f"`bounds` must be ((lo, hi), (lo, hi)) with lo < hi; got {bounds!r}")
    if resolution < 2:
        raise ValueError(f"`resolution` must be >= 2; got {resolution}")
    ref = model.train_x
    base = torch.zeros(n, dtype=ref.dtype, device=ref.device) if fixed is None else as_tensor(fixed, "fixed", dtype=ref.dtype, device=ref.device)
    if base.shape != (n,):
        raise ValueError(f"`fixed` must have shape ({n},); got {tuple(base.shape)}")
    g0 = torch.linspace(*bounds[0], resolution, dtype=ref.dtype, device=ref.device)
    g1 = torch.linspace(*bounds[1], resolution, dtype=ref.dtype, device=ref.device)
    G0, G1 = torch.meshgrid(g0, g1, indexing="xy")
    x = base.expand(G0.numel(), n).clone()
    x[:, d0], x[:, d1] = G0.reshape(-1), G1.reshape(-1)
    model.eval()
    with torch.no_grad():
        mean, var = model.predict_hamiltonian(x, return_var=True)
    mean = mean - mean.min() if shift else mean
    fig, axs = _axes(axes, 2, (10.0, 4.0))
    for ax, values, title in ((axs[0], mean, "posterior mean of H"), (axs[1], var.sqrt(), "posterior std of H")):
        cs = ax.contourf(_numpy(G0), _numpy(G1), _numpy(values.reshape(G0.shape)), levels=30)
        fig.colorbar(cs, ax=ax)
        ax.set_title(title)
        ax.set_xlabel(f"x{d0 + 1}")
        ax.set_ylabel(f"x{d1 + 1}")
    axs[1].scatter(_numpy(ref[:, d0]), _numpy(ref[:, d1]), s=2, c="w", alpha=0.6)
    fig.tight_layout()
    return fig


def plot_calibration(
    nominal: Sequence[float],
    observed: Mapping[str, Sequence[float]],
    *,
    ax: Any = None,
    title: str | None = None,
) -> "Figure":
    """Calibration curve: observed coverage against nominal coverage, one line per label.

    Args:
        nominal: nominal band levels ``(L,)``.
        observed: label -> observed coverages ``(L,)``.
    """
    nominal = np.asarray(nominal, dtype=float)
    fig, (axis,) = _axes(ax, 1, (4.5, 4.5))
    axis.plot([0, 1], [0, 1], "k:", lw=1, label="ideal")
    for label, cov in observed.items():
        cov = np.asarray(cov, dtype=float)
        if cov.shape != nominal.shape:
            raise ValueError(f"coverages of {label!r} must have shape {nominal.shape}; got {cov.shape}")
        axis.plot(nominal, cov, "o-", ms=3, label=label)
    axis.set_xlim(0, 1)
    axis.set_ylim(0, 1)
    axis.set_xlabel("nominal coverage")
    axis.set_ylabel("observed coverage")
    if title:
        axis.set_title(title)
    axis.legend(loc="upper left", fontsize="small")
    fig.tight_layout()
    return fig


#: a band narrower than this fraction of its axis' span is drawn as two edge lines (an area that thin hides
#: under the mean's line)
THIN_BAND = 0.01


def rollout_figure(
    result: Mapping[str, np.ndarray],
    max_lines: int = 20,
    *,
    labels: Sequence[str] | None = None,
    truth: Any = None,
    time_label: str = "t",
    title: str | None = None,
    measured: tuple[Any, Any] | None = None,
) -> "Figure":
    """One axis per state component over time: the posterior-mean model, the band and up to
    ``max_lines`` sampled trajectories, the truth where it is known and a measured trajectory when given.

    A band narrower than :data:`THIN_BAND` of an axis' span (hidden under the mean's line) is drawn as its two
    edges, thin lines above the mean, and its legend entry gives its largest width.

    Args:
        result: the arrays of a rollout file: ``t (T,)``, ``mean``, ``lower``, ``upper`` ``(T, [B,] n)``,
            ``samples (T, S, [B,] n)``, ``level``, ``x0`` (with several initial states the first is drawn).
        labels: the states' axis labels (default ``x1, x2, ...``, as in the README).
        truth: the true trajectory ``(T, [B,] n)`` on ``t``, drawn dashed (e.g. a known system's).
        time_label: the time axis label (e.g. ``"t [s]"``).
        title: the figure title (default: the initial state, ``rollout from x(0) = [...]``).
        measured: ``(t (T',), x (T', c))``, a measured trajectory drawn as points on the first c state axes
            (c <= n: e.g. the positions of second-order data), where it lies in the plotted time span.
    """
    plt = _pyplot()
    t, mean, lower, upper, samples = (np.asarray(result[k]) for k in ("t", "mean", "lower", "upper", "samples"))
    x0 = np.asarray(result["x0"])
    true = None if truth is None else _numpy(truth)
    if mean.ndim == 3:  # several initial states: plot the first
        mean, lower, upper, samples, x0 = mean[:, 0], lower[:, 0], upper[:, 0], samples[:, :, 0], x0[0]
        true = None if true is None or true.ndim == 2 else true[:, 0]
    n = mean.shape[-1]
    labels = list(labels) if labels is not None else [f"x{i + 1}" for i in range(n)]
    if len(labels) != n:
        raise ValueError(f"`labels` must name the {n} states; got {len(labels)}")
    if true is not None and true.shape != mean.shape:
        raise ValueError(f"`truth` must have shape {mean.shape} (T, n) like the rollout; got {true.shape}")
    points = None
    if measured is not None:
        mt, mx = (np.asarray(v, dtype=np.float64) for v in measured)
        mx = mx[:, None] if mx.ndim == 1 else mx
        if mt.ndim != 1 or mx.ndim != 2 or mx.shape[0] != mt.shape[0] or not 1 <= mx.shape[1] <= n:
            raise ValueError(f"`measured` must be (t (T',), x (T', c)) with 1 <= c <= n = {n}; got shapes {mt.shape}, {mx.shape}")
        inside = (mt >= t[0]) & (mt <= t[-1])
        points = (mt[inside], mx[inside])
    S = samples.shape[1]
    level = float(result["level"])
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.2 * n + 0.6), sharex=True, squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        for s in range(min(S, max_lines)):
            ax.plot(t, samples[:, s, j], color="C0", lw=0.4, alpha=0.35)
        if points is not None and j < points[1].shape[1]:
            ax.plot(points[0], points[1][:, j], ".", color="k", ms=2.5, label="measured")
        band = f"{100 * level:g} % band ({S} samples)"
        width = float(np.max(upper[:, j] - lower[:, j])) if S else 0.0
        span = float(np.ptp(np.concatenate([mean[:, j], upper[:, j], lower[:, j]])))
        thin = S > 0 and width < THIN_BAND * max(span, float(np.abs(mean[:, j]).max()), np.finfo(float).tiny)
        if S and not thin:
            ax.fill_between(t, lower[:, j], upper[:, j], color="C0", alpha=0.25, lw=0, label=band)
        ax.plot(t, mean[:, j], color="C1", lw=1.3, label="posterior-mean model")
        if thin:  # hidden under the mean's line as an area: its edges, drawn over it
            ax.plot(t, lower[:, j], color="C0", lw=0.6, zorder=3, label=f"{band}, at most {width:.2g} wide")
            ax.plot(t, upper[:, j], color="C0", lw=0.6, zorder=3)
        if true is not None:
            ax.plot(t, true[:, j], "k--", lw=1.0, label="true system")
        ax.set_ylabel(labels[j])
    axes[0, 0].legend(loc="upper right", fontsize=8)
    start = ", ".join(f"{v:g}" for v in x0.reshape(-1).tolist())
    axes[0, 0].set_title(title or f"rollout from x(0) = [{start}]")
    axes[-1, 0].set_xlabel(time_label)
    fig.tight_layout()
    return fig


def plot_rollout(result: Mapping[str, np.ndarray], path: str | Path, max_lines: int = 20, **kwargs: Any) -> Path:
    """Write :func:`rollout_figure` (``kwargs``: its ``labels``, ``truth``, ``time_label``, ``title``, ``measured``)
    as a PNG to ``path`` (folders are created); returns the path."""
    fig = rollout_figure(result, max_lines, **kwargs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path
