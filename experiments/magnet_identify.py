"""The magnet case study with ``identify`` (the robust path for new systems) next to the paper path.

Same protocol as ``experiments/magnet_oscillator.py`` and ``experiments/calibration.py``: the paper's
N = 501 training set (x0 = [5, 0], u = 0.1 sin t, noise 0.15), seeds 0..4; learned r (true 0.1);
centred H RMSE on the grid [-4, 4]^2 (step 0.1); the trajectory MSE from x0 = [-3, 0], u = 0, over
0..100 s every 0.01 s; the coverage of the true trajectory by the central bands of S sampled
Hamiltonians at 50/80/90/95 % over 0..20 s and 0..100 s. "paper path" is ``prepare_data`` +
``ExactPHSModel.from_data`` + ``fit_exact`` + ``sample_hamiltonians`` (docs/magnet_oscillator.md's figures);
"identify" is :func:`phs_torch.training.identify` + :func:`phs_torch.bands.sample_identified`; "fit" is the main
command, ``phs-torch fit --config magnet_exact`` (in this process), its checkpoint read by
:func:`phs_torch.load_identification`, bands as identify's.

``--inside`` scores the bands on a test set inside the training region instead of the one case-study trajectory:
from each true state of the training trajectory at 4, 8, ..., 44 s and from [-3, 0], u = 0, 0..20 s every 0.02 s,
the coverage of each test's true trajectory at 50/80/90/95 %, then the mean over the tests (one trajectory's
coverage is one correlated draw: its time points share the model's error, so calibration is judged over many).

    python experiments/magnet_identify.py               # 5 seeds, S = 128 (~4 min on 2 cores)
    python experiments/magnet_identify.py --seeds 0 --samples 32
    python experiments/magnet_identify.py --paths fit --inside           # the main command on 12 inside tests
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

import torch
from magnet_oscillator import magnet_structure

from phs_torch import ExactPHSModel, fit_exact, prepare_data
from phs_torch.bands import TrajectoryBands, sample_identified, sample_rollout
from phs_torch.sampling import sample_hamiltonians
from phs_torch.systems import (
    magnet_hamiltonian,
    magnet_oscillator,
    magnet_training_data,
)
from phs_torch.cli import run as run_command
from phs_torch.lightning import load_identification
from phs_torch.training import identify

LEVELS = (0.5, 0.8, 0.9, 0.95)
#: the inside test set's starts: the true training states at these times (s), and the case study's [-3, 0]
INSIDE_STARTS = tuple(range(4, 45, 4))


def fit_command(seed: int):
    """``phs-torch fit --config magnet_exact`` on the training set of noise seed ``seed``: its identification."""
    with tempfile.TemporaryDirectory() as tmp:
        run_command(["fit", "--config", "magnet_exact", "--data.source_options",
                     json.dumps({"num_points": 501, "noise_std": 0.15, "seed": seed}), "--trainer.enable_progress_bar",
                     "false", "--trainer.logger.init_args.save_dir", tmp, "--run_name", "magnet", "--num_threads", "1"])
        return load_identification(Path(tmp) / "magnet" / "version_0" / "checkpoints" / "magnet.ckpt")


def inside_tests(seed: int, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The inside test set (see the module doc): starts ``(B, 2)`` and true trajectories ``(T, B, 2)``."""
    clean = magnet_training_data(seed=seed, noise_std=0.0)
    index = torch.tensor([round(10 * s) for s in INSIDE_STARTS])
    x0s = torch.cat([clean.x[index], torch.tensor([[-3.0, 0.0]], dtype=torch.float64)])
    return x0s, torch.stack([magnet_oscillator().simulate(x0, t, None) for x0 in x0s], 1)


def run_inside(path: str, seed: int, samples: int, t: torch.Tensor) -> dict:
    """Identify (``path``: identify or fit) and score the bands on the inside test set: each test's coverage."""
    data = magnet_training_data(seed=seed)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = fit_command(seed) if path == "fit" else identify(data.t, data.x, magnet_structure(), u=data.u)
        seconds = time.perf_counter() - start
        x0s, truth = inside_tests(seed, t)
        with torch.no_grad():
            paths = sample_identified(ident, x0s, t, num_samples=samples, seed=seed)  # (T, S, B, 2)
    tests = []
    for b in range(x0s.shape[0]):
        bands = TrajectoryBands.from_trajectories(t, paths[:, :, b:b + 1], None, LEVELS)
        tests.append({"coverage": bands.coverage(truth[:, b]), "w95": bands.width(0.95)})
    return {"r": float(ident.structure.dissipation()[1, 1].detach()), "tests": tests, "seconds": seconds}


