r"""Silverbox: is the equation-error fit the cause of the free-run error? The effects separated.

All on the case study's model (``experiments/silverbox.py``: windowed time-GP, M = 64, kinetic prior mean,
collapsed bound) fitted to the first ``--rows`` training rows; every figure is the validation realisation's
free-run RMSE (realisation 10 after its first 400 samples, simulated from rest) unless a table says otherwise.

1. Equation error only, with the AR(2) equation error and with white (per-row) equation error.
2. + the simulation-error refinement (:func:`phs_torch.training.refine_simulation`) with windows of L = 4, 16,
   64, 256 samples (the same number of window samples per Adam step, ``--samples`` = L x windows per step).
3. Where the error comes from:

   a. windows of L samples of the training record simulated from the time-GP's smoothed states and from
      least-squares start states (each window's start fitted to its own measured output, Gauss-Newton on
      the 2 start components): with the start states' error removed, does the error grow with L?
   b. is the free-run residual predictable? Linear-in-parameters corrections (causal FIR filters of K lags of
      u, of the simulated y, and of nonlinear terms y^2, y^3, u y, y'^3, y^2 y') fitted by ridge least squares to
      the free-run residual of the TRAINING rows and applied to the validation realisation's: what a missing
      input-dependent term, a wrong nonlinearity or a state-dependent gain could explain; and one Gauss-Newton
      step of the free-run error in the model's own directions (d, g, the scale of H - p^2/2);
   c. the residual's power by frequency band and its RMSE by the measured |y - median| quartile (held-out
      amplitude ranges of the validation realisation).

Run:  python experiments/silverbox_refine.py     (10,000 training rows, 1 thread, ~21 min of CPU)
      python experiments/silverbox_refine.py --diagnostics_only     (3b and 3c only)
      python experiments/silverbox_refine.py --rows 2500 --steps 2 --lengths 16     (a smoke test)
"""

from __future__ import annotations

import argparse
import copy
import time
import warnings

import numpy as np
import torch
from torch import Tensor

import silverbox as case
from phs_torch import VariationalPHSModel, fit_collapsed
from phs_torch.data import PHSData
from phs_torch.dynamics import RecordedInput
from phs_torch.models import KineticEnergy, linear_start
from phs_torch.noise import RegressionNoise
from phs_torch.systems.silverbox import load_silverbox
from phs_torch.training.refine import ShootingWindows, refine_simulation, shooting_windows, simulate_windows, window_rmse

TRANSIENT = 400  # samples left out of every free-run score (the initial state decays in ~300)


def fit(data: PHSData, ar: bool) -> tuple[VariationalPHSModel, RegressionNoise, float]:
    """The case study's fit with the AR(2) equation error (``ar``) or a white learned variance per row."""
    if ar:
        model, noise, info = case.fit_gpphs(data)
        return model, noise, info["train_seconds"]
    structure = case.silverbox_structure()
    residuals = linear_start(structure, data)
    noise = RegressionNoise(2)
    noise.initialize_from_residuals(residuals)
    model = VariationalPHSModel.from_data(data, structure, case.NUM_INDUCING, hamiltonian_mean=KineticEnergy(2, [1]),
                                          learn_inducing_locations=False)
    start = time.perf_counter()
    fit_collapsed(model, data, regression_noise=noise, max_iter=200)
    return model, noise, time.perf_counter() - start


def free_run(model: VariationalPHSModel, units, t: Tensor, u: Tensor, weight_scale: float = 1.0) -> Tensor:
    """The posterior-mean model's output ``(T,)`` (V) simulated from rest with the recorded input ``u (T,)``
    (:func:`free_run_states`)."""
    return units.positions(free_run_states(model, units.time(t - t[0]), units.inputs(u[:, None]), weight_scale))[:, 0]


