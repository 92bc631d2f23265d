"""Benchmark of the sparse variational GP-PHS pipeline at N = 1e4, 1e5, 1e6 points (n = 2, M = 256).

Data: magnet-oscillator trajectories from random initial states in [-4, 4]^2 (u = 0), 0.01 s apart,
noise N(0, 0.05^2): 10 x 1,000, 20 x 5,000 and 100 x 10,000 points. For each size it prints

* derivative estimation time (windowed time-GP, linear in N; hyperparameters fitted on the first
  trajectory and shared by all, timed separately),
* the warm start: L-BFGS on the collapsed bound of a random 2,000-point subset, then the optimal q(v)
  for all points (O(N M^2), chunked),
* time per epoch of minibatch ELBO training (batch 1024 points, natural gradients for q(v) + Adam),
* time to converge: warm start plus the epochs until the loss is within 0.005 per output of the last
  epoch's,
* the learned r (true 0.1) and the peak resident memory of the process (each size runs in its own
  subprocess, so the peak is that size's own).

Run:  python experiments/bench_variational.py [--threads 2] [--sizes 1e4,1e5,1e6] [--epochs 12]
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

SIZES = {10_000: (10, 1_000), 100_000: (20, 5_000), 1_000_000: (100, 10_000)}


def bench_data(N: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """The trajectories of size N (see the module doc): times and noisy states, one tensor each per trajectory."""
    from phs_torch.systems import magnet_oscillator

    K, L = SIZES[N]
    gen = torch.Generator().manual_seed(0)
    x0 = torch.rand(K, 2, generator=gen, dtype=torch.float64) * 8 - 4
    t = torch.arange(L, dtype=torch.float64) * 0.01
    with torch.no_grad():
        x_true = magnet_oscillator().simulate(x0, t, rtol=1e-8, atol=1e-8)  # (L, K, 2)
    x = x_true + 0.05 * torch.randn(x_true.shape, generator=gen, dtype=torch.float64)
    return [t] * K, [x[:, k] for k in range(K)]


def run_one(N: int, epochs: int, threads: int) -> dict[str, float]:
    from phs_torch import DiagonalDissipation, PHSStructure, VariationalPHSModel, as_dataset
    from phs_torch.data import prepare_data
    from phs_torch.training import fit_variational
    from phs_torch.derivatives import estimate_derivatives_windowed

    torch.set_num_threads(threads)
    warnings.filterwarnings("ignore", category=UserWarning)
    ts, xs = bench_data(N)
    K = len(ts)

    start = time.perf_counter()
    first = estimate_derivatives_windowed(ts[0], xs[0])
    t_hyper = time.perf_counter() - start
    start = time.perf_counter()
    prepared = prepare_data(ts, xs, estimator=lambda tt, xx: estimate_derivatives_windowed(
        tt, xx, hyperparameters=first.hyperparameters * K))
    t_windows = time.perf_counter() - start

    structure = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, 1.0], [False, True]))
    model = VariationalPHSModel.from_data(prepared, structure, 256)
    dataset = as_dataset(prepared)
    start = time.perf_counter()
    result = fit_variational(model, dataset, epochs=epochs, batch_size=1024, lr=0.003, natural_lr=0.02,
                             warm_start_points=2000)
    t_total = time.perf_counter() - start
    t_warm = t_total - result.seconds
    final = result.losses[-1]
    converged = next(i + 1 for i, loss in enumerate(result.losses) if loss - final < 0.005)
    return {
        "N": N,
        "hyperparameter fit (1 trajectory)": t_hyper,
        "derivative windows (all)": t_windows,
        "warm start": t_warm,
        "seconds per epoch": result.seconds_per_epoch,
        "epochs to converge": converged,
        "time to converge": t_warm + converged * result.seconds_per_epoch,
        "final loss": final,
        "r": float(model.structure.dissipation()[1, 1]),
        "peak MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sizes", type=str, default="1e4,1e5,1e6")
    parser.add_argument("--epochs", type=int, default=8)
    parser.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)  # internal: run one size
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(run_one(int(args.one), args.epochs, args.threads)))
        return
    print(f"threads {args.threads}, M = 256, batch 1024, up to {args.epochs} epochs\n")
    header = f"{'N':>9} {'hyp fit':>8} {'windows':>8} {'warm':>7} {'s/epoch':>8} {'epochs':>7} {'converge':>9} {'r':>7} {'peak MiB':>9}"
    print(header)
    for size in args.sizes.split(","):
        out = subprocess.run(
            [sys.executable, __file__, "--one", size, "--epochs", str(args.epochs), "--threads", str(args.threads)],
            capture_output=True, text=True, check=True,
        )
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"{r['N']:>9} {r['hyperparameter fit (1 trajectory)']:7.1f}s {r['derivative windows (all)']:7.1f}s {r['warm start']:6.1f}s "
            f"{r['seconds per epoch']:7.1f}s {r['epochs to converge']:>7} {r['time to converge']:8.1f}s "
            f"{r['r']:7.4f} {r['peak MiB']:9.0f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
