"""Speed of identification, measured in one run with 1 and 2 threads.

1. The magnet at N = 501 (derivatives + training): ``identify`` (the robust default: Matern time-GP,
   pre-fit start, errors-in-variables noise, first fit on 150 rows then all), the paper path
   (``prepare_data`` + ``ExactPHSModel.from_data`` + ``fit_exact``) and a plain exact GP-PHS
   (``experiments/generalisation.py``'s ``fit_plain``: closed-form SE kernel, time-GP derivatives, one
   i.i.d. noise, torch L-BFGS). Best of ``--repeats``; the ratio plain / identify.
2. A 4-state system with 2 inputs at N = 400: the suite's lc_tanks (two coupled LC tanks, learn R1 and R2) with
   its two training trajectories lengthened to 200 points each, ``identify`` against the plain exact GP-PHS
   (best of ``--repeats``), with the learned entries (true R1 0.05, R2 0.3).
3. The suite's state-dependent loudspeaker (R(x) = diag(Re, 0, c0 + c1 p^2)) at N ~ 600 (training
   horizon 30 s) against its constant twin R = diag(Re, 0, c) on the same data: one MLL value +
   gradient (median of ``--repeats``) and a fit of 60 L-BFGS iterations.

    python experiments/bench_identify.py --repeats 3 [--cases magnet four_states loudspeaker] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings
from types import SimpleNamespace

import torch

from phs_torch import ExactPHSModel, exact_mll_loss, fit_exact, prepare_data
from phs_torch.structure import DiagonalDissipation, PHSStructure, SkewSymmetricMatrix
from phs_torch.systems import get_suite_case, magnet_training_data
from phs_torch.training import identify

import generalisation  # noqa: E402  (same folder)
from magnet_oscillator import magnet_structure  # noqa: E402


def best_of(fn, repeats: int) -> tuple[float, float, object]:
    """``(best wall seconds, best CPU seconds of this process, fn())`` over ``repeats`` runs (on a shared machine
    the CPU seconds with one thread are the work, the wall seconds also carry the other jobs)."""
    wall, cpu, out = float("inf"), float("inf"), None
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = min(wall, time.perf_counter() - start), min(cpu, time.process_time() - start_cpu)
    return wall, cpu, out


def print_rows(rows, describe) -> None:
    """One line per ``(name, wall, cpu, out)`` with ``describe(out)``, and the last row's (the plain GP-PHS's)
    seconds over each."""
    plain_wall, plain_cpu = rows[-1][1], rows[-1][2]
    for name, wall, cpu, out in rows:
        print(f"  {name:<36} {wall:6.2f} s wall {cpu:6.2f} s CPU   {describe(out)}   plain / this {plain_wall / wall:4.2f}x wall "
              f"{plain_cpu / cpu:4.2f}x CPU", flush=True)


def magnet_against_plain(identify_fn=identify):
    """The magnet's training data and the two fits of the comparison: ``(data, identify's run, the plain exact
    GP-PHS's run)``, each run returning its learned r (``identify_fn``: the identify to run, e.g. a module's patched
    one)."""
    d = magnet_training_data(seed=0)
    trajs = [SimpleNamespace(t=d.t, x=d.x, u=d.u)]
    case = SimpleNamespace(make_structure=magnet_structure, n=2, entries=lambda s: {"r": s.dissipation()[1, 1]})

    def run_identify():
        s = magnet_structure()
        identify_fn(d.t, d.x, s, u=d.u)
        return float(s.dissipation()[1, 1].detach())

    return d, run_identify, lambda: generalisation.fit_plain(case, trajs).entries["r"]


def magnet(repeats: int) -> None:
    d, run_identify, run_plain = magnet_against_plain()

    def run_paper():
        model = ExactPHSModel.from_data(prepare_data(d.t, d.x, u=d.u), magnet_structure())
        fit_exact(model)
        return float(model.structure.dissipation()[1, 1].detach())

    rows = [(name, *best_of(fn, repeats)) for name, fn in
            (("identify (default for new systems)", run_identify), ("paper path", run_paper), ("plain exact GP-PHS", run_plain))]
    print(f"magnet N = 501, {torch.get_num_threads()} thread(s), best of {repeats}, load average "
          f"{os.getloadavg()[0]:.1f}: derivatives + training")
    print_rows(rows, lambda r: f"r {r:.6f}")


def four_states(repeats: int, points: int = 200) -> None:
    case = get_suite_case("lc_tanks")
    for spec in case.training:  # (0.4 s sampling: points - 1 steps)
        spec.t_end = 0.4 * (points - 1)
    trajs = case.training_data(0)
    N = sum(tr.t.shape[0] for tr in trajs)

    def run_identify():
        structure = case.make_structure()
        ident = identify([tr.t for tr in trajs], [tr.x for tr in trajs], structure, u=[tr.u for tr in trajs])
        return ident.info["evaluations"], {k: float(v.detach()) for k, v in case.entries(structure).items()}

    rows = [("identify", *best_of(run_identify, repeats)),
            ("plain exact GP-PHS", *best_of(lambda: (None, generalisation.fit_plain(case, trajs).entries), repeats))]
    print(f"lc_tanks n = 4, m = 2, N = {N}, {torch.get_num_threads()} thread(s), best of {repeats}, load average "
          f"{os.getloadavg()[0]:.1f}: derivatives + training")
    print_rows(rows, lambda out: ", ".join(f"{k} {v:.4f}" for k, v in out[1].items())
               + ("" if out[0] is None else f" ({out[0]} evaluations)"))


def loudspeaker(repeats: int) -> None:
    case = get_suite_case("loudspeaker")
    case.training[0].t_end = 30.0  # N = 601
    trajs = case.training_data(0)
    data = prepare_data([tr.t for tr in trajs], [tr.x for tr in trajs], u=[tr.u for tr in trajs])
    J = [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [1.0, -1.0, 0.0]]

    def twin() -> PHSStructure:
        return PHSStructure(3, J=SkewSymmetricMatrix(3, J), R=DiagonalDissipation(3, [1.0, 0.0, 1.0], [False, False, True]),
                            G=[[1.0], [0.0], [0.0]])

    out = {}
    for name, make in (("state-dependent R(x)", case.make_structure), ("constant twin", twin)):
        model = ExactPHSModel.from_data(data, make())
        model.train()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            exact_mll_loss(model).backward()
            times.append(time.perf_counter() - start)
        fit_model = ExactPHSModel.from_data(data, make())
        start = time.perf_counter()
        fit = fit_exact(fit_model, max_iter=60, tolerance=0.0)
        out[name] = (statistics.median(times), time.perf_counter() - start, fit.evaluations)
    print(f"loudspeaker N = {data.num_points}, n = 3, {torch.get_num_threads()} thread(s):")
    for name, (e, f, ev) in out.items():
        print(f"  {name:<22} one MLL value + gradient {1000 * e:6.0f} ms   fit ({ev} evaluations) {f:6.1f} s")
    a, b = out["state-dependent R(x)"], out["constant twin"]
    print(f"  state-dependent / constant: evaluation {a[0] / b[0]:.2f}x, fit {a[1] / b[1]:.2f}x "
          f"(per evaluation {a[1] / a[2] / (b[1] / b[2]):.2f}x)", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--cases", nargs="+", default=["magnet", "four_states", "loudspeaker"],
                        choices=["magnet", "four_states", "loudspeaker"])
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for case in args.cases:
            {"magnet": magnet, "four_states": four_states, "loudspeaker": loudspeaker}[case](args.repeats)


if __name__ == "__main__":
    main()
