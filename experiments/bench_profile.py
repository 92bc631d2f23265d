"""The one recipe's exact path on the magnet (N = 501), stage by stage, against each stage's flop limit.

``identify`` (Matern time-GP, error model, pre-fit, coarse fit on 126 rows, final fit on all 501), then the
Laplace approximation of the damping and 16 sampled 20 s trajectories (``sample_identified``). Each stage's wall
and CPU seconds are taken by timers around the library functions that ``identify`` calls (nothing in the
library changes), with the stage's evaluations and its flop count:

* time-GP fits: per marginal-likelihood evaluation of a component on m points one Cholesky (m^3/3) and its
  backward (~ m^3);
* error model: per component the posterior's Cholesky, inverse and two products (~ 5 N^3);
* coarse and final fit: per evaluation one Cholesky and one Cholesky inverse of K_y (P = N n outputs: P^3);
* Laplace: the Hessian in the k learned entries, tr(K^-1 dK_i K^-1 dK_j): one factorisation and inverse and
  k products (P^3 (1 + 2 k));
* sampling: the random-feature draws and the rollouts' vector fields (memory-bound; no flop limit given).

The limit is the flop count at this run's measured rate of a 1002 x 1002 matrix product (the machine's
GEMM peak at that thread count). Then one marginal-likelihood evaluation of the final model with the two
factorisations inside it, and ``identify`` against the plain exact GP-PHS of
``experiments/generalisation.py`` (``fit_plain``) in the same run, best of ``--repeats``, and the spread of
``identify`` over ``--seeds`` noise seeds (max / median). Wall and CPU seconds of the process are both printed,
with the load average: on a shared, loaded machine the wall seconds carry the other jobs, the CPU seconds (with
one thread) the work; compare ratios within one run.

    python experiments/bench_profile.py --threads 1 2 --repeats 3 --seeds 0 1 2 3 4 [--tolerance-nats 1e-3]
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import sys
import time
import warnings
from contextlib import contextmanager

import torch

from phs_torch.bands import sample_identified
from phs_torch.training import exact_mll_loss
from phs_torch.training.laplace import marginal_hessian
from phs_torch.systems import magnet_training_data

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_identify import magnet_against_plain  # noqa: E402
from magnet_oscillator import magnet_structure  # noqa: E402

identify_module = importlib.import_module("phs_torch.training.identify")
matern = importlib.import_module("phs_torch.derivatives.matern")
error_model = importlib.import_module("phs_torch.derivatives.error_model")


class Stages:
    """Wall and CPU seconds, evaluations and flops per stage, from timers put around library functions."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.evaluations: dict[str, int] = {}
        self.flops: dict[str, float] = {}

    def add(self, stage: str, wall: float, cpu: float, evaluations: int = 0, flops: float = 0.0) -> None:
        for table, value in ((self.wall, wall), (self.cpu, cpu), (self.evaluations, evaluations), (self.flops, flops)):
            table[stage] = table.get(stage, 0) + value


@contextmanager
def patched(module, name: str, wrapper):
    original = getattr(module, name)
    setattr(module, name, wrapper(original))
    try:
        yield
    finally:
        setattr(module, name, original)


def timed(stages: Stages, stage: str, count=None):
    """A wrapper factory: time every call of the function under ``stage``; ``count(args, result)`` gives its
    ``(evaluations, flops)``."""

    def wrapper(fn):
        def call(*args, **kwargs):
            wall, cpu = time.perf_counter(), time.process_time()
            out = fn(*args, **kwargs)
            evaluations, flops = count(args, kwargs, out) if count is not None else (0, 0.0)
            stages.add(stage, time.perf_counter() - wall, time.process_time() - cpu, evaluations, flops)
            return out
        return call

    return wrapper


