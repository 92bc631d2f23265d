r"""Silverbox: does a linear input stage or an extra linear state in the model class lower the free-run error?

The previous study (``experiments/silverbox_refine.py``) found the free-run residual of the equation-error GP-PHS
partly predictable by linear filters of the input and of the model's own output. Here the candidate model classes
are fitted INSIDE the equation-error fit (the case study's recipe: windowed time-GP, M = 64, kinetic prior mean,
AR(2) equation error, collapsed bound, the first ``--rows`` training rows) and scored by free-run simulation:

a. a learned FIR input filter: the acceleration row is driven by :math:`\sum_{k=-a}^{L-1} g_k\, u(t - k\,\Delta t)`
   (``--fir a,L``: a leads and L lags of the recorded, standardised input, one learned entry of G each; linear in
   the gains, so the bound learns them like d and g). The simulation splines the lagged columns like the input.
b. an extra linear state fed by the velocity, :math:`\dot z_j = a_j (p - z_j)`, coupled back into the acceleration
   row, :math:`\dot p = \dots + c_j z_j` (``--poles a_1,a_2`` in 1/sample): a relaxation element (a Maxwell branch
   for :math:`c_j < 0`). In the equation-error fit z_j is the filtered smoothed velocity of the record (exact for
   the velocity linear between samples), so no latent state is estimated; its c_j is one more learned entry of G.
   The simulation integrates (q, p, z) together (RK4 written here: the library's models have no such state).
c. (``--gauss_newton``) candidate (a)'s gains, d and the scale of the GP part fitted by the SIMULATION error of
   the training rows instead: Gauss-Newton steps on the free-run residual of the training rows with
   forward-difference sensitivities (what a simulation-error fit of the same class can reach).

Settings are chosen on realisation 9 (outside the first 10,000 training rows: held out), the score is validation
realisation 10; both simulated from rest at their start and scored after their first 400 samples.

Run:  python experiments/silverbox_input.py --fir 0,1 2,8 2,16 0,32 --poles 0.05 0.2     (the table of docs/silverbox.md)
      python experiments/silverbox_input.py --fir --poles --gauss_newton 2,16     (c only: a slow loop of free runs)
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
import warnings

import numpy as np
import torch
from torch import Tensor

import silverbox as case
from silverbox_refine import TRANSIENT, free_run_states, rms_mv
from phs_torch import DiagonalDissipation, InputMatrix, PHSStructure, VariationalPHSModel, fit_collapsed
from phs_torch.data import PHSData
from phs_torch.dynamics import RecordedInput
from phs_torch.models import KineticEnergy, linear_start
from phs_torch.noise import RegressionNoise
from phs_torch.systems.silverbox import SilverboxData, load_silverbox
from phs_torch.training.refine import _PosteriorMeanDrift


def lagged_inputs(w: np.ndarray, lead: int, lags: int) -> np.ndarray:
    """``(T, lead + lags)``: ``w (T,)`` delayed by k = -lead .. lags - 1 samples, the end values held beyond it."""
    T = w.size
    index = np.clip(np.arange(T)[:, None] - np.arange(-lead, lags)[None, :], 0, T - 1)
    return w[index]


def filtered_velocity(p: np.ndarray, a: float, h: float) -> np.ndarray:
    r""":math:`\dot z = a (p - z)`, z_0 = p_0, sampled exactly for p linear between the samples (step h)."""
    r = math.exp(-a * h)
    c = (1.0 - r) / (a * h)
    z = np.empty_like(p)
    z[0] = p[0]
    for i in range(1, p.size):
        z[i] = r * z[i - 1] + p[i] - r * p[i - 1] - c * (p[i] - p[i - 1])
    return z


def fit_with_inputs(data: PHSData, columns: Tensor) -> tuple[VariationalPHSModel, RegressionNoise, float]:
    """The case study's fit with ``columns (N, K)`` as the inputs (every entry of G's acceleration row learned)."""
    K = columns.shape[1]
    widened = dataclasses.replace(data, u=columns)
    G0 = np.zeros((2, K))
    G0[1, 0] = 1.0
    structure = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]],
                             R=DiagonalDissipation(2, [0.0, 0.1], learnable=[False, True]),
                             G=InputMatrix(G0.tolist(), 2, learnable=[[False] * K, [True] * K]))
    noise = RegressionNoise(2, ar_rows=[1], ar_order=2)
    noise.initialize_from_residuals(linear_start(structure, widened))
    model = VariationalPHSModel.from_data(widened, structure, case.NUM_INDUCING, hamiltonian_mean=KineticEnergy(2, [1]),
                                          learn_inducing_locations=False)
    start = time.perf_counter()
    fit_collapsed(model, widened, regression_noise=noise, max_iter=200)
    return model, noise, time.perf_counter() - start


class Scorer:
    """Free runs of the records (training rows, realisation 9, realisation 10) from rest, in mV."""

    def __init__(self, sb: SilverboxData, data: PHSData, rows: int) -> None:
        self.sb, self.units = sb, data.units
        self.w = ((torch.as_tensor(sb.u) - self.units.input_offset[0]) / self.units.input_scale[0]).numpy()
        self.records = {"train": slice(0, rows)}
        for name, k in (("r9", 8), ("r10", 9)):
            r = sb.realisations[k]
            self.records[name] = slice(r.start, r.end)
        tau = self.units.time(torch.as_tensor(sb.t[:2] - sb.t[0]))
        self.h = float(tau[1] - tau[0])

    def _times(self, rows: slice) -> Tensor:
        t = torch.as_tensor(self.sb.t[rows])
        return self.units.time(t - t[0])

    def free_run(self, model: VariationalPHSModel, columns: np.ndarray, rows: slice, scale: float = 1.0) -> Tensor:
        """The posterior-mean model driven by the input ``columns (N_all, K)`` of the whole measurement (rows
        ``rows``), from its equilibrium at the first; ``scale`` multiplies the GP part of the field."""
        traj = free_run_states(model, self._times(rows), torch.as_tensor(columns[rows]), scale)
        return self.units.positions(traj)[:, 0]

    def free_run_with_state(self, model: VariationalPHSModel, poles: list[float], rows: slice) -> Tensor:
        """(q, p, z) integrated together (RK4, ``SUBSTEPS`` a sample): G's first column drives p by the input,
        the others couple z_j into p; :math:`\\dot z_j = a_j (p - z_j)` (``poles`` a_j per unit of model time)."""
        tau = self._times(rows)
        signal = RecordedInput(tau, torch.as_tensor(self.w[rows])[:, None])
        model.eval()
        G = model.structure.G.matrix().detach()
        a = torch.as_tensor(poles, dtype=torch.float64)
        drift = _PosteriorMeanDrift(model, model._pseudo_weights())
        x0 = case.equilibrium(model, torch.cat([signal(tau[0]), torch.zeros_like(a)]))
        x = torch.cat([x0, torch.zeros_like(a)])[None]  # at rest: z = p = 0

        def field(t: Tensor, x: Tensor) -> Tensor:
            xs, z = x[:, :2], x[:, 2:]
            dx = drift(xs) + signal(t)[None] @ G[:, :1].T + z @ G[:, 1:].T
            return torch.cat([dx, a * (xs[:, 1:2] - z)], -1)

        step = self.h / case.SUBSTEPS
        out = [x]
        with torch.no_grad():
            for i in range(tau.shape[0] - 1):
                for s in range(case.SUBSTEPS):
                    t = tau[i] + s * step
                    k1 = field(t, x)
                    k2 = field(t + step / 2, x + step / 2 * k1)
                    k3 = field(t + step / 2, x + step / 2 * k2)
                    k4 = field(t + step, x + step * k3)
                    x = x + step / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                out.append(x)
        return self.units.positions(torch.cat(out)[:, :2])[:, 0]

    def rmse(self, name: str, simulated: Tensor) -> float:
        measured = torch.as_tensor(self.sb.y[self.records[name]])
        return rms_mv((measured - simulated)[TRANSIENT:])


def gauss_newton(model: VariationalPHSModel, scorer: Scorer, columns: np.ndarray, steps: int = 2,
                 h: float = 1e-4) -> list[tuple[float, float, float]]:
    """Gauss-Newton steps of the training rows' free-run error in G's learned entries, d and the GP part's scale
    (forward differences); (training, r9, r10) RMSE after each."""
    params = [model.structure.G.entries.raw_learned, model.structure.R.entries.raw_learned]
    measured = torch.as_tensor(scorer.sb.y[scorer.records["train"]])
    scale, out = 1.0, []
    for _ in range(steps):
        base = scorer.free_run(model, columns, scorer.records["train"], scale)
        sensitivities = []
        for p in params:
            for i in range(p.numel()):
                with torch.no_grad():
                    p.view(-1)[i] += h
                sensitivities.append((scorer.free_run(model, columns, scorer.records["train"], scale) - base) / h)
                with torch.no_grad():
                    p.view(-1)[i] -= h
        sensitivities.append((scorer.free_run(model, columns, scorer.records["train"], scale + h) - base) / h)
        A = torch.stack(sensitivities, -1)[TRANSIENT:].numpy()
        delta = np.linalg.lstsq(A, (measured - base)[TRANSIENT:].numpy(), rcond=None)[0]
        k = 0
        with torch.no_grad():
            for p in params:
                p.view(-1).add_(torch.as_tensor(delta[k : k + p.numel()]))
                k += p.numel()
        scale += float(delta[-1])
        out.append(tuple(scorer.rmse(name, scorer.free_run(model, columns, scorer.records[name], scale))
                         for name in ("train", "r9", "r10")))
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rows", type=int, default=10000, help="training rows (the first ones)")
    parser.add_argument("--fir", nargs="*", default=["0,1", "2,8", "0,32"], help="'leads,lags' of the FIR input filter")
    parser.add_argument("--poles", nargs="*", default=["0.05", "0.2"],
                        help="'a1,a2' poles (1/sample) of extra states fed by the velocity")
    parser.add_argument("--gauss_newton", nargs="*", default=[],
                        help="'leads,lags' of the FIR input filters also fitted by the simulation error")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    sb = load_silverbox()
    data = case.train_data(sb, args.rows)
    scorer = Scorer(sb, data, args.rows)

    print("| input of the acceleration row (fitted by equation error) | learned entries | realisation 9 [mV] | "
          "validation 10 [mV] | fit [s] |\n|---|---|---|---|---|", flush=True)
    def fir_fit(spec: str) -> tuple[int, int, np.ndarray, VariationalPHSModel, float]:
        """The model fitted with the FIR input filter ``spec`` ("lead,lags"): lead, lags, its input columns, model, s."""
        lead, lags = (int(v) for v in spec.split(","))
        columns = lagged_inputs(scorer.w, lead, lags)
        model, _, seconds = fit_with_inputs(data, torch.as_tensor(columns[: args.rows]))
        return lead, lags, columns, model, seconds

    for spec in args.fir:
        lead, lags, columns, model, seconds = fir_fit(spec)
        r9, r10 = (scorer.rmse(n, scorer.free_run(model, columns, scorer.records[n])) for n in ("r9", "r10"))
        name = "g u(t)" if (lead, lags) == (0, 1) else f"FIR of u, lags {-lead}..{lags - 1}"
        print(f"| {name} | {lead + lags} | {r9:.3f} | {r10:.3f} | {seconds:.0f} |", flush=True)
    for spec in args.poles:
        poles = [float(v) / scorer.h for v in spec.split(",")]
        p = data.x[:, 1].numpy()
        states = np.stack([filtered_velocity(p, a, scorer.h) for a in poles], -1)
        model, _, seconds = fit_with_inputs(data, torch.cat([data.u, torch.as_tensor(states)], -1))
        r9, r10 = (scorer.rmse(n, scorer.free_run_with_state(model, poles, scorer.records[n])) for n in ("r9", "r10"))
        c = model.structure.G.matrix()[1, 1:].detach().numpy()
        print(f"| g u + extra state(s), poles {spec} / sample (c = {np.round(c, 4).tolist()}) | {1 + len(poles)} | "
              f"{r9:.3f} | {r10:.3f} | {seconds:.0f} |", flush=True)

    if args.gauss_newton:
        print("\n| FIR input filter, then its gains, d and the GP scale by the simulation error (Gauss-Newton) | "
              "step | training rows [mV] | realisation 9 [mV] | validation 10 [mV] |\n|---|---|---|---|---|", flush=True)
    for spec in args.gauss_newton:
        lead, lags, columns, model, _ = fir_fit(spec)
        before = tuple(scorer.rmse(n, scorer.free_run(model, columns, scorer.records[n])) for n in ("train", "r9", "r10"))
        for k, scores in enumerate([before] + gauss_newton(model, scorer, columns)):
            print(f"| lags {-lead}..{lags - 1} | {k} | " + " | ".join(f"{s:.3f}" for s in scores) + " |", flush=True)


if __name__ == "__main__":
    main()