def main_inside(paths: list[str], seeds: list[int], samples: int) -> None:
    t = torch.arange(0, 1001, dtype=torch.float64) * 0.02
    cov = lambda c: "/".join(f"{100 * c[lv]:.0f}" for lv in LEVELS)
    for path in paths:
        means = []
        for seed in seeds:
            r = run_inside(path, seed, samples, t)
            mean = {lv: sum(test["coverage"][lv] for test in r["tests"]) / len(r["tests"]) for lv in LEVELS}
            means.append(mean)
            per = " ".join(cov(test["coverage"]) for test in r["tests"])
            print(f"{path:9s} seed {seed}  r {r['r']:.4f}  mean cov {cov(mean)}  per test (starts at "
                  f"{', '.join(map(str, INSIDE_STARTS))} s, [-3, 0]): {per}  fit {r['seconds']:.1f} s", flush=True)
        overall = {lv: sum(m[lv] for m in means) / len(means) for lv in LEVELS}
        low = min(m[0.95] for m in means)
        print(f"{path:9s} MEAN over {len(seeds)} seeds x {len(INSIDE_STARTS) + 1} tests: cov {cov(overall)} "
              f"(lowest seed at 95 %: {100 * low:.0f})", flush=True)


def run(path: str, seed: int, samples: int, t: torch.Tensor, truth: torch.Tensor, grid: torch.Tensor) -> dict:
    data = magnet_training_data(seed=seed)
    structure = magnet_structure()
    x0 = torch.tensor([-3.0, 0.0], dtype=torch.float64)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if path in ("identify", "fit"):
            ident = identify(data.t, data.x, structure, u=data.u) if path == "identify" else fit_command(seed)
            structure = ident.structure
            seconds = time.perf_counter() - start
            H = ident.hamiltonian(grid)
            with torch.no_grad():
                mean = ident.rollout(x0, t)
                trajectories = sample_identified(ident, x0, t, num_samples=samples, seed=seed).unsqueeze(2)
        else:
            model = ExactPHSModel.from_data(prepare_data(data.t, data.x, u=data.u), structure)
            fit_exact(model)
            seconds = time.perf_counter() - start
            with torch.no_grad():
                H = model.predict_hamiltonian(grid)
                mean = model.rollout(x0, t)
                paths = sample_hamiltonians(model, samples, seed=seed)
                trajectories = sample_rollout(paths, x0, t, energy=None, rtol=1e-5, atol=1e-7).trajectories
    bands = TrajectoryBands.from_trajectories(t, trajectories, None, LEVELS)
    truth_H = magnet_hamiltonian(grid)
    return {
        "r": float(structure.dissipation()[1, 1].detach()),
        "h_rmse": float(((H - H.mean()) - (truth_H - truth_H.mean())).pow(2).mean().sqrt()),
        "traj_mse": float((mean - truth).pow(2).mean()),
        "cov20": bands.coverage(truth, t_max=20.0), "cov100": bands.coverage(truth),
        "w95": bands.width(0.95, t_max=20.0), "seconds": seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--samples", type=int, default=128)
    parser.add_argument("--paths", nargs="+", default=["paper path", "identify"], choices=["paper path", "identify", "fit"])
    parser.add_argument("--inside", action="store_true", help="score the bands on the inside test set (module doc)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.inside:
        main_inside(args.paths, args.seeds, args.samples)
        return
    t = torch.arange(0, 10001, dtype=torch.float64) * 0.01
    truth = magnet_oscillator().simulate(torch.tensor([-3.0, 0.0], dtype=torch.float64), t, None)
    g = torch.arange(-40, 41, dtype=torch.float64) / 10
    grid = torch.stack([a.reshape(-1) for a in torch.meshgrid(g, g, indexing="ij")], -1)
    cov = lambda c: "/".join(f"{100 * c[lv]:.0f}" for lv in LEVELS)
    for path in args.paths:
        rows = []
        for seed in args.seeds:
            r = run(path, seed, args.samples, t, truth, grid)
            rows.append(r)
            print(f"{path:11s} seed {seed}  r {r['r']:.4f}  H RMSE {r['h_rmse']:.3f}  traj MSE {r['traj_mse']:.4f}  "
                  f"cov 0..20 {cov(r['cov20'])}  0..100 {cov(r['cov100'])}  w95 {r['w95']:.2f}  fit {r['seconds']:.1f} s", flush=True)
        mean = lambda key: sum(r[key] for r in rows) / len(rows)
        avg = lambda key: {lv: sum(r[key][lv] for r in rows) / len(rows) for lv in LEVELS}
        worst = max(abs(r["r"] - 0.1) / 0.1 for r in rows)
        print(f"{path:11s} MEAN    worst |r - 0.1| / 0.1 {100 * worst:.1f} %  H RMSE {mean('h_rmse'):.3f}  traj MSE "
              f"{mean('traj_mse'):.4f}  cov 0..20 {cov(avg('cov20'))}  0..100 {cov(avg('cov100'))}  "
              f"w95 {mean('w95'):.2f}  fit {mean('seconds'):.1f} s", flush=True)


if __name__ == "__main__":
    main()
