r"""Silverbox: is the equation-error fit the cause of the free-run error? A diagnosis, and the refinement.

1. The case study's model (``experiments/silverbox.py``: windowed time-GP, M = 64, kinetic prior mean, AR(2)
   equation error, collapsed bound) on the first ``--rows`` training rows.
2. The simulation RMSE of windows of L samples of the training record started from the time-GP's smoothed
   states (:func:`phs_torch.training.refine.shooting_windows`): if the vector field's small biases accumulated,
   it would grow with L.
3. Where the validation realisation's free-run residual lives in frequency.
4. The simulation-error refinement (:func:`phs_torch.training.refine_simulation`, windows of ``--window``
   samples) and the validation RMSE before and after.

Run:  python experiments/silverbox_refine.py             (20,000 training rows, ~6 min on 1 thread)
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch

import silverbox as case
from phs_torch.dynamics import RecordedInput
from phs_torch.systems.silverbox import load_silverbox
from phs_torch.training.refine import refine_simulation, shooting_windows, window_rmse


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rows", type=int, default=20000, help="training rows (the first ones)")
    parser.add_argument("--window", type=int, default=32, help="refinement window length (samples)")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--lr", type=float, default=1e-2)
    parser.add_argument("--batch", type=int, default=128, help="windows per step")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", category=UserWarning)
    sb = load_silverbox()
    data = case.train_data(sb, args.rows)
    model, noise, info = case.fit_gpphs(data)
    print("fit", info, flush=True)
    units = data.units
    val, score = sb.validation, slice(sb.score.start - sb.validation.start, None)
    t_val = torch.as_tensor(sb.t[val] - sb.t[val][0])
    u_val, y_val = torch.as_tensor(sb.u[val]), torch.as_tensor(sb.y[val])
    tau, w = units.time(t_val), units.inputs(u_val[:, None])
    step = {"method": "rk4", "options": {"step_size": float(tau[1] - tau[0]) / case.SUBSTEPS}}

    def validation() -> tuple[float, np.ndarray]:
        model.eval()
        traj = model.rollout(case.equilibrium(model, w[0]), tau, u=RecordedInput(tau, w), **step)
        residual = (y_val - units.positions(traj)[:, 0])[score].numpy()
        return float(np.sqrt((residual**2).mean()) * 1e3), residual

    before, residual = validation()
    print(f"validation RMSE, equation error only: {before:.3f} mV", flush=True)
    print("| window length L [samples] | windows | simulation RMSE [mV] |\n|---|---|---|")
    for L in (2, 4, 8, 16, 32, 64, 128, 256):
        windows = shooting_windows(data, L, stride=max(L, 64))
        rmse = window_rmse(model, windows, substeps=case.SUBSTEPS) * units.position_scale * 1e3
        print(f"| {L} | {windows.num_windows} | {rmse:.3f} |", flush=True)
    spectrum = np.abs(np.fft.rfft(residual * np.hanning(residual.size))) ** 2
    f = np.fft.rfftfreq(residual.size, 1 / sb.fs)
    print("| band [Hz] | share of the residual's power |\n|---|---|")
    for lo, hi in [(0, 20), (20, 60), (60, 80), (80, 120), (120, 200), (200, 306)]:
        inside = (f >= lo) & (f < hi)
        print(f"| {lo}-{hi} | {100 * spectrum[inside].sum() / spectrum.sum():.1f} % |")
    start = time.perf_counter()
    result = refine_simulation(model, data, window_length=args.window, windows_per_batch=args.batch, steps=args.steps,
                               lr=args.lr, regression_noise=noise)
    after, _ = validation()
    scale = units.position_scale * 1e3
    print(f"refinement ({time.perf_counter() - start:.0f} s): windows {result.rmse_before * scale:.3f} -> "
          f"{result.rmse_after * scale:.3f} mV; validation {before:.3f} -> {after:.3f} mV")


if __name__ == "__main__":
    main()
