r"""Silverbox case study: a GP-PHS learned from measured positions, against least-squares baselines.

Data (:mod:`phs_torch.systems.silverbox`): the multisine measurement, training = realisations 1-9 with
their gaps (78,023 samples), validation = realisation 10, simulated from rest at its start with its
recorded input and scored after its first 400 samples (8,204 samples).

Recipe (the same as ``configs/silverbox.yaml``):

1. ``prepare_data(t, y, u=u, order=2, standardize=True)`` with the windowed time-GP (SE, hyperparameters
   on 4 segments of 800 samples, windows of 128 with overlap 64): states x = (q, p), derivatives
   (dq/dtau, dp/dtau) with their variances, in the standardised units of ``SecondOrderUnits``.
2. J = [[0, 1], [-1, 0]], R = diag(0, d), G = (0, g)^T with d, g learned; the prior mean of H is the
   kinetic energy p^2/2; an SE-ARD GP on H - p^2/2 with M = 64 k-means inducing values.
3. Noise: the time-GP variances (known) + a learned variance per row + AR(2) equation error on the
   acceleration row (:class:`phs_torch.noise.RegressionNoise`), started with d, g and the noise from the
   least-squares linear model (``linear_start``).
4. L-BFGS on the whitened collapsed bound over all training rows (``fit_collapsed(regression_noise=)``).

Evaluation: the posterior-mean model simulated (RK4, 4 steps per sample, cubic-spline input) from its
equilibrium at the first input sample; RMSE in mV; the 95 % band of 64 posterior Hamiltonians rolled
out with draws of the learned AR equation error as process noise: its coverage of the measured output and
its mean width; the learned potential V(y) with its posterior spread. Baselines on the same derivative
estimates: linear and cubic (Duffing) second-order models by OLS and by GLS with AR(2) equation error.

Run:  python experiments/silverbox.py            (all training rows, ~10 min on 2 cores)
      python experiments/silverbox.py --quick    (the first 20,000 training rows, 16 samples)
Figures: experiments/figures/silverbox_*.png; numbers: printed, and --json FILE.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
import warnings
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from phs_torch import (
    DiagonalDissipation,
    InputMatrix,
    PHSStructure,
    VariationalPHSModel,
    estimate_derivatives_windowed,
    fit_collapsed,
    prepare_data,
    sample_hamiltonians,
    sample_rollout,
)
from phs_torch.bands import quantiles
from phs_torch.data import PHSData
from phs_torch.dynamics import RecordedInput
from phs_torch.models import KineticEnergy, linear_start
from phs_torch.noise import RegressionNoise
from phs_torch.systems.silverbox import SilverboxData, load_silverbox

import silverbox_baselines as baselines

FIGURES = Path(__file__).resolve().parent / "figures"
SUBSTEPS = 4  # RK4 steps per sample interval
ESTIMATOR = dict(window=128, overlap=64, hyperparameter_points=800, hyperparameter_segments=4, min_noise=1e-10)
NUM_INDUCING = 64
AR_ORDER = 2


# ---------------------------------------------------------------------------------------------- training
def silverbox_structure() -> PHSStructure:
    """J = [[0, 1], [-1, 0]], R = diag(0, d), G = (0, g)^T; d and g learned (started by linear_start)."""
    return PHSStructure(
        2,
        J=[[0.0, 1.0], [-1.0, 0.0]],
        R=DiagonalDissipation(2, [0.0, 0.1], learnable=[False, True]),
        G=InputMatrix([[0.0], [1.0]], 2, learnable=[[False], [True]]),
    )


def train_data(sb: SilverboxData, rows: int | None = None) -> PHSData:
    arrays = sb.arrays("train")
    if rows is not None:
        arrays = {k: v[:rows] for k, v in arrays.items()}
    estimator = partial(estimate_derivatives_windowed, **ESTIMATOR)
    return prepare_data(arrays["t"], arrays["x"], u=arrays["u"], order=2, standardize=True, estimator=estimator,
                        noise_scale=1.0)


def fit_gpphs(data: PHSData, max_iter: int = 200) -> tuple[VariationalPHSModel, RegressionNoise, dict]:
    structure = silverbox_structure()
    residuals = linear_start(structure, data)
    noise = RegressionNoise(2, ar_rows=[1], ar_order=AR_ORDER)
    noise.initialize_from_residuals(residuals)
    model = VariationalPHSModel.from_data(data, structure, NUM_INDUCING, hamiltonian_mean=KineticEnergy(2, [1]),
                                          learn_inducing_locations=False)
    start = time.perf_counter()
    result = fit_collapsed(model, data, regression_noise=noise, max_iter=max_iter)
    info = {"train_seconds": time.perf_counter() - start, "evaluations": result.evaluations, "bound": -result.loss}
    return model, noise, info


# ---------------------------------------------------------------------------------------------- simulation
def equilibrium(model: VariationalPHSModel, u0: Tensor) -> Tensor:
    """The rest state (q*, 0) of the posterior-mean model at the standardised input ``u0 (1,)`` (Newton on q)."""
    structure = model.structure
    q = torch.zeros((), dtype=torch.float64)
    for _ in range(30):
        qq = q.clone().requires_grad_(True)
        x = torch.stack([qq, torch.zeros_like(qq)])[None]
        f = (model.drift(x) + structure.input_term(x, u0))[0, 1]
        (df,) = torch.autograd.grad(f, qq)
        q = (q - f.detach() / df).detach()
    return torch.stack([q, torch.zeros_like(q)])


def band_stats(samples_y: Tensor, measured: Tensor, level: float = 0.95) -> dict[str, float]:
    """Coverage of ``measured (T,)`` by the central ``level`` band of ``samples_y (T, S)`` and its mean width (mV)."""
    lo, hi = quantiles(samples_y, torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64), dim=1)
    inside = (measured >= lo) & (measured <= hi)
    return {"coverage": float(inside.double().mean()), "width_mV": float((hi - lo).mean() * 1e3)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="first 20,000 training rows, 16 samples")
    parser.add_argument("--samples", type=int, default=None, help="posterior Hamiltonians for the bands (64)")
    parser.add_argument("--iters", type=int, default=200, help="L-BFGS iterations")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", category=UserWarning)
    S = args.samples or (16 if args.quick else 64)
    out: dict = {"args": vars(args)}
    sb = load_silverbox()

    # derivatives, units
    t0 = time.perf_counter()
    data = train_data(sb, 20000 if args.quick else None)
    units = data.units
    hyp = data.estimate.hyperparameters[0]
    out["time_gp"] = {"seconds": time.perf_counter() - t0, "lengthscale_samples": float(hyp["lengthscale"][0] * sb.fs),
                      "noise_std_mV": float(hyp["noise"][0].sqrt() * 1e3), "rows": data.num_points}
    print("time-GP", out["time_gp"], flush=True)

    # validation input and times
    val, score = sb.validation, slice(sb.score.start - sb.validation.start, None)
    t_val = torch.as_tensor(sb.t[val] - sb.t[val][0])
    u_val, y_val = torch.as_tensor(sb.u[val]), torch.as_tensor(sb.y[val])
    rows: dict[str, dict] = {}

    # baselines on the same derivative estimates (data units)
    est = data.estimate
    Y, V, A, U = est.x_smooth[:, 0], est.dx[:, 0], est.dx[:, 1], torch.as_tensor(sb.u[: data.num_points])
    recorded = RecordedInput(t_val, u_val[:, None])
    for kind in ("linear", "cubic"):
        for fit, p in (("OLS", 0), ("GLS-AR(2)", AR_ORDER)):
            m = baselines.fit_polynomial(kind, Y, V, A, U, ar_order=p)
            sim = baselines.simulate(m.field(recorded), m.equilibrium(float(u_val[0])), t_val, SUBSTEPS)
            rows[f"{kind} LS, {fit}"] = {"rmse_mV": baselines.rmse_mv(sim[score, 0], y_val[score]),
                                         "rmse_whole_mV": baselines.rmse_mv(sim[:, 0], y_val)}
            print(f"{kind} {fit}: {rows[f'{kind} LS, {fit}']}", flush=True)

    # GP-PHS
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
    model, noise, info = fit_gpphs(data, args.iters)
    R, G = model.structure.dissipation(), model.structure.G.matrix()
    info.update(d_per_s=float(R[1, 1]) / units.time_scale, g=float(G[1, 0]), noise=noise.variances().tolist(),
                ar=noise.ar_coefficients()[0].tolist(), peak_rss_MB=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3,
                peak_rss_MB_before=rss0)
    print("GP-PHS fit", info, flush=True)
    tau = units.time(t_val)
    w = units.inputs(u_val[:, None])
    signal = RecordedInput(tau, w)
    step = {"method": "rk4", "options": {"step_size": float(tau[1] - tau[0]) / SUBSTEPS, "perturb": True}}
    x0 = equilibrium(model, w[0])
    t0 = time.perf_counter()
    traj = model.rollout(x0, tau, u=signal, **step)  # (T, 2)
    y_mean = units.positions(traj)[:, 0]
    rows["GP-PHS (M = 64, AR(2) noise)"] = {"rmse_mV": baselines.rmse_mv(y_mean[score], y_val[score]),
                                           "rmse_whole_mV": baselines.rmse_mv(y_mean, y_val),
                                           "rollout_seconds": time.perf_counter() - t0}
    print("GP-PHS", rows["GP-PHS (M = 64, AR(2) noise)"], flush=True)

    # bands: S posterior Hamiltonians, with and without draws of the learned equation error
    samples = sample_hamiltonians(model, S, seed=0)
    t0 = time.perf_counter()
    latent = sample_rollout(samples, x0, tau, u=signal, energy=None, **step)
    e = noise.sample(tau.shape[0], S, torch.Generator().manual_seed(1))
    e[..., 0] = 0.0  # dq/dtau = p is exact: only the acceleration row's AR equation error is process noise
    noisy = sample_rollout(samples, x0, tau, u=signal, energy=None, process_noise=e, **step)
    ys_latent = units.positions(latent.trajectories[:, :, 0])[..., 0]
    ys_noisy = units.positions(noisy.trajectories[:, :, 0])[..., 0]
    out["bands"] = {"samples": S, "seconds": time.perf_counter() - t0,
                    "H samples only": band_stats(ys_latent[score], y_val[score]),
                    "H samples + AR process noise": band_stats(ys_noisy[score], y_val[score])}
    print("bands", out["bands"], flush=True)

    # the learned potential V(y) - V(y*) per unit mass, with its posterior spread
    q = torch.linspace(float(data.x[:, 0].min()), float(data.x[:, 0].max()), 201, dtype=torch.float64)
    xg = torch.stack([q, torch.zeros_like(q)], -1)
    Hm = model.predict_hamiltonian(xg)
    i_min = int(Hm.argmin())
    Hs = sample_hamiltonians(model, 256, seed=2)(xg)  # (256, G)
    scale = units.energy_scale()
    V_mean = (Hm - Hm[i_min]) * scale
    V_std = (Hs - Hs[:, i_min : i_min + 1]).std(0) * scale
    yg = units.positions(xg)[:, 0]
    out["potential"] = {"y_min_mV": float(yg[i_min] * 1e3), "max_std": float(V_std.max()), "range": float(V_mean.max())}
    out["table"] = rows
    out["fit"] = info
    make_figures(yg, V_mean, V_std, t_val, y_val, y_mean, ys_noisy, score.start)
    print_table(rows, out["bands"])
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))


def print_table(rows: dict[str, dict], bands: dict) -> None:
    print("\n| model | RMSE [mV], validation after 400 samples | whole realisation |")
    print("|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['rmse_mV']:.3f} | {r['rmse_whole_mV']:.3f} |")
    for name in ("H samples only", "H samples + AR process noise"):
        b = bands[name]
        print(f"95 % band, {name}: coverage {100 * b['coverage']:.1f} %, mean width {b['width_mV']:.3f} mV")


def make_figures(yg: Tensor, V_mean: Tensor, V_std: Tensor, t: Tensor, y: Tensor, y_mean: Tensor, ys: Tensor,
                 score_start: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    FIGURES.mkdir(exist_ok=True)
    yg_mv, V, sd = (yg * 1e3).numpy(), V_mean.numpy(), V_std.numpy()
    quad = np.polyfit(yg_mv, V, 2)
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    ax[0].plot(yg_mv, V, label="GP-PHS posterior mean")
    ax[0].fill_between(yg_mv, V - 2 * sd, V + 2 * sd, alpha=0.3, label="+- 2 posterior std")
    ax[0].set_xlabel("position y [mV]")
    ax[0].set_ylabel("V(y) - V(y*) per unit mass [V$^2$/s$^2$]")
    ax[0].legend(fontsize=8)
    nonlinear = V - np.polyval(quad, yg_mv)
    ax[1].plot(yg_mv, nonlinear, label="V minus its best quadratic (the hardening spring)")
    ax[1].fill_between(yg_mv, nonlinear - 2 * sd, nonlinear + 2 * sd, alpha=0.3, label="+- 2 posterior std")
    ax[1].set_xlabel("position y [mV]")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(FIGURES / "silverbox_potential.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(11, 3.6))
    sel = slice(score_start, score_start + 600)
    lo, hi = quantiles(ys, torch.tensor([0.025, 0.975], dtype=torch.float64), dim=1)
    tt = t.numpy()[sel]
    ax.plot(tt, ((y - y_mean) * 1e3).numpy()[sel], lw=0.8, label="measured - GP-PHS mean")
    ax.fill_between(tt, ((lo - y_mean) * 1e3).numpy()[sel], ((hi - y_mean) * 1e3).numpy()[sel], alpha=0.3,
                    label="95 % band (posterior H + learned AR process noise)")
    ax.set_xlabel("time in the validation realisation [s]")
    ax.set_ylabel("[mV]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(FIGURES / "silverbox_validation.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
