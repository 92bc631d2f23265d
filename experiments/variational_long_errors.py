"""Why the sparse model's bands are too narrow on long trajectories: its error model and its drift posterior
against the truth, on one system of the generalisation suite made longer (the large-data suite).

The steps of ``identify(model="variational")`` (:mod:`phs_torch.training.identify`) run one by one, so that the
regression's rows and its banded errors-in-variables noise can be inspected; then, with the simulated system's
true vector field f and true derivatives, in standardised units:

* **the error model against the regression residual at the truth**, :math:`r_t = y_t - f(x_t)` (``y`` the
  regression targets at the rows' states): the ratio of the residual's variance to the error model's marginal
  variance, and per frequency band of the residual's Welch periodogram (segments of 256 samples) against the
  spectral density of the error model's mean autocovariance (the band's lags): below 1 the error model is
  conservative there;
* **the drift posterior against the truth** at the rows' states: RMS error of the posterior mean of
  :math:`(J - R)\\nabla H`, RMS posterior std, and their RMS ratio z (about 1 for a calibrated posterior);
* **is the error systematic?** q(v) set to its optimum (hyperparameters fixed) on the first and on the second
  half of every trajectory: the correlation of the two posterior means' errors (near 0 for errors from
  independent noise, near 1 for an error the data repeat);
* **its source**: the time-GP's smoothing bias, the estimator (hyperparameters fixed) applied to the noise-free
  states, of the smoothed states :math:`b_x` and of the derivatives :math:`b_d`, and the residual's,
  :math:`b = b_d - J_f b_x` to first order; the drift error q(v) gives on targets f + b alone (the bias part) and
  on the rest of the residual;
* **a plug-in bias correction** (twicing, Tukey 1977): the estimator applied to its own smoothed states,
  :math:`\\hat b = \\hat{\\dot x}[\\hat x] - \\hat{\\dot x}`, subtracted from the derivatives; the drift error
  and z with those targets;
* **the entries**: their Laplace standard deviations (the total collapsed bound's Hessian in the raw J/R
  parameters, carried to the entries by 400 draws), their z against the truth, and the shift the plug-in
  correction of the derivatives makes in them to first order (:math:`-H^{-1} g`, g the bound's gradient with the
  corrected targets);
* and q(v) widened by the last step of ``identify(model="variational")``
  (:func:`~phs_torch.training.identify.cover_smoothing_bias`): its mean widening of the drift's variance and z.

Run:  python experiments/variational_long_errors.py --system duffing --longer 20   [--threads 1]
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import torch
from torch import Tensor
from torch.utils.data import TensorDataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phs_torch.derivatives import estimate_derivatives_matern, estimate_with_error_model  # noqa: E402
from phs_torch.noise import BandedNoise  # noqa: E402
from phs_torch.systems.suite import SUITE_CASES, get_suite_case  # noqa: E402
from phs_torch.training.collapsed import collapsed_bound, set_optimal_variational_distribution  # noqa: E402
from phs_torch.training.identify import (  # noqa: E402
    _collapsed_from_two_starts,
    _stacked_inputs,
    _total_bound,
    cover_smoothing_bias,
)
from phs_torch.training.laplace import laplace_structure  # noqa: E402
from phs_torch.training.recipe import (  # noqa: E402
    coarse_fit,
    entry_values,
    standardised_problem,
    start_entries,
    variational_recipe_model,
)


def subset_noise(noise: BandedNoise, rows: Tensor, position: Tensor) -> BandedNoise:
    """The banded noise of contiguous runs of ``rows`` with their new ``position``: lags reaching before a run's
    first row are cut."""
    band = noise.band[rows].clone()
    lags = torch.arange(band.shape[1], device=band.device)
    return BandedNoise(band * (lags[None, :] <= position[:, None]).to(band)[..., None, None], position)


def drift_posterior(model, X: Tensor, y: Tensor, noise: BandedNoise, rows: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Posterior mean and variance ``(N, n)`` of the drift at ``X`` with q(v) at its optimum for the targets ``y``
    on ``rows`` (default all) and the model's hyperparameters."""
    with torch.no_grad():
        if rows is None:
            set_optimal_variational_distribution(model, X, y, banded_noise=noise)
        else:
            set_optimal_variational_distribution(model, X[rows], y[rows], banded_noise=noise)
        model.eval()
        mean, var = model._model_derivative(X, None, True)
    model.train()
    return mean, var


def rms(v: Tensor) -> list[float]:
    return [round(float(x), 5) for x in v.square().mean(0).sqrt()]


def corr(a: Tensor, b: Tensor) -> list[float]:
    return [round(float(torch.corrcoef(torch.stack([a[:, i], b[:, i]]))[0, 1]), 3) for i in range(a.shape[1])]


