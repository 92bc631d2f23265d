"""What ``rollout`` and ``simulate`` share: reading a checkpoint's facts, integrating the mean model and
the posterior samples, the true system where the data came from a known one, writing ``.npz`` + ``.png``.

:func:`inspect_checkpoint` reads n, m, the model class and the data's origin from the checkpoint's
hyperparameters (Lightning stores the datamodule's too) without building the model, so that every
option can be checked against the model before it is loaded. :func:`integrate` rolls out the
posterior-mean model (exactly ``module.rollout``) and, with samples, the sampled Hamiltonians
(``phs_torch.bands.sample_rollout``), with a progress bar over simulated time.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..bands import band_structure_posterior, sample_rollout, warn_extrapolated_band
from ..derivatives import SecondOrderUnits
from ..dynamics import InputSignal, as_input_signal
from ..errors import ConfigError
from ..lightning import (
    CHECKPOINT_KEY,
    ExactPHSLightningModule,
    PHSLightningModule,
    TimeBar,
    check_hyperparameter_names,
    checkpoint_class,
    read_checkpoint,
)
from ..models import ExactPHSModel
from ..plotting import plot_rollout
from ..structure import build_structure
from ..systems import MEASURED, KnownCase, get_case
from .outputs import write_atomically

__all__ = ["CheckpointInfo", "INPUT_RANGE_FACTOR", "Integrated", "check_input_range", "check_output_paths", "check_posterior",
           "describe_equation_error", "equation_error_draws", "inspect_checkpoint",
           "integrate", "sample_options", "true_trajectory", "write_outputs"]


@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint says about its model: ``n``, ``m``, whether it is exact, the known system
    its data were simulated from (None for a user's file) and, for a model trained in the standardised
    units of second-order data, those units (states, times and inputs are converted at the boundary:
    the user's x0, t, u and the outputs are in the data's units, state ``(q, q')``).
    ``input_range``: the training inputs' lowest and highest value per channel ``(m,)`` in the model's units
    (None when the file does not record them)."""

    path: str
    n: int
    m: int
    exact: bool
    case: KnownCase | None
    units: SecondOrderUnits | None = None
    input_range: tuple[Tensor, Tensor] | None = None  # the training inputs' (low, high) per channel, model units
    hamiltonian_kernel: str = "se"  # the GP prior's kernel of H (sample paths are drawn for the SE kernel only)
    training_data: dict[str, Any] | None = None  # the datamodule's path, source, source_options (a checkpoint's)

    def labels(self) -> list[str]:
        """The states' axis labels: the known system's names and units, ``q1.., q1'..`` for second-order
        data, else ``x1, x2, ...``."""
        if self.case is not None and self.case.state_names:
            return self.case.state_labels()
        if self.units is not None:
            k = self.units.k
            return [f"q{i + 1}" for i in range(k)] + [f"q{i + 1}'" for i in range(k)]
        return [f"x{i + 1}" for i in range(self.n)]

    def model_states(self, x: Tensor) -> Tensor:
        """States ``(..., n)`` in the data's units -> the model's (identity without units)."""
        if self.units is None:
            return x
        k = self.units.k
        return self.units.states(x[..., :k], x[..., k:])

    def data_states(self, x: Tensor) -> Tensor:
        """The model's states ``(..., n)`` -> the data's units (identity without units)."""
        if self.units is None:
            return x
        return torch.cat([self.units.positions(x), self.units.velocities(x)], -1)

    def model_time(self, t: Tensor) -> Tensor:
        return t if self.units is None else self.units.time(t)

    def model_inputs(self, u: Tensor) -> Tensor:
        """Input values ``(..., m)`` in the data's units -> the model's."""
        return u if self.units is None else self.units.inputs(u)

    def time_label(self) -> str:
        unit = self.case.time_unit if self.case is not None else None
        return f"t [{unit}]" if unit else "t"