def free_run_states(model: VariationalPHSModel, tau: Tensor, w: Tensor, weight_scale: float = 1.0) -> Tensor:
    """The posterior-mean model's states ``(T, 2)`` in its units at the times ``tau (T,)`` from its equilibrium under
    the input ``w (T, m)`` at the first: one window of the whole record (the refinement's fast posterior-mean field,
    RK4 with ``SUBSTEPS`` steps a sample); ``weight_scale`` scales the GP part of the field (H - p^2/2)."""
    model.eval()
    x0 = case.equilibrium(model, w[0])
    record = ShootingWindows(tau[:1] * 0, x0[None], torch.zeros(1, tau.shape[0], 1, dtype=tau.dtype), [0], tau,
                             RecordedInput(tau, w))
    with torch.no_grad():
        return simulate_windows(model, record, torch.zeros(1, dtype=torch.long), model._pseudo_weights() * weight_scale,
                                substeps=case.SUBSTEPS)[:, 0]


def rms_mv(r: np.ndarray | Tensor) -> float:
    return float(np.sqrt(np.mean(np.asarray(r) ** 2)) * 1e3)


# ---------------------------------------------------------------------------------------------- 3b
def lagged(columns: list[np.ndarray], lags: int) -> np.ndarray:
    """``(T, len(columns) lags)``: each column delayed by 0 .. lags - 1 samples (zeros before the start)."""
    T = columns[0].size
    out = np.zeros((T, len(columns) * lags))
    for c, col in enumerate(columns):
        for k in range(lags):
            out[k:, c * lags + k] = col[: T - k]
    return out


TERMS = {"u": lambda u, y, v: u, "y": lambda u, y, v: y, "y^2": lambda u, y, v: y**2, "y^3": lambda u, y, v: y**3,
         "u y": lambda u, y, v: u * y, "y'^3": lambda u, y, v: v**3, "y^2 y'": lambda u, y, v: y**2 * v}
CORRECTIONS = [("u",), ("u", "y"), ("u", "y", "y^2"), ("u", "y", "y^3"), ("u", "y", "u y"), ("u", "y", "y'^3"),
               ("u", "y", "y^2 y'"), ("u", "y", "y^2", "y^3", "u y"), tuple(TERMS)]


def features(terms: tuple[str, ...], u: np.ndarray, y: np.ndarray, lags: int) -> np.ndarray:
    """The regressors of a correction: causal FIR filters of ``lags`` lags of each of ``terms`` (of the input u,
    the simulated output y and its velocity y' by central differences, in units of the training record's std)."""
    v = np.gradient(y)
    return lagged([TERMS[name](u, y, v) for name in terms], lags)


def correction_rmse(train: tuple[np.ndarray, np.ndarray, np.ndarray], val: tuple[np.ndarray, np.ndarray, np.ndarray],
                    kind: tuple[str, ...], lags: int, ridge: float = 1e-6) -> float:
    """The validation residual's RMS (mV) after the correction fitted to the training residual; each tuple is
    (input, simulated y, residual) standardised by the training record's input and output."""
    A = features(kind, train[0], train[1], lags)[TRANSIENT:]
    b = train[2][TRANSIENT:]
    scale = np.sqrt((A**2).mean(0)) + 1e-12
    A = A / scale
    coef = np.linalg.solve(A.T @ A + ridge * A.shape[0] * np.eye(A.shape[1]), A.T @ b)
    Av = features(kind, val[0], val[1], lags) / scale
    return rms_mv((val[2] - Av @ coef)[TRANSIENT:])