def _entries(case, structure) -> dict[str, float]:
    return {k: round(float(v), 5) for k, v in case.entries(structure).items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--system", default="duffing", choices=list(SUITE_CASES))
    parser.add_argument("--longer", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    case = get_suite_case(args.system)
    case = replace(case, training=[replace(s, t_end=s.t_end * args.longer) for s in case.training])
    trajs = case.training_data(args.seed)
    structure = case.make_structure()
    t, x = [tr.t for tr in trajs], [tr.x for tr in trajs]
    U = _stacked_inputs(t, None if trajs[0].u is None else [tr.u for tr in trajs], structure.m)
    began = time.perf_counter()
    # the steps of identify(model="variational") with its defaults
    estimate, joint = estimate_with_error_model(t, x, time_kernel="matern52", window=256)
    problem = standardised_problem(estimate, joint, U, structure, "errors_in_variables")
    prefit = start_entries(problem, structure)
    prefit_values, prefit_state = entry_values(structure), copy.deepcopy(structure.state_dict())
    print(f"{args.system} x{args.longer:g}: pre-fit entries {_entries(case, structure)}")
    state, jacobian, _ = coarse_fit(problem, structure, prefit.jacobian)
    print(f"  coarse exact fit's entries {_entries(case, structure)}")
    model, noise = variational_recipe_model(problem, structure, jacobian, state)
    U_rows = problem.U if problem.U is not None else problem.X.new_zeros(problem.num_points, 0)
    rows = TensorDataset(problem.X, problem.DX, U_rows, torch.zeros_like(problem.X))
    _collapsed_from_two_starts(model, structure, rows, noise, prefit_state, prefit_values, 3.0)
    print(f"{args.system} x{args.longer:g}: N = {problem.num_points}, band w = {noise.band.shape[1] - 1}, "
          f"entries {_entries(case, structure)} "
          f"(true {case.true_entries}), fitted in {time.perf_counter() - began:.0f} s")

    st, X, DX = problem.standardisation, problem.X, problem.DX
    with torch.no_grad():
        y = model.regression_targets(X, DX, problem.U)
        f_true = st.derivatives(case.system.derivative(st.data_states(X), None))
        DX_true = st.derivatives(torch.cat([tr.dx_true for tr in trajs]))
        residual = y - f_true
        S = noise.band.diagonal(dim1=-2, dim2=-1).mean(0)  # (w + 1, n): mean autocovariance per lag
        print("error model vs residual at the truth: variance ratio (residual / model)",
              [round(float(v), 3) for v in residual.square().mean(0) / S[0]])
        seg = 256
        parts = [r[: (len(r) // seg) * seg].reshape(-1, seg, r.shape[-1]) for r in estimate.split(residual) if len(r) >= seg]
        periodogram = (torch.fft.rfft(torch.cat(parts), dim=1).abs() ** 2).mean(0) / seg  # (F, n)
        freq = torch.fft.rfftfreq(seg, dtype=X.dtype)
        lags = torch.arange(1, S.shape[0], dtype=X.dtype)
        density = S[0] + 2 * (S[1:, None] * torch.cos(2 * math.pi * freq[None, :, None] * lags[:, None, None])).sum(0)
        for lo, hi in ((0.0, 1 / 16), (1 / 16, 1 / 8), (1 / 8, 0.51)):
            band_ = (freq >= lo) & (freq < hi)
            print(f"  periods {1 / hi if hi < 0.5 else 2:.0f}-{1 / lo if lo else math.inf:.0f} samples: periodogram / "
                  f"error model {[round(float(v), 2) for v in (periodogram[band_] / density[band_]).mean(0)]}")

    mean, var = drift_posterior(model, X, y, noise)
    error = mean - f_true
    print(f"drift posterior at the rows: error RMS {rms(error)}, posterior std RMS {rms(var.sqrt())}, "
          f"z RMS {rms(error / var.sqrt())}")

    position = noise.position
    lengths = torch.bincount(estimate.trajectory)
    half = (lengths // 2)[estimate.trajectory]
    first, second = torch.nonzero(position < half).reshape(-1), torch.nonzero(position >= half).reshape(-1)
    errors = []
    for name, idx, pos in (("first", first, position[first]), ("second", second, position[second] - half[second])):
        m, v = drift_posterior(model, X, y, subset_noise(noise, idx, pos), idx)
        errors.append(m - f_true)
        print(f"  {name} halves only: error RMS {rms(errors[-1])}, z RMS {rms(errors[-1] / v.sqrt())}")
    print(f"  correlation of the two halves' drift errors {corr(*errors)}")

    hyper = estimate.hyperparameters
    band = noise.band.shape[1] - 1
    clean, _ = estimate_derivatives_matern(t, [tr.x_true for tr in trajs], window=256, band=band, hyperparameters=hyper)
    X_true = st.states(torch.cat([tr.x_true for tr in trajs]))
    field = lambda z: st.derivatives(case.system.derivative(st.data_states(z), None))  # noqa: E731
    jacobian = torch.func.vmap(torch.func.jacrev(lambda z: field(z[None])[0]))(X_true)  # (N, n, n)
    bias_x, bias_d = st.states(clean.x_smooth) - X_true, st.derivatives(clean.dx) - DX_true
    bias = bias_d - (jacobian @ bias_x.unsqueeze(-1)).squeeze(-1)  # the residual's bias, to first order
    print(f"time-GP smoothing bias: of the states RMS {rms(bias_x)} (their error {rms(X - X_true)}), of the derivatives "
          f"{rms(bias_d)} (their error {rms(DX - DX_true)}), of the residual {rms(bias)} (its RMS {rms(residual)})")
    for name, r in (("the derivatives' bias", bias_d), ("the residual's bias", bias), ("the rest (residual - the derivatives' bias)", residual - bias_d)):
        m, _ = drift_posterior(model, X, f_true + r, noise)
        print(f"  targets f + {name}: drift error RMS {rms(m - f_true)}, correlation with the data's {corr(m - f_true, error)}")

    again, _ = estimate_derivatives_matern(estimate.split(estimate.t), estimate.split(estimate.x_smooth), window=256,
                                           band=band, hyperparameters=hyper)
    corrected = DX - st.derivatives(again.dx - estimate.dx)
    with torch.no_grad():
        yc = model.regression_targets(X, corrected, problem.U)
    m, v = drift_posterior(model, X, yc, noise)
    print(f"plug-in bias correction (twicing): derivative error RMS {rms(corrected - DX_true)}, drift error RMS "
          f"{rms(m - f_true)}, z RMS {rms((m - f_true) / v.sqrt())}; the factor of cover_smoothing_bias per component "
          f"{[round(float(k), 2) for k in 1 + (mean - m).square().sum(0) / var.sum(0)]}")

    # the entries: their Laplace std, and the shift the plug-in bias makes in them to first order
    # (-H^{-1} times the gradient of the total bound with the corrected targets, at the fitted raw parameters)
    drift_posterior(model, X, y, noise)
    posterior = laplace_structure(model, _total_bound(model, problem, noise))
    params = dict(model.structure.named_parameters())
    raw = [params[name] for name in posterior.names]
    with torch.enable_grad():
        loss = -collapsed_bound(model, X, model.regression_targets(X, corrected, problem.U), banded_noise=noise) * X.numel()
        gradient = torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, raw)])
    step = -(posterior.covariance @ gradient)
    fitted = _entries(case, structure)
    sizes = [p.numel() for p in raw]
    with torch.no_grad():
        for p, d in zip(raw, step.split(sizes)):
            p.add_(d.reshape(p.shape))
        shifted = _entries(case, structure)
        for p, d in zip(raw, step.split(sizes)):
            p.sub_(d.reshape(p.shape))
    stds = {}
    gen = torch.Generator().manual_seed(0)
    draws = posterior.mean + torch.randn(400, posterior.mean.numel(), generator=gen, dtype=X.dtype) @ torch.linalg.cholesky(posterior.covariance).T
    values = []
    with torch.no_grad():
        for draw in draws:
            for p, d in zip(raw, draw.split(sizes)):
                p.copy_(d.reshape(p.shape))
            values.append(_entries(case, structure))
        for p, d in zip(raw, posterior.mean.split(sizes)):
            p.copy_(d.reshape(p.shape))
    for k in fitted:
        stds[k] = float(torch.tensor([v[k] for v in values], dtype=X.dtype).std())
    print("entries: fitted, true, Laplace std (of 400 draws), z, first-order shift by the plug-in bias's correction")
    for k in fitted:
        true = case.true_entries[k]
        print(f"  {k}: {fitted[k]:.5g} (true {true:.5g}), std {stds[k]:.3g}, z {(fitted[k] - true) / max(stds[k], 1e-300):.2f}, "
              f"corrected {shifted[k]:.5g}")

    drift_posterior(model, X, y, noise)  # q(v) at its optimum again, then widened as identify does
    kappa = cover_smoothing_bias(model, problem, noise, "matern52", 256)
    model.eval()
    with torch.no_grad():
        m, v = model._model_derivative(X, None, True)
    print(f"q(v) widened by cover_smoothing_bias (identify's last step): kappa {kappa:.3g}, drift error RMS "
          f"{rms(m - f_true)}, z RMS {rms((m - f_true) / v.sqrt())}")


if __name__ == "__main__":
    main()