def inspect_checkpoint(path: str) -> CheckpointInfo:
    """The :class:`CheckpointInfo` of the checkpoint at ``path`` (a CheckpointError if it is none)."""
    checkpoint = read_checkpoint(path)
    cls = checkpoint_class(checkpoint, path)
    check_hyperparameter_names(checkpoint, cls, path)
    hparams = checkpoint.get("hyper_parameters") or {}
    if "structure" not in hparams:
        raise ConfigError(f"ckpt_path: {path} is damaged: its hyperparameters hold no structure spec")
    structure = build_structure(hparams["structure"])
    data = checkpoint.get("datamodule_hyper_parameters") or {}
    case = None
    if data.get("path") is None and data.get("source") is not None and data["source"] not in MEASURED:
        candidate = get_case(data["source"], "data.source (of the checkpoint)")
        case = candidate if candidate.system().structure.m == structure.m and candidate.system().n == structure.n else None
    payload = checkpoint.get(CHECKPOINT_KEY) or {}
    units = None if payload.get("units") is None else SecondOrderUnits.from_dict(payload["units"])
    recorded = payload.get("input_range")
    input_range = None
    if isinstance(recorded, dict) and structure.m:
        input_range = (torch.as_tensor(recorded["low"], dtype=torch.float64),
                       torch.as_tensor(recorded["high"], dtype=torch.float64))
    training_data = {key: data.get(key) for key in ("path", "source", "source_options")} if data else None
    return CheckpointInfo(str(path), structure.n, structure.m, issubclass(cls, ExactPHSLightningModule), case, units,
                          input_range=input_range, training_data=training_data,
                          hamiltonian_kernel=str(hparams.get("hamiltonian_kernel", "se")))


#: how far (in half-widths of the training inputs' range, from its centre) an input may reach before it is flagged
INPUT_RANGE_FACTOR = 2.0


def check_input_range(info: CheckpointInfo, u: Tensor, what: str, factor: float = INPUT_RANGE_FACTOR) -> str | None:
    r"""Warn when the input ``u (T, m)`` (or ``(m,)``, in the data's units) leaves the training inputs' range by
    more than ``factor``: per channel c, with the range's centre :math:`\bar u_c` and half-width :math:`w_c`,
    :math:`\max_t |u_c(t) - \bar u_c| > factor \cdot w_c` (the ratio is the same in the data's and the model's
    units, which differ by an affine map per channel). There the model's response is the GP prior's
    extrapolation of H and of the input's effect. Returns the warning's text (None when inside or not known)."""
    if info.input_range is None:
        return None
    low, high = info.input_range
    values = info.model_inputs(u.reshape(-1, info.m).to(low))
    centre, half = (low + high) / 2, (high - low) / 2
    reach = (values - centre).abs().amax(0)  # (m,)
    outside = reach > factor * half + 1e-12 * (1 + centre.abs())
    if not bool(outside.any()):
        return None
    c = int(torch.nonzero(outside)[0])
    ratio = float(reach[c] / half[c]) if float(half[c]) > 0 else float("inf")
    data_low, data_high = low, high
    if info.units is not None:  # back to the data's units: u = u_0 + sigma_u * u_model
        scale, offset = (torch.as_tensor(v, dtype=low.dtype) for v in (info.units.input_scale, info.units.input_offset))
        data_low, data_high = offset + scale * low, offset + scale * high
    text = (f"{what}: input u{c + 1} reaches {float(u.reshape(-1, info.m)[:, c].abs().max()):.4g} in magnitude, "
            f"{ratio:.3g} x the half-width of the training inputs' range [{float(data_low[c]):.4g}, "
            f"{float(data_high[c]):.4g}] from its centre: there the response is the GP prior's extrapolation, not "
            "learned from data")
    warnings.warn(text, UserWarning, stacklevel=2)
    return text


def check_posterior(structure_posterior: str, info: CheckpointInfo, num_samples: int = 0) -> None:
    """``--structure_posterior laplace`` needs an exact model (its marginal likelihood's Hessian); ``--num_samples``
    a prior on H whose sample paths the library draws (the SE kernel's)."""
    if structure_posterior == "laplace" and not info.exact:
        raise ConfigError("structure_posterior: 'laplace' needs an exact model's checkpoint; use none")
    if num_samples and info.hamiltonian_kernel != "se":
        raise ConfigError(f"num_samples: {info.path} has a {info.hamiltonian_kernel} prior on H, for which the library "
                          "draws no sample paths; use --num_samples 0")


def sample_options(structure_posterior: str, num_features: int | None) -> dict[str, Any]:
    """The sampling options from the command's: ``structure_posterior`` (``"auto"``: for a model of the one recipe
    J/R from their Laplace approximation where the structure is constant, as ``sample_identified`` draws them;
    else the learned J/R) and ``num_features``."""
    options: dict[str, Any] = {"structure_posterior": None if structure_posterior == "none" else structure_posterior}
    if num_features is not None:
        options["num_features"] = num_features
    return options


