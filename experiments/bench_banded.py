"""Benchmark of the one recipe's error model at scale: the banded errors-in-variables noise of the variational
model at N = 1e4, 1e5, 1e6 points (n = 2, M = 256), on the data of ``bench_variational.py`` (magnet-oscillator
trajectories from random initial states, 0.01 s apart, noise N(0, 0.05^2): 10 x 1,000, 20 x 5,000, 100 x 10,000).

For each size (its own subprocess, so that the peak resident memory is that size's) it prints

* the banded Matern-5/2 time-GP derivatives with their joint error model (windows of 256 points; hyperparameters
  fitted on the first trajectory and shared by all, timed separately),
* the standardisation and the polynomial-H pre-fit (the one recipe's start; its Jacobian enters the noise),
* building the banded errors-in-variables noise,
* seconds per epoch of minibatch ELBO training with the banded noise (contiguous blocks of 1024 rows, natural
  gradients for q(v) + Adam; ``phs_torch.training.fit_variational(..., banded_noise=...)``),
* the error model's band (lags), the learned r (true 0.1) and the peak resident memory.

Run:  python experiments/bench_banded.py [--threads 2] [--sizes 1e4,1e5,1e6] [--epochs 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
import warnings

import torch

from bench_variational import bench_data  # the same trajectories (this script's directory is on sys.path)


def run_one(N: int, epochs: int, threads: int) -> dict[str, float]:
    from torch.utils.data import TensorDataset

    from phs_torch import DiagonalDissipation, PHSStructure
    from phs_torch.derivatives import estimate_derivatives_matern
    from phs_torch.training import fit_variational, standardised_problem, start_entries, variational_recipe_model

    torch.set_num_threads(threads)
    warnings.filterwarnings("ignore", category=UserWarning)
    ts, xs = bench_data(N)
    K = len(ts)
    out: dict[str, float] = {"N": N}

    start = time.perf_counter()
    first, _ = estimate_derivatives_matern(ts[:1], xs[:1], window=256)
    out["hyperparameter fit (1 trajectory)"] = time.perf_counter() - start
    start = time.perf_counter()
    estimate, joint = estimate_derivatives_matern(ts, xs, window=256, hyperparameters=first.hyperparameters * K)
    out["banded derivatives (all)"] = time.perf_counter() - start
    out["band"] = joint.width

    structure = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, 1.0], [False, True]))
    start = time.perf_counter()
    problem = standardised_problem(estimate, joint, None, structure)
    prefit = start_entries(problem, structure)
    out["standardisation + pre-fit"] = time.perf_counter() - start
    start = time.perf_counter()
    model, noise = variational_recipe_model(problem, structure, prefit.jacobian, {}, num_inducing=256)
    out["banded noise"] = time.perf_counter() - start
    del joint  # the noise holds what training needs
    rows = TensorDataset(problem.X, problem.DX, problem.X.new_zeros(N, 0), torch.zeros_like(problem.X))
    model.likelihood.noise = 1e-3
    result = fit_variational(model, rows, epochs=epochs, batch_size=1024, lr=0.003, natural_lr=0.02,
                             banded_noise=noise)
    out["seconds per epoch"] = result.seconds_per_epoch
    out["final loss"] = result.losses[-1]
    out["r"] = float(structure.dissipation()[1, 1])
    out["peak MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sizes", type=str, default="1e4,1e5,1e6")
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)  # internal: run one size
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(run_one(int(args.one), args.epochs, args.threads)))
        return
    print(f"threads {args.threads}, M = 256, contiguous blocks of 1024 rows, {args.epochs} epochs\n")
    print(f"{'N':>9} {'hyp fit':>8} {'derivs':>8} {'band':>5} {'prefit':>7} {'noise':>7} {'s/epoch':>8} {'r':>7} "
          f"{'peak MiB':>9}")
    for size in args.sizes.split(","):
        done = subprocess.run([sys.executable, __file__, "--one", size, "--epochs", str(args.epochs), "--threads",
                               str(args.threads)], capture_output=True, text=True, check=True)
        r = json.loads(done.stdout.strip().splitlines()[-1])
        print(f"{r['N']:>9} {r['hyperparameter fit (1 trajectory)']:7.1f}s {r['banded derivatives (all)']:7.1f}s "
              f"{r['band']:>5} {r['standardisation + pre-fit']:6.1f}s {r['banded noise']:6.1f}s "
              f"{r['seconds per epoch']:7.1f}s {r['r']:7.4f} {r['peak MiB']:9.0f}", flush=True)


if __name__ == "__main__":
    main()
