"""The magnet case study with ``identify`` (the robust path for new systems) next to the paper path.

Same protocol as ``experiments/magnet_oscillator.py`` and ``experiments/calibration.py``: the paper's
N = 501 training set (x0 = [5, 0], u = 0.1 sin t, noise 0.15), seeds 0..4; learned r (true 0.1);
centred H RMSE on the grid [-4, 4]^2 (step 0.1); the trajectory MSE from x0 = [-3, 0], u = 0, over
0..100 s every 0.01 s; the coverage of the true trajectory by the central bands of S sampled
Hamiltonians at 50/80/90/95 % over 0..20 s and 0..100 s. "paper path" is ``prepare_data`` +
``ExactPHSModel.from_data`` + ``fit_exact`` + ``sample_hamiltonians`` (docs/magnet_oscillator.md's figures);
"identify" is :func:`phs_torch.training.identify` + :func:`phs_torch.bands.sample_identified`.

    python experiments/magnet_identify.py               # 5 seeds, S = 128 (~4 min on 2 cores)
    python experiments/magnet_identify.py --seeds 0 --samples 32
"""

from __future__ import annotations

import argparse
import time
import warnings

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
from phs_torch.training import identify

LEVELS = (0.5, 0.8, 0.9, 0.95)


def run(path: str, seed: int, samples: int, t: torch.Tensor, truth: torch.Tensor, grid: torch.Tensor) -> dict:
    data = magnet_training_data(seed=seed)
    structure = magnet_structure()
    x0 = torch.tensor([-3.0, 0.0], dtype=torch.float64)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if path == "identify":
            ident = identify(data.t, data.x, structure, u=data.u)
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
    args = parser.parse_args()
    torch.set_num_threads(1)
    t = torch.arange(0, 10001, dtype=torch.float64) * 0.01
    truth = magnet_oscillator().simulate(torch.tensor([-3.0, 0.0], dtype=torch.float64), t, None)
    g = torch.arange(-40, 41, dtype=torch.float64) / 10
    grid = torch.stack([a.reshape(-1) for a in torch.meshgrid(g, g, indexing="ij")], -1)
    cov = lambda c: "/".join(f"{100 * c[lv]:.0f}" for lv in LEVELS)
    for path in ("paper path", "identify"):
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
