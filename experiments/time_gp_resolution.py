"""Does the time-GP's thinned hyperparameter fit resolve each trajectory? Per suite system and trajectory: the
points per trajectory, the thinning step of the fit (at most 150 points), the fitted Matern lengthscales in sample
steps, and the ratio of the fitted noise variance to the difference estimate of the noise
(``phs_torch.derivatives.matern.difference_noise``; the fit is redone on a finer step where it exceeds 3).

Run:  python experiments/time_gp_resolution.py [--systems rlc pendulum ...] [--seeds 0 1]
"""

from __future__ import annotations

import argparse
import warnings

import torch

from phs_torch.derivatives import estimate_derivatives_matern
from phs_torch.derivatives.matern import difference_noise
from phs_torch.systems.suite import get_suite_case

SYSTEMS = ["rlc", "dc_motor", "duffing", "loudspeaker", "pendulum", "rigid_body", "lc_tanks", "toda_chain"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--systems", nargs="+", default=SYSTEMS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", category=UserWarning)
    print(f"{'system':12} {'seed':>4} {'N':>5} {'step':>4}  lengthscale / dt   fitted / difference noise")
    for name in args.systems:
        case = get_suite_case(name)
        for seed in args.seeds:
            data = case.training_data(seed)
            estimate, _ = estimate_derivatives_matern([d.t for d in data], [d.x for d in data])
            for d, h in zip(data, estimate.hyperparameters):
                ratio = h["noise"] / difference_noise(d.x.mT)
                steps = h["lengthscale"] / (d.t[1] - d.t[0])
                print(f"{name:12} {seed:>4} {d.t.numel():>5} {-(-d.t.numel() // 150):>4}  "
                      f"{' '.join(f'{v:5.1f}' for v in steps.tolist()):18} {' '.join(f'{v:4.2f}' for v in ratio.tolist())}")


if __name__ == "__main__":
    main()