def tangent_correction_rmse(model: VariationalPHSModel, units, records: list[tuple[Tensor, Tensor, Tensor]],
                            base: list[Tensor], h: float = 1e-4) -> float:
    """The validation residual's RMS (mV) after one Gauss-Newton step of the free-run simulation error over the
    training rows in the model's own (d, g, scale of H - p^2/2) directions and an output offset: the
    sensitivities by forward differences of the two records' free runs (``records``: (t, u, y) of the training
    rows and of the validation realisation; ``base``: their unperturbed free runs), fitted on the training rows."""
    columns: list[list[np.ndarray]] = [[], []]
    params = [p for p in model.structure.parameters() if p.requires_grad]
    for param in params:
        for i in range(param.numel()):
            with torch.no_grad():
                param.view(-1)[i] += h
            for k, (t, u, _) in enumerate(records):
                columns[k].append(((free_run(model, units, t, u) - base[k]) / h).numpy())
            with torch.no_grad():
                param.view(-1)[i] -= h
    for k, (t, u, _) in enumerate(records):
        columns[k].append(((free_run(model, units, t, u, 1.0 + h) - base[k]) / h).numpy())
        columns[k].append(np.ones(t.shape[0]))
    A, Av = np.stack(columns[0], -1), np.stack(columns[1], -1)
    b = (records[0][2] - base[0]).numpy()
    coef = np.linalg.lstsq(A[TRANSIENT:], b[TRANSIENT:], rcond=None)[0]
    return rms_mv(((records[1][2] - base[1]).numpy() - Av @ coef)[TRANSIENT:])


