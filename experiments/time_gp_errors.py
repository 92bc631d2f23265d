"""Does the time-GP's error model match its actual errors? On every system of the generalisation suite.

For each training trajectory and state component the time-GP (:mod:`phs_torch.derivatives`, the recipe of
:func:`~phs_torch.derivatives.estimate_derivatives_matern`: SE hyperparameters by the marginal likelihood on
at most 150 points, then the kernel's lengthscale and variance with the noise held) gives the posterior
mean of the derivative and its posterior variance. With the true derivative of the simulated system the
ratio ``mean_t (dx_hat - dx)^2 / var`` is 1 for an honest error model: below 1 the model is conservative
(the bands it feeds are too wide), above 1 over-confident. The regression uses the *joint* covariance of the
derivative errors along the trajectory, so the whitened error ``|L^-1 (dx_hat - dx)|^2 / N`` (``L L^T`` the
posterior covariance, eigenvalues floored at 1e-9 of the largest) should be about 1 as well. Printed per
system: the median and the range of the marginal ratio over trajectories, components and seeds, the median
whitened one, and the mean log marginal likelihood per point, for the SE, Matern-5/2 and Matern-7/2 kernels.

    python experiments/time_gp_errors.py                     # all eight systems, seeds 0 1 2 (~5 min, 1 thread)
    python experiments/time_gp_errors.py --systems rlc duffing --seeds 0
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phs_torch.derivatives.joint import joint_posterior
from phs_torch.derivatives.matern import _MAX_FIT_POINTS, _component_nll, _fit_matern, _fit_se
from phs_torch.systems.suite import SUITE_CASES, get_suite_case

KINDS = ("se", "matern52", "matern72")


def whitened(C: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    """``|L^-1 e|^2 / N`` per component for covariances ``C (n, N, N)`` and errors ``e (n, N)``."""
    ev, V = torch.linalg.eigh(C)
    ev = ev.clamp_min(1e-9 * ev[:, -1:])
    return ((V.mT @ e.unsqueeze(-1)).squeeze(-1).pow(2) / ev).mean(-1)


def ratios(case, seed: int, kind: str) -> tuple[list[float], list[float], list[float]]:
    """Per (trajectory, component): the mean squared derivative error over the posterior variance, the
    whitened mean square, and the log marginal likelihood per point on all points."""
    out, white, lml = [], [], []
    for tr in case.training_data(seed):
        T = tr.t[-1] - tr.t[0]
        mu, sd = tr.x.mean(0), tr.x.std(0)
        s, y = (tr.t - tr.t[0]) / T, ((tr.x - mu) / sd).mT.contiguous()
        step = -(-s.numel() // _MAX_FIT_POINTS)
        p = _fit_se(s[::step], y[:, ::step], 100) if kind == "se" else _fit_matern(s[::step], y[:, ::step], 100, kind)
        with torch.no_grad():
            ell, sf2, s2, c = p.values()
            post = joint_posterior(kind, s, y, ell, sf2, s2, c)
            err = tr.dx_true.mT / (sd / T)[:, None] - post["dx"]
            var = post["Cdd"].diagonal(dim1=-2, dim2=-1)
            out += (err.pow(2) / var).mean(-1).tolist()
            white += whitened(post["Cdd"], err).tolist()
            lml += (-_component_nll(kind, p, s, y) / s.numel()).tolist()
    return out, white, lml


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=list(SUITE_CASES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("mean squared derivative error / posterior variance: median [min, max] over trajectories, components, "
          "seeds; median whitened mean square (w); log marginal likelihood per point (lml)")
    print(f"{'system':<12} " + " | ".join(f"{k:^44}" for k in KINDS))
    for name in args.systems:
        case = get_suite_case(name)
        cells = []
        for kind in KINDS:
            r, w, lml = [], [], []
            for seed in args.seeds:
                a, b, c = ratios(case, seed, kind)
                r, w, lml = r + a, w + b, lml + c
            v = torch.tensor(r)
            cells.append(f"{float(v.median()):6.2f} [{float(v.min()):5.2f}, {float(v.max()):6.2f}] w {float(torch.tensor(w).median()):8.3g} "
                         f"lml {sum(lml) / len(lml):5.2f}")
        print(f"{name:<12} " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
