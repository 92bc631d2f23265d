"""Can the data choose the prior of H outside the training region? The marginal likelihood of `identify`'s fit
with the GP alone against the GP plus polynomial basis functions of degree 2 and 4 (weight variances learned
per degree), per system of the generalisation suite.

The quartic basis is what lets duffing's and the loudspeaker's bands cover the states outside the training
region (docs/generalisation.md, "Outside the training region"), and what makes the pendulum's diverge; if the evidence
preferred it exactly where it helps, `identify` could choose it. Prints the final loss (negative log marginal
likelihood per row, lower is better) of each prior and the one the evidence picks.

    python experiments/basis_evidence.py --seeds 0 1 2      # ~4 min on 1 thread
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from generalisation import _inputs  # noqa: E402

from phs_torch.systems.suite import HELDOUT_CASES, SUITE_CASES, get_suite_case  # noqa: E402
from phs_torch.training import identify  # noqa: E402

PRIORS = {"GP": {}, "GP + degree 2": {"basis_degree": 2, "learn_basis_variance": True},
          "GP + degree 4": {"basis_degree": 4, "learn_basis_variance": True}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--systems", nargs="+", default=list(SUITE_CASES), choices=list(SUITE_CASES) + list(HELDOUT_CASES))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"{'system':<12} {'seed':>4}  " + "  ".join(f"{name:>14}" for name in PRIORS) + "  evidence picks")
    picks: dict[str, int] = {name: 0 for name in PRIORS}
    for system in args.systems:
        case = get_suite_case(system)
        for seed in args.seeds:
            trajs = case.training_data(seed)
            losses = {}
            for name, options in PRIORS.items():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    ident = identify([tr.t for tr in trajs], [tr.x for tr in trajs], case.make_structure(),
                                     u=_inputs(trajs), **options)
                losses[name] = float(ident.info["loss"])
            best = min(losses, key=losses.get)
            picks[best] += 1
            print(f"{system:<12} {seed:>4}  " + "  ".join(f"{v:>14.5f}" for v in losses.values()) + f"  {best}", flush=True)
    print("\nfits where the evidence picks each prior: " + ", ".join(f"{k} {v}" for k, v in picks.items()))


if __name__ == "__main__":
    main()