# ---------------------------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rows", type=int, default=10000, help="training rows (the first ones)")
    parser.add_argument("--lengths", type=int, nargs="+", default=[4, 16, 64, 256], help="refinement window lengths")
    parser.add_argument("--samples", type=int, default=4096, help="window samples per Adam step (L x windows)")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--lr", type=float, default=1e-2)
    parser.add_argument("--lags", type=int, default=64, help="FIR lags of the residual corrections (3b)")
    parser.add_argument("--diagnostics_only", action="store_true", help="3b and 3c only (no windows, no refinement)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    sb = load_silverbox()
    data = case.train_data(sb, args.rows)
    units = data.units
    scale_mv = units.position_scale * 1e3
    val = sb.validation
    t_val, u_val, y_val = (torch.as_tensor(a[val]) for a in (sb.t, sb.u, sb.y))
    t_tr, u_tr, y_tr = (torch.as_tensor(a[: args.rows]) for a in (sb.t, sb.u, sb.y))

    def score(model) -> float:
        return rms_mv((y_val - free_run(model, units, t_val, u_val))[TRANSIENT:])

    model, noise, seconds = fit(data, ar=True)
    equation_only = score(model)
    print(f"AR(2) equation error, equation error only: validation {equation_only:.3f} mV (fit {seconds:.0f} s)", flush=True)

    # 3a: does the error grow with the window, once the start states' error is removed?
    print("\n| window length L [samples] | windows | from smoothed states [mV] | from least-squares starts [mV] |\n"
          "|---|---|---|---|", flush=True)
    for L in () if args.diagnostics_only else (16, 64, 256, 1024):
        windows = shooting_windows(data, L, stride=max(L, 128))
        smoothed = window_rmse(model, windows, substeps=case.SUBSTEPS)
        fitted = window_rmse(model, windows, substeps=case.SUBSTEPS, start_states="fitted")
        print(f"| {L} | {windows.num_windows} | {smoothed * scale_mv:.3f} | {fitted * scale_mv:.3f} |", flush=True)

    # 3b: is the free-run residual predictable from the input?
    sim_tr, sim_val = free_run(model, units, t_tr, u_tr), free_run(model, units, t_val, u_val)
    u0, us = float(u_tr.mean()), float(u_tr.std())
    y0, ys = float(y_tr.mean()), float(y_tr.std())
    train = ((u_tr.numpy() - u0) / us, (sim_tr.numpy() - y0) / ys, (y_tr - sim_tr).numpy())
    valid = ((u_val.numpy() - u0) / us, (sim_val.numpy() - y0) / ys, (y_val - sim_val).numpy())
    print(f"\nfree-run RMSE: training rows {rms_mv(train[2][TRANSIENT:]):.3f} mV, validation {rms_mv(valid[2][TRANSIENT:]):.3f} mV")
    print("| correction of the free-run residual (fitted on the training rows) | validation RMSE [mV] |\n|---|---|")
    print(f"| none | {rms_mv(valid[2][TRANSIENT:]):.3f} |")
    for terms in CORRECTIONS:
        print(f"| FIR of {', '.join(terms)} ({args.lags} lags each) | {correction_rmse(train, valid, terms, args.lags):.3f} |",
              flush=True)
    tangent = tangent_correction_rmse(model, units, [(t_tr, u_tr, y_tr), (t_val, u_val, y_val)], [sim_tr, sim_val])
    print(f"| the model's own d, g, scale of H - p^2/2, offset (one Gauss-Newton step of the free-run error) | "
          f"{tangent:.3f} |", flush=True)
    print("\n| linear correction: lags | FIR of y | FIR of u, y |\n|---|---|---|")
    for lags in (2, 8, 16, 32, 128):
        print(f"| {lags} | {correction_rmse(train, valid, ('y',), lags):.3f} | "
              f"{correction_rmse(train, valid, ('u', 'y'), lags):.3f} |", flush=True)

    # 3c: where the residual lives: frequency bands, amplitude quartiles
    residual = valid[2][TRANSIENT:]
    spectrum = np.abs(np.fft.rfft(residual * np.hanning(residual.size))) ** 2
    f = np.fft.rfftfreq(residual.size, 1 / sb.fs)
    print("\n| band [Hz] | share of the residual's power |\n|---|---|")
    for lo, hi in [(0, 20), (20, 60), (60, 80), (80, 120), (120, 200), (200, 306)]:
        inside = (f >= lo) & (f < hi)
        print(f"| {lo}-{hi} | {100 * spectrum[inside].sum() / spectrum.sum():.1f} % |")
    measured = y_val.numpy()[TRANSIENT:]
    amplitude = np.abs(measured - np.median(measured))
    edges = np.quantile(amplitude, [0, 0.25, 0.5, 0.75, 1.0])
    print("\n| measured abs(y - median) quartile [mV] | residual RMSE [mV] |\n|---|---|")
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (amplitude >= lo) & (amplitude <= hi)
        print(f"| {lo * 1e3:.0f}-{hi * 1e3:.0f} | {rms_mv(residual[inside]):.3f} |", flush=True)

    if args.diagnostics_only:
        return
    # 1, 2: the effects separated
    rows = [("AR(2) equation error: equation error only", f"{equation_only:.3f}", "-", f"{seconds:.0f}")]
    middle = args.lengths[len(args.lengths) // 2]
    runs = [(True, L, "smoothed") for L in args.lengths] + [(True, middle, "fitted"), (False, None, None),
                                                            (False, middle, "smoothed")]
    print("", flush=True)
    for ar, L, starts in runs:
        name = "AR(2) equation error" if ar else "white equation error"
        if L is None:
            model, noise, seconds = fit(data, ar=False)
            rows.append((f"{name}: equation error only", f"{score(model):.3f}", "-", f"{seconds:.0f}"))
            print(rows[-1], flush=True)
            continue
        refined, refined_noise = copy.deepcopy(model), copy.deepcopy(noise)
        result = refine_simulation(refined, data, window_length=L, windows_per_batch=max(1, args.samples // L),
                                   steps=args.steps, lr=args.lr, regression_noise=refined_noise,
                                   substeps=case.SUBSTEPS, start_states=starts)
        rows.append((f"{name}: + refinement, L = {L}, {starts} starts", f"{score(refined):.3f}",
                     f"{result.rmse_before * scale_mv:.3f} -> {result.rmse_after * scale_mv:.3f}", f"{result.seconds:.0f}"))
        print(rows[-1], flush=True)
    print("\n| model | validation RMSE [mV] | windows' RMSE before -> after [mV] | seconds |\n|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
