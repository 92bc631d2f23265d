"""Benchmark: 64 posterior samples of the magnet's 100 s rollout (outputs every 0.01 s), on the CPU.

Fits the magnet model (N = 501, seed 0; not timed), then times drawing 64 Hamiltonian samples and
rolling them out in one batched dopri5 call from x0 = [-3, 0] over 0..100 s with 10 001 outputs,
with the library defaults (closed-form gradients, rtol 1e-6, atol 1e-8, energies integrated) and
variants. Reports wall time (best and median of ``--repeat`` for the default, one run per variant), function evaluations, throughput
(sample-outputs per second), the peak resident memory above the level after fitting, the load
average (the machine may be shared), and a load-independent ratio: the rollout time over the time
of one vector-field evaluation of the same 64 samples measured just before.

    python experiments/bench_sampling.py              # 2 threads
    python experiments/bench_sampling.py --threads 1  # on a shared machine: 2 threads with a busy core stall

Measured (64 samples, 1 thread, 2 shared cores with another job on one): 2.97 s for the default
rollout (0.05 s to draw), 2804 evaluations at 0.70 ms, ratio 1.5, peak RSS +40 MB.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import torch

from phs_torch.bands import sample_rollout
from phs_torch.data import prepare_data
from phs_torch.models import ExactPHSModel
from phs_torch.sampling import sample_hamiltonians
from phs_torch.systems import magnet_input, magnet_training_data
from phs_torch.training import fit_exact

from magnet_oscillator import magnet_structure  # noqa: E402  (same folder)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes


def fitted_model(seed: int = 0) -> ExactPHSModel:
    train = magnet_training_data(num_points=501, seed=seed)
    data = prepare_data(train.t, train.x, u=magnet_input)
    model = ExactPHSModel.from_data(data, magnet_structure())
    fit_exact(model)
    return model.eval()


def time_eval(samples, repeat: int = 200) -> float:
    field = samples.vector_field()
    x = torch.tensor([-3.0, 0.0], dtype=torch.float64).expand(samples.num_samples, 1, 2).clone()
    t = torch.tensor(0.0, dtype=torch.float64)
    with torch.no_grad():
        field(t, x)
        start = time.perf_counter()
        for _ in range(repeat):
            field(t, x)
    return (time.perf_counter() - start) / repeat


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--repeat", type=int, default=3, help="repeats of the default configuration (variants: 1)")
    parser.add_argument("--quick", action="store_true", help="only the default configuration")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    model = fitted_model()
    t = torch.arange(10_001, dtype=torch.float64) * 0.01
    x0 = torch.tensor([-3.0, 0.0], dtype=torch.float64)
    reference = sample_rollout(sample_hamiltonians(model, args.samples, seed=0), x0, t, rtol=1e-9, atol=1e-11, energy=None)
    base_rss = peak_rss_mb()
    print(f"threads {args.threads}, {args.samples} samples, T = {t.numel()} outputs over 0..100 s; "
          f"load average {os.getloadavg()[0]:.2f} at start; peak RSS after fitting {base_rss:.0f} MB", flush=True)

    variants = [("default (closed form, rtol 1e-6, energy integrated)", {}, {})]
    if not args.quick:
        variants += [
            ("energy evaluated at every output", {}, {"energy": "evaluate"}),
            ("no energy", {}, {"energy": None}),
            ("autograd gradients", {}, {"gradient": "autograd"}),
            ("rtol 1e-4, atol 1e-6", {}, {"rtol": 1e-4, "atol": 1e-6}),
            ("F = 1024 features", {"num_features": 1024}, {}),
            ("Laplace J/R", {"structure_posterior": "laplace"}, {}),
        ]
    print(f"{'variant':<54}{'draw s':>8}{'rollout s':>11}{'(median)':>10}{'nfe':>7}{'ms/eval':>9}"
          f"{'ratio':>8}{'Mout/s':>8}{'max err':>9}")
    for name, draw_kw, roll_kw in variants:
        draws, rolls = [], []
        for rep in range(args.repeat if not (draw_kw or roll_kw) else 1):
            start = time.perf_counter()
            samples = sample_hamiltonians(model, args.samples, seed=0, **draw_kw)
            draws.append(time.perf_counter() - start)
            per_eval = time_eval(samples)
            counter = [0]
            gradient = samples.gradient

            def counting(x_, method="closed_form", _g=gradient):  # one gradient per right-hand-side evaluation
                counter[0] += 1
                return _g(x_, method)

            samples.gradient = counting
            start = time.perf_counter()
            bands = sample_rollout(samples, x0, t, **roll_kw)
            rolls.append(time.perf_counter() - start)
            nfe = counter[0]
        err = float((bands.trajectories - reference.trajectories).abs().max()) if not draw_kw else float("nan")
        best = min(rolls)
        print(f"{name:<54}{min(draws):8.2f}{best:11.2f}{statistics.median(rolls):10.2f}{nfe:7d}"
              f"{1e3 * per_eval:9.3f}{best / (nfe * per_eval):8.2f}"
              f"{args.samples * t.numel() / best / 1e6:8.2f}{err:9.1e}", flush=True)
    print(f"\npeak RSS {peak_rss_mb():.0f} MB ({peak_rss_mb() - base_rss:.0f} MB above the level after fitting); "
          f"trajectories alone {bands.trajectories.numel() * 8 / 2**20:.1f} MB; "
          f"load average {os.getloadavg()[0]:.2f} at the end")
    print("ratio = rollout time / (nfe x time of one vector-field evaluation): the solver's and the output "
          "interpolation's overhead, independent of the machine's speed; Mout/s = sample-outputs per second; "
          "max err = max |x - x_ref| against rtol 1e-9 (same samples)")


if __name__ == "__main__":
    main()