def profile_identify(seed: int = 0, samples: int = 16) -> tuple[Stages, float, object]:
    """One ``identify`` on the magnet (seed ``seed``) with per-stage timers, then its Laplace approximation and
    ``samples`` trajectories; returns the stages, the learned damping and the identification."""
    d = magnet_training_data(seed=seed)
    stages = Stages()
    time_gp = {"evaluations": 0, "flops": 0.0}

    def count_nll(fn):  # every marginal-likelihood evaluation of the time-GP (the components batched)
        def call(kind, p, s, y):
            out = fn(kind, p, s, y)
            m = s.numel()
            time_gp["evaluations"] += 1
            time_gp["flops"] += y.shape[0] * (m**3 / 3 + (m**3 if torch.is_grad_enabled() else 0))
            return out
        return call

    def coarse_count(args, kwargs, out):
        problem = args[0]
        rows = problem.thinned_rows(kwargs.get("coarse_points", 150))
        P = (problem.num_points if rows is None else rows.numel()) * problem.X.shape[1]
        return out[2], out[2] * P**3

    def final_count(args, kwargs, out):
        model = args[0]
        P = model.train_targets.numel()
        return out.evaluations, out.evaluations * P**3

    def posterior_count(args, kwargs, out):
        N = args[1].numel()
        return 0, args[2].shape[0] * 5 * N**3

    wall0, cpu0 = time.perf_counter(), time.process_time()
    with (patched(matern, "_component_nll", count_nll),
          patched(matern, "_fit_resolved", timed(stages, "time-GP fits")),
          patched(matern, "joint_posterior", timed(stages, "error model", posterior_count)),
          patched(identify_module, "standardised_problem", timed(stages, "error model")),
          patched(identify_module, "start_entries", timed(stages, "pre-fit")),
          patched(identify_module, "coarse_fit", timed(stages, "coarse fit", coarse_count)),
          patched(identify_module, "recipe_model", timed(stages, "final fit")),
          patched(identify_module, "fit_exact", timed(stages, "final fit", final_count))):
        structure = magnet_structure()
        ident = identify_module.identify(d.t, d.x, structure, u=d.u)
    total_wall, total_cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    stages.evaluations["time-GP fits"] = time_gp["evaluations"]
    stages.flops["time-GP fits"] = time_gp["flops"]
    # the error model's stage so far holds the posterior and the standardisation; the rest of the estimate
    # (assembling it, the resolution check) is what the derivative step took beyond the time-GP fits
    accounted = sum(stages.wall.values())
    stages.add("rest of identify", total_wall - accounted, total_cpu - sum(stages.cpu.values()))

    wall, cpu = time.perf_counter(), time.process_time()
    posterior = ident.structure_posterior()
    P, k = ident.model.train_targets.numel(), posterior.mean.numel()
    stages.add("Laplace", time.perf_counter() - wall, time.process_time() - cpu, 1, P**3 * (1 + 2 * k))
    wall, cpu = time.perf_counter(), time.process_time()
    sample_identified(ident, d.x[0], torch.linspace(0.0, 20.0, 201, dtype=torch.float64), num_samples=samples,
                      warn_energy=None, warn_distance=None)
    stages.add("sampling", time.perf_counter() - wall, time.process_time() - cpu)
    return stages, float(structure.dissipation()[1, 1].detach()), ident


def one_evaluation(ident, repeats: int = 10) -> None:
    """One marginal-likelihood value with its gradient of the final model (P = N n outputs), and the two
    factorisations inside it, CPU milliseconds (best of ``repeats``)."""
    model = ident.model.train()
    params = [p for p in model.parameters() if p.requires_grad]

    def best(fn) -> float:
        times = []
        for _ in range(repeats):
            cpu = time.process_time()
            fn()
            times.append(time.process_time() - cpu)
        return 1000 * min(times)

    def evaluation() -> None:
        for p in params:
            p.grad = None
        exact_mll_loss(model).backward()

    with torch.no_grad():
        K = model.training_covariance()
    L = torch.linalg.cholesky(K)
    print(f"  one evaluation at P = {K.shape[0]}: {best(evaluation):.1f} ms CPU, of which the Cholesky factorisation "
          f"{best(lambda: torch.linalg.cholesky(K)):.1f} ms and the Cholesky inverse {best(lambda: torch.cholesky_inverse(L)):.1f} ms")
    model.eval()


def laplace_against_autograd(ident, repeats: int = 3) -> None:
    """The Laplace step's Hessian of the final model in its J/R entries: the closed form of the library against
    autograd's double backward through gpytorch's marginal likelihood, CPU seconds (best of ``repeats``)."""
    model = ident.model
    params = [p for _, p in model.structure.named_parameters() if p.requires_grad and p.numel()]
    P = model.train_targets.numel()
    best = {}
    for name, fn in (("autograd", lambda: marginal_hessian(model, params, objective=lambda: exact_mll_loss(model, fused=False) * P)),
                     ("closed form", lambda: marginal_hessian(model, params))):
        times = []
        for _ in range(repeats):
            cpu = time.process_time()
            H = fn()
            times.append(time.process_time() - cpu)
        best[name] = (min(times), H)
    (a, Ha), (c, Hc) = best["autograd"], best["closed form"]
    print(f"  Laplace Hessian at P = {P}: closed form {c:.3f} s CPU, autograd {a:.3f} s CPU ({a / c:.1f}x), relative "
          f"difference {float((Hc - Ha).abs().max() / Ha.abs().max()):.1e}")


def best_stages(runs: list[Stages]) -> Stages:
    """Each stage's lowest wall and CPU seconds over ``runs`` (its evaluations and flops are the same in each)."""
    best = Stages()
    for stage in runs[0].wall:
        best.add(stage, min(r.wall[stage] for r in runs), min(r.cpu[stage] for r in runs),
                 runs[0].evaluations.get(stage, 0), runs[0].flops.get(stage, 0.0))
    return best


