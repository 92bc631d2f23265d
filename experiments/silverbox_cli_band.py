"""Silverbox: the command line's band on the validation realisation, with the integration step it needs.

``phs-torch simulate`` integrates with ``phs_torch.cli.integration.integrate``; this runs that function on a
``phs-torch fit --config configs/silverbox.yaml`` checkpoint with RK4 at ``--substeps`` steps a sample (the command
line's ``--method rk4`` takes one step a sample) and scores the mean and the 95 % band (64 samples, seed 0, the
learned equation error drawn as process noise, as ``simulate`` does by default) after the first 400 samples.

Run:  python experiments/silverbox_cli_band.py outputs/silverbox/version_0/checkpoints/silverbox.ckpt --substeps 4
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from phs_torch.cli.integration import inspect_checkpoint, integrate, sample_options
from phs_torch.dynamics import RecordedInput
from phs_torch.lightning import load_phs_checkpoint
from phs_torch.systems.silverbox import TRANSIENT, load_silverbox


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("ckpt_path")
    parser.add_argument("--substeps", type=int, default=4, help="RK4 steps a sample")
    parser.add_argument("--num_samples", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(1)
    sb = load_silverbox()
    rows = sb.validation
    t = torch.as_tensor(sb.t[rows] - sb.t[rows][0])
    u = torch.as_tensor(sb.u[rows])[:, None]
    y = sb.y[rows]
    info = inspect_checkpoint(args.ckpt_path)
    module = load_phs_checkpoint(args.ckpt_path)
    tau = info.model_time(t)
    start = time.perf_counter()
    result = integrate(module, info.model_states(torch.tensor([y[0], 0.0], dtype=torch.float64)), tau,
                       RecordedInput(tau, info.model_inputs(u)), num_samples=args.num_samples, seed=0, level=0.95,
                       sample_options=sample_options("auto", None),
                       solver={"method": "rk4", "options": {"step_size": float(tau[1] - tau[0]) / args.substeps}},
                       progress=False)
    mean, lo, hi = (info.data_states(a)[:, 0].numpy() for a in (result.mean, result.lower, result.upper))
    s = slice(TRANSIENT, None)
    inside = (y[s] >= lo[s]) & (y[s] <= hi[s])
    print(f"RK4, {args.substeps} steps a sample; band: {result.band}; mean RMSE "
          f"{np.sqrt(np.mean((y[s] - mean[s]) ** 2)) * 1e3:.3f} mV; 95 % coverage {100 * inside.mean():.1f} %; "
          f"mean width {np.mean(hi[s] - lo[s]) * 1e3:.3f} mV; {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