def check_output_paths(out: str, png: str | None) -> tuple[Path, Path]:
    """``out`` must end in ``.npz`` and ``png`` in ``.png``; returns both paths (png default: out's)."""
    out_path = Path(out)
    if out_path.suffix != ".npz":
        raise ConfigError(f"out: must end in .npz; got {out}")
    png_path = Path(png) if png else out_path.with_suffix(".png")
    if png_path.suffix != ".png":
        raise ConfigError(f"png: must end in .png; got {png}")
    return out_path, png_path


@dataclass
class Integrated:
    """Rolled-out trajectories in the library's layout: ``mean``, ``sample_mean``, ``lower``, ``upper``
    ``(T, [B,] n)`` and ``samples (T, S, [B,] n)`` on ``t (T,)``; ``band`` says what the samples carry: the
    posterior's H samples, and the model's process noise when it has one."""

    t: Tensor
    mean: Tensor
    sample_mean: Tensor
    lower: Tensor
    upper: Tensor
    samples: Tensor
    band: str = "none (no samples)"  # what the sampled trajectories carry (:func:`integrate`)


def integrate(
    module: PHSLightningModule,
    x0: Tensor,
    t: Tensor,
    u: InputSignal,
    *,
    num_samples: int,
    seed: int,
    level: float,
    sample_options: dict[str, Any],
    solver: dict[str, Any],
    progress: bool = True,
    process_noise: bool = True,
) -> Integrated:
    """The posterior-mean trajectory (equal to ``module.rollout(x0, t, u, **solver)``) and, with
    ``num_samples`` > 0, the central ``level`` band of the sampled trajectories; all in the model's units
    (:meth:`CheckpointInfo.data_states` converts them; the affine per-state map keeps the band's quantiles).

    A model with a learned equation error (``model.regression_noise``, the process noise of the collapsed bound)
    draws it with every H sample when ``process_noise`` (:func:`equation_error_draws`, the forcing of
    :func:`~phs_torch.bands.sample_rollout`): what the model misses per step is then in the band as well as its
    uncertainty about H (docs/silverbox.md). ``solver``: :func:`~phs_torch.cli.checks.check_solver`'s (its
    ``steps_per_sample`` becomes the fixed step, the shortest interval of ``t`` over it)."""
    model = module.model
    if model is None:
        raise ConfigError("ckpt_path: the checkpoint holds no trained model")
    model.eval()
    ref = next(model.parameters())
    x0, t = x0.to(ref), t.to(ref)
    solver = dict(solver)
    steps = solver.pop("steps_per_sample", 1)
    if steps > 1:  # a fixed-step solver: that many steps in the shortest interval of the output grid
        solver["options"] = {**solver.get("options", {}), "step_size": float(torch.diff(t).min()) / steps}
    t0, t1 = float(t[0]), float(t[-1])
    tf = getattr(model, "transform", None)  # a model in standardised units integrates in its own time
    scale = 1.0 if tf is None else float(tf.T)
    bar = TimeBar(t0 / scale, t1 / scale, "mean model", enabled=progress)
    try:
        mean = model.rollout(x0, t, u, field_hook=bar.field, **solver)
    finally:
        bar.close()
    if num_samples == 0:
        return Integrated(t, mean, mean, mean, mean, mean.new_zeros(mean.shape[0], 0, *mean.shape[1:]))
    options = dict(sample_options)
    choice = options.pop("structure_posterior", None)
    if choice == "auto" and getattr(module, "recipe", None) != "robust":
        choice = None  # the paper recipe's bands keep the learned J/R
    try:
        stored = module.structure_posterior  # (computed with the fit: a variational model's needs its bound)
        posterior = band_structure_posterior(model, choice, compute=None if stored is None else lambda: stored)
        paths = module.sample_hamiltonians(num_samples, seed=seed, structure_posterior=posterior, **options)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"num_samples: sampled rollouts are not available for this model ({err}); use --num_samples 0") from None
    signal = as_input_signal(u, model.structure.m)
    if progress and signal is None:  # the bar reads the time from the input signal: none here
        print(f"[phs_torch] integrating {num_samples} sampled systems over t = {t0:g}..{t1:g} ...", flush=True)
    noise = getattr(module, "regression_noise", None)
    forcing, band = None, "H samples" + ("" if noise is None else " (process noise off)")
    if noise is not None and process_noise:
        forcing = equation_error_draws(module, t.shape[0], num_samples, seed).to(ref)
        band = f"H samples + process noise ({describe_equation_error(noise)})"
    bar = TimeBar(t0, t1, f"{num_samples} samples", enabled=progress and signal is not None)
    try:
        bands = sample_rollout(paths, x0, t, None if signal is None else bar.signal(signal), levels=(level,), energy=None,
                               process_noise=forcing, **solver)
    finally:
        bar.close()
    lower, upper = bands.band(level)
    samples, sample_mean = bands.trajectories, bands.mean
    if isinstance(model, ExactPHSModel):  # (the variational model's reference states are its inducing points)
        warn_extrapolated_band(model, samples, t)
    if x0.dim() == 1:  # one initial state: drop the B axis
        samples, sample_mean, lower, upper = samples[:, :, 0], sample_mean[:, 0], lower[:, 0], upper[:, 0]
    return Integrated(t, mean, sample_mean, lower, upper, samples, band)