def gemm_rate() -> float:
    """Flops per second of a 1002 x 1002 float64 matrix product at the current thread count (best of 10)."""
    a = torch.randn(1002, 1002, dtype=torch.float64)
    best = float("inf")
    for _ in range(10):
        start = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - start)
    return 2 * 1002**3 / best


ORDER = ("time-GP fits", "error model", "pre-fit", "coarse fit", "final fit", "rest of identify", "Laplace", "sampling")


def print_profile(stages: Stages, rate: float, r: float) -> None:
    print(f"  stage               wall s   CPU s   evaluations   GFlop   limit s   wall / limit    (GEMM {rate / 1e9:.1f} GFlop/s)")
    total = [0.0, 0.0]
    for stage in ORDER:
        wall, cpu, flops = stages.wall.get(stage, 0.0), stages.cpu.get(stage, 0.0), stages.flops.get(stage, 0.0)
        if stage == "Laplace":
            print(f"  {'identify total':<18} {total[0]:7.3f} {total[1]:7.3f}")
        if stage not in ("Laplace", "sampling"):
            total = [total[0] + wall, total[1] + cpu]
        limit = flops / rate
        ratio = f"{wall / limit:8.1f}x" if flops else "       -"
        ev = stages.evaluations.get(stage, 0)
        print(f"  {stage:<18} {wall:7.3f} {cpu:7.3f}   {ev if ev else '':>11}   {flops / 1e9:5.2f}   {limit:7.3f}   {ratio}")
    print(f"  r = {r:.6f}", flush=True)


def clocked(fn):
    """``(wall seconds, CPU seconds of this process, fn())``."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - wall, time.process_time() - cpu, out


def against_plain(repeats: int) -> None:
    _, run_identify, run_plain = magnet_against_plain(identify_module.identify)
    runs = {"identify": [clocked(run_identify) for _ in range(repeats)],
            "plain": [clocked(run_plain) for _ in range(repeats)]}
    best = {name: (min(w for w, _, _ in rows), min(c for _, c, _ in rows), rows[0][2]) for name, rows in runs.items()}
    (w_id, c_id, r_id), (w_pl, c_pl, r_pl) = best["identify"], best["plain"]
    print(f"  identify {w_id:.3f} s wall, {c_id:.3f} s CPU (r {r_id:.6f}); plain exact GP-PHS {w_pl:.3f} s wall, "
          f"{c_pl:.3f} s CPU (r {r_pl:.4f}); plain / identify {w_pl / w_id:.2f}x wall, {c_pl / c_id:.2f}x CPU "
          f"(best of {repeats})", flush=True)


def seed_spread(seeds: list[int]) -> None:
    walls, cpus, evaluations = [], [], []
    for seed in seeds:
        d = magnet_training_data(seed=seed)
        s = magnet_structure()
        wall, cpu, ident = clocked(lambda: identify_module.identify(d.t, d.x, s, u=d.u))
        walls.append(wall), cpus.append(cpu), evaluations.append(ident.info["evaluations"])
        print(f"    seed {seed}: {wall:.3f} s wall, {cpu:.3f} s CPU, {ident.info['evaluations']} marginal-likelihood "
              f"evaluations, r {float(s.dissipation()[1, 1]):.6f}", flush=True)
    ratio = lambda v: max(v) / statistics.median(v)  # noqa: E731
    print(f"  spread over seeds {seeds}: max / median {ratio(walls):.2f} wall, {ratio(cpus):.2f} CPU, "
          f"{ratio(evaluations):.2f} evaluations", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--tolerance-nats", type=float, default=None,
                        help="identify's tolerance_nats (None: its default, the fit on all rows from the first fit's values)")
    args = parser.parse_args()
    if args.tolerance_nats is not None:
        default = identify_module.identify
        identify_module.identify = lambda *a, **k: default(*a, **{"tolerance_nats": args.tolerance_nats, **k})
    warnings.simplefilter("ignore")
    for threads in args.threads:
        torch.set_num_threads(threads)
        profile_identify()  # (warm-up: first calls, allocator)
        print(f"magnet N = 501, {threads} thread(s), load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores, "
              f"each stage's best of {args.repeats}")
        runs = [profile_identify() for _ in range(args.repeats)]
        print_profile(best_stages([stages for stages, _, _ in runs]), gemm_rate(), runs[0][1])
        one_evaluation(runs[0][2])
        laplace_against_autograd(runs[0][2])
        against_plain(args.repeats)
        seed_spread(args.seeds)


if __name__ == "__main__":
    main()