def equation_error_draws(module: PHSLightningModule, steps: int, num_samples: int, seed: int) -> Tensor:
    r"""``(steps, S, n)`` draws of the module's learned equation error (:meth:`phs_torch.noise.RegressionNoise.sample`,
    one per output sample, seeded by ``seed + 1``), the process noise of :func:`~phs_torch.bands.sample_rollout`. For
    second-order data (the module's units) the position rows are zero: :math:`\dot q = q'` holds exactly, so only
    the acceleration rows' equation error drives the system. The draws are per output step, as the equation error
    was learned per training sample: outputs on the training data's sampling step keep its correlation."""
    forcing = module.regression_noise.sample(steps, num_samples, torch.Generator().manual_seed(seed + 1))
    units = getattr(module, "units", None)
    if units is not None:
        forcing[..., : SecondOrderUnits.from_dict(units).k] = 0.0
    return forcing


def describe_equation_error(noise: Any) -> str:
    """``"the learned equation error, AR(2) on state 2"``-like words for a :class:`~phs_torch.noise.RegressionNoise`."""
    rows = [i + 1 for i, learned in enumerate(noise.learned) if learned]
    text = f"the learned equation error of state(s) {rows}"
    if noise.ar_rows:
        text += f", AR({noise.ar_order}) on state(s) {[i + 1 for i in noise.ar_rows]}"
    return text


def true_trajectory(info: CheckpointInfo, x0: Tensor, t: Tensor, u: InputSignal) -> Tensor | None:
    """The known system's trajectory ``(T, [B,] n)`` from ``x0`` under ``u``, when the checkpoint's data
    were simulated from one (None otherwise)."""
    if info.case is None:
        return None
    return info.case.system().simulate(x0.cpu(), t.cpu(), u)


def write_outputs(
    arrays: dict[str, Any],
    plotted: dict[str, np.ndarray],
    out: Path,
    png: Path,
    *,
    plot: bool,
    info: CheckpointInfo,
    truth: np.ndarray | None,
    what: str,
    title: str | None = None,
    measured: tuple[np.ndarray, np.ndarray] | None = None,
) -> Path:
    """Write ``arrays`` to ``out`` (``.npz``) and, with ``plot``, the PNG of ``plotted`` (the arrays of
    :func:`phs_torch.plotting.plot_rollout`: samples ``(T, S, [B,] n)``) with the truth when known (and the
    ``measured`` trajectory ``(t, x)`` when given), to
    ``png``; print both paths. Returns ``out``. Each file is written under a temporary name and renamed into
    place (:func:`~phs_torch.cli.outputs.write_atomically`)."""
    write_atomically(out, lambda tmp: np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()}))
    shapes = ", ".join(f"{k} {tuple(np.shape(arrays[k]))}" for k in ("t", "mean", "samples"))
    print(f"[phs_torch] {what} written to {out}: {shapes}", flush=True)
    if int(np.asarray(arrays.get("num_samples", 0))) > 0 and "band" in arrays:
        print(f"[phs_torch] band: {arrays['band']}", flush=True)
    flagged = str(arrays.get("input_warning", ""))
    if flagged:  # (warned when it was found; said again here, where the user reads the result)
        print(f"[phs_torch] warning: {flagged}", flush=True)
    if plot:
        try:
            import matplotlib  # optional dependency (extra `plot`)

            matplotlib.use("Agg")
        except ImportError:
            warnings.warn("matplotlib is not installed: no PNG written (pip install 'phs-torch[plot]')", stacklevel=2)
            return out
        written = write_atomically(png, lambda tmp: plot_rollout(plotted, tmp, labels=info.labels(), truth=truth,
                                                                time_label=info.time_label(), title=title,
                                                                measured=measured))
        note = f" (with the true {info.case.name} system)" if truth is not None and info.case is not None else ""
        print(f"[phs_torch] plot written to {written}{note}", flush=True)
    return out
