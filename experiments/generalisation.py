"""Generalisation suite: GP-PHS identification on eight port-Hamiltonian systems nobody tuned for (and, with
``--heldout``, on three more added after the defaults were chosen).

For every system of :mod:`phs_torch.systems.suite`, noise seed and named *recipe* (how the library is
used: data preparation, noise model, identification, sampling), this fits a model and reports

* the worst relative error of the learnable J/R entries (over seeds), and how many seeds warned;
* the centred H RMSE relative to the std of the true H, on the (noise-free) training states
  ("inside") and on the states of the outside test trajectories ("outside");
* the trajectory error of the posterior-mean model: RMSE over time and components, each component
  divided by the std of the training states, inside and outside;
* the coverage of the true test trajectory by the posterior bands at nominal 50/80/90/95 % and the
  mean width of the 95 % band (in training-state stds), inside and outside;
* a plain exact GP-PHS reference (closed-form SE kernel, one learned i.i.d. noise, observed states
  as inputs, time-GP derivatives, torch L-BFGS; :func:`fit_plain`), which the library should never
  lose to on H RMSE and trajectory error.

Recipes:

* ``previous``: the paper path as the library defaults were before this suite: :func:`~phs_torch.prepare_data`
  (smoothed states, derivative variances inflated by the smoothing error's autocorrelation time),
  :meth:`ExactPHSModel.from_data`, :func:`~phs_torch.fit_exact` from the case's start
  (``start="given"``), bands from :func:`~phs_torch.sample_hamiltonians` (point J/R) rolled out with
  :func:`~phs_torch.sample_rollout`;
* ``previous-prefit``: the same with ``fit_exact``'s default now, the polynomial pre-fit start;
* ``plain``: the plain reference (also added by ``--plain``; no bands);
* ``identify``: ``phs_torch.training.identify`` with bands from ``phs_torch.bands.sample_identified``;
* ``fit``: ``phs-torch fit`` (the Lightning module of the one recipe, in this process) on the trajectories as an
  ``.npz``, its checkpoint read by ``phs_torch.load_identification`` and scored as ``identify``'s (the systems
  whose structure a spec describes: constant J, R, G);
* the lever study, ``identify`` with one lever switched: ``identify-se`` (SE time-GP instead of
  Matern-5/2), ``identify-m72`` (the smoother Matern-7/2 time-GP), ``identify-scale`` (the
  error model's covariance times a scale learned by the marginal likelihood), ``identify-cdd`` (derivative covariance without the errors-in-variables terms),
  ``identify-diag`` (marginal derivative variances only), ``identify-given`` (the case's start instead
  of the polynomial pre-fit), ``identify-noiter`` (the pre-fit's Jacobian in the noise),
  ``identify-point`` (bands with point J/R instead of their Laplace approximation);
* explicit polynomial basis functions of H (``identify(basis_degree=d)``, Rasmussen & Williams 2006,
  Sec. 2.7): ``identify-basis2`` and ``identify-basis4`` (vague weights, variance 1e4 in standardised
  units), ``identify-basis4-learned`` (one weight variance per degree, by the marginal likelihood);
* ``identify-hypermix``: ``identify`` with bands from a Laplace mixture over all hyperparameters
  (:mod:`hyper_mixture`: 8 draws of the kernel, noise and J/R parameters, 8 paths each);
* ``identify-variational``: ``identify(model="variational")``, the sparse model by the one recipe with the banded
  error model (``identify-variational-w4`` ... ``-w32``: its band fixed at 4, 8, 16 or 32 lags; ``--longer 20``
  makes every training trajectory 20 times longer, the large-data suite);
* ``identify-hm52``: a Matern-5/2 prior on H (``identify(hamiltonian_kernel="matern52")``; no bands: the
  library draws no Matern sample paths, :mod:`matern_features`).

For ``identify``'s recipes the tables also count the tests on which ``sample_identified`` warned that the band
rises above the training data's energies, and apply the coverage criterion to the tests without that warning
(each test's coverages are saved, ``coverage_tests_inside`` / ``_outside``).

    python experiments/generalisation.py --recipes previous --seeds 0 1 2 3 4 --plain --json out.json
    python experiments/generalisation.py --systems pendulum rlc --seeds 0 --samples 32
    python experiments/generalisation.py --recipes identify fit --seeds 0 1 2 3 4 --json fit.json   # Python vs CLI
    python experiments/generalisation.py --heldout --recipes identify previous-prefit --plain --json h.json
    python experiments/generalisation.py --merge a.json b.json      # tables from saved runs
    python experiments/generalisation.py --merge a.json b.json --markdown --recipes identify   # docs/generalisation.md
    python experiments/generalisation.py --merge a.json b.json --flags          # docs/extrapolation.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from phs_torch import (
    ExactPHSModel,
    estimate_derivatives,
    fit_exact,
    prepare_data,
    sample_hamiltonians,
    sample_rollout,
)
from phs_torch.bands import quantiles
from phs_torch.systems.suite import HELDOUT_CASES, SUITE_CASES, Case, get_suite_case

D64 = torch.float64
LEVELS = (0.5, 0.8, 0.9, 0.95)
MAX_H_POINTS = 600
NUM_FEATURES = 2048


# ---------------------------------------------------------------------------------------- fitted models
@dataclass
class Fitted:
    """What a recipe returns: learned entries, and predictions in the data's units."""

    entries: dict[str, float]
    hamiltonian: Callable[[Tensor], Tensor]  # x (M, n) -> posterior-mean H (M,)
    rollout: Callable[[Tensor, Tensor, object], Tensor]  # (x0 (n,), t (T,), u) -> (T, n)
    sample: Callable[[Tensor, Tensor, object, int, int], Tensor] | None  # (x0, t, u, S, seed) -> (T, S, n)
    seconds: float
    warnings: list[str] = field(default_factory=list)
    info: dict = field(default_factory=dict)


def _inputs(trajs) -> list[Tensor] | None:
    return None if trajs[0].u is None else [tr.u for tr in trajs]


def _entries(case: Case, structure) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in case.entries(structure).items()}


def _python_warnings(caught) -> list[str]:
    return [str(w.message) for w in caught if not issubclass(w.category, DeprecationWarning)]


def library_fitted(model: ExactPHSModel, case: Case, seconds: float, caught: list[str], info: dict | None = None) -> Fitted:
    """Wrap a fitted :class:`ExactPHSModel` (first-order data: the data's own units): predictions
    straight from the library; the posterior Hamiltonians are drawn once per (sample count, seed) and
    rolled out from every test state."""
    model.eval()
    cache: dict = {}

    def H(x: Tensor) -> Tensor:
        with torch.no_grad():
            return model.predict_hamiltonian(x)

    def roll(x0: Tensor, t: Tensor, u) -> Tensor:
        return model.rollout(x0, t, u, rtol=1e-6, atol=1e-8)

    def sample(x0: Tensor, t: Tensor, u, S: int, seed: int) -> Tensor:
        if (S, seed) not in cache:
            cache[(S, seed)] = sample_hamiltonians(model, S, seed=seed, num_features=NUM_FEATURES)
        bands = sample_rollout(cache[(S, seed)], x0, t, u, energy=None, rtol=1e-5, atol=1e-7)
        return bands.trajectories[:, :, 0]  # (T, S, B = 1, n) -> (T, S, n)

    return Fitted(_entries(case, model.structure), H, roll, sample, seconds, caught, dict(info or {}))


# ---------------------------------------------------------------------------------------- recipes
def recipe_previous(case: Case, trajs, seed: int, start: str = "given") -> Fitted:
    """The paper path: prepare_data (smoothed states, tau-inflated derivative variances),
    ExactPHSModel.from_data, one L-BFGS start from the case's start values (the former default of
    ``fit_exact``; ``start="prefit"``: from the polynomial pre-fit, ``fit_exact``'s default now), point
    J/R in sampling."""
    began = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data = prepare_data([tr.t for tr in trajs], [tr.x for tr in trajs], u=_inputs(trajs))
        model = ExactPHSModel.from_data(data, case.make_structure())
        fit = fit_exact(model, start=start)
    seconds = time.perf_counter() - began
    return library_fitted(model, case, seconds, _python_warnings(caught), {"evaluations": fit.evaluations, "loss": fit.loss})


def recipe_identify(case: Case, trajs, seed: int, options: dict | None = None, posterior: str | None = "auto",
                    bands: bool = True) -> Fitted:
    """``phs_torch.training.identify`` (the structure is learned in place; its entries are read from
    it afterwards) with bands from ``phs_torch.bands.sample_identified``; ``options`` switch one of its
    levers (keyword arguments of ``identify``), ``posterior`` the J/R treatment of the samples."""
    try:
        from phs_torch.training import identify
    except ImportError as err:
        raise RuntimeError("recipe 'identify' needs phs_torch.training.identify, which this checkout of phs_torch "
                           "does not have yet; run another recipe (e.g. --recipes previous)") from err
    sample_identified, skipped = None, "no sample paths for this recipe"
    if bands:
        try:
            from phs_torch.bands import sample_identified
        except ImportError:
            skipped = "phs_torch.bands.sample_identified is not in this checkout"
    structure = case.make_structure()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ident = identify([tr.t for tr in trajs], [tr.x for tr in trajs], structure, u=_inputs(trajs), **(options or {}))
    return identified_fitted(case, ident, structure, _python_warnings(caught), posterior, sample_identified, skipped)


def recipe_fit(case: Case, trajs, seed: int) -> Fitted:
    """``phs-torch fit`` (in this process): the exact model by the one recipe (``ExactPHSLightningModule``, the
    command's defaults) on the trajectories written to an ``.npz``, with the case's structure as a spec; its
    checkpoint read back by ``phs_torch.load_identification`` and scored as ``identify``'s (a structure that no
    spec describes, a state-dependent J or R, is Python's only: the case fails with that reason)."""
    import tempfile

    import numpy as np

    from phs_torch.bands import sample_identified
    from phs_torch.cli import run
    from phs_torch.lightning import load_identification
    from phs_torch.structure import structure_spec
    from phs_torch.trajectories import write_trajectory_file

    spec = structure_spec(case.make_structure())  # (ValueError for a state-dependent structure)
    arrays = {"t": np.concatenate([tr.t.numpy() for tr in trajs]), "x": np.concatenate([tr.x.numpy() for tr in trajs]),
              "trajectory": np.concatenate([np.full(len(tr.t), k) for k, tr in enumerate(trajs)])}
    if trajs[0].u is not None:
        arrays["u"] = np.concatenate([tr.u.numpy() for tr in trajs])
    began = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        path = write_trajectory_file(Path(tmp) / f"{case.name}.npz", arrays)
        run(["fit", "--model", "phs_torch.lightning.ExactPHSLightningModule", "--model.init_args.structure",
             json.dumps(spec), "--data.path", str(path), "--trainer.max_epochs", "1", "--trainer.enable_progress_bar",
             "false", "--trainer.logger.init_args.save_dir", tmp, "--run_name", "suite", "--num_threads",
             str(torch.get_num_threads())])
        ident = load_identification(Path(tmp) / "suite" / "version_0" / "checkpoints" / "suite.ckpt")
    fitted = identified_fitted(case, ident, ident.structure, _python_warnings(caught), "auto", sample_identified, "")
    fitted.seconds = time.perf_counter() - began  # (the command's whole run: data, derivatives, fit, checkpoint)
    return fitted


def identified_fitted(case: Case, ident, structure, python: list[str], posterior: str | None, sample_identified,
                      skipped: str) -> Fitted:
    """An :class:`~phs_torch.training.Identification` (its learned ``structure``) as a :class:`Fitted`."""
    info: dict = {}
    if python:
        info["python_warnings"] = python
    if sample_identified is None:
        info["bands"] = f"skipped: {skipped}"

    def H(x: Tensor) -> Tensor:
        with torch.no_grad():
            return ident.hamiltonian(x)

    def roll(x0: Tensor, t: Tensor, u) -> Tensor:
        with torch.no_grad():
            return ident.rollout(x0, t, u=u)

    def sample(x0: Tensor, t: Tensor, u, S: int, seed: int) -> Tensor:
        with torch.no_grad():
            return sample_identified(ident, x0, t, u, num_samples=S, seed=seed, structure_posterior=posterior)

    entries = _entries(case, structure)
    try:  # the Laplace standard error of each learned entry, matched to the case's names by |value| (K = -J[2,1])
        se = {round(abs(v), 12): e for v, e in ident.entry_standard_errors().values()}
        info["entry_se"] = {k: se[round(abs(v), 12)] for k, v in entries.items() if round(abs(v), 12) in se}
    except ValueError as err:
        info["entry_se_error"] = str(err)
    info["identification"] = ident  # for recipes that sample otherwise (dropped before the results are saved)
    return Fitted(entries, H, roll, None if sample_identified is None else sample, float(ident.seconds),
                  list(ident.warnings), info)


def recipe_identify_hypermix(case: Case, trajs, seed: int) -> Fitted:
    """``identify`` with bands from a Laplace mixture over all hyperparameters (:mod:`hyper_mixture`)."""
    from hyper_mixture import mixture_samples

    from phs_torch.bands import sample_rollout

    fitted = recipe_identify(case, trajs, seed)
    ident = fitted.info.pop("identification")
    cache = {}

    def sample(x0: Tensor, t: Tensor, u, S: int, seed: int) -> Tensor:
        if (S, seed) not in cache:
            cache[(S, seed)] = mixture_samples(ident.model, S, seed=seed, num_features=NUM_FEATURES)
        out = [sample_rollout(paths, x0, t, u, energy=None, rtol=1e-5, atol=1e-7).trajectories[:, :, 0]
               for paths in cache[(S, seed)]]  # (the samples keep the model's units transform: data units)
        return torch.cat(out, 1)

    fitted.sample = sample
    return fitted


def recipe_plain(case: Case, trajs, seed: int) -> Fitted:
    """The plain exact GP-PHS reference (:func:`fit_plain`)."""
    return fit_plain(case, trajs)


RECIPES: dict[str, Callable[[Case, list, int], Fitted]] = {
    "previous": recipe_previous,
    "plain": recipe_plain,
    "previous-prefit": lambda c, tr, s: recipe_previous(c, tr, s, start="prefit"),
    "identify": recipe_identify,
    "fit": recipe_fit,  # phs-torch fit (Lightning), the one recipe's command
    # the levers of identify, one switched off at a time (the lever study of docs/generalisation.md)
    "identify-se": lambda c, tr, s: recipe_identify(c, tr, s, {"time_kernel": "se"}),
    "identify-variational": lambda c, tr, s: recipe_identify(c, tr, s, {"model": "variational"}),
    **{f"identify-variational-w{w}": (lambda w: lambda c, tr, s: recipe_identify(c, tr, s, {"model": "variational", "band": w}))(w)
       for w in (4, 8, 16, 32)},
    "identify-cdd": lambda c, tr, s: recipe_identify(c, tr, s, {"noise": "derivatives"}),
    "identify-diag": lambda c, tr, s: recipe_identify(c, tr, s, {"noise": "diagonal"}),
    "identify-given": lambda c, tr, s: recipe_identify(c, tr, s, {"start": "given"}),
    "identify-noiter": lambda c, tr, s: recipe_identify(c, tr, s, {"iterate": False}),
    "identify-point": lambda c, tr, s: recipe_identify(c, tr, s, posterior=None),
    "identify-scale": lambda c, tr, s: recipe_identify(c, tr, s, {"noise_scale": "learned"}),
    "identify-m72": lambda c, tr, s: recipe_identify(c, tr, s, {"time_kernel": "matern72"}),
    # a Matern-5/2 prior on H: fit and posterior mean only (the library draws no Matern sample paths)
    "identify-hm52": lambda c, tr, s: recipe_identify(c, tr, s, {"hamiltonian_kernel": "matern52"}, bands=False),
    "identify-hypermix": recipe_identify_hypermix,
    # explicit polynomial basis functions of H (vague weights; learned weight variances per degree)
    "identify-basis2": lambda c, tr, s: recipe_identify(c, tr, s, {"basis_degree": 2}),
    "identify-basis4": lambda c, tr, s: recipe_identify(c, tr, s, {"basis_degree": 4}),
    "identify-basis4-learned": lambda c, tr, s: recipe_identify(c, tr, s, {"basis_degree": 4, "basis_variance": 1.0,
                                                                            "learn_basis_variance": True}),
}


# ---------------------------------------------------------------------------------------- plain reference
def _se_phs_blocks(xa: Tensor, xb: Tensor, Aa: Tensor, Ab: Tensor, sf2: Tensor, inv_l2: Tensor) -> Tensor:
    """k_phs blocks (Na, Nb, n, n) = k (A_a L A_b^T - (A_a r)(A_b r)^T), A per point (N, n, n)."""
    d = xa[:, None, :] - xb[None, :, :]
    k = sf2 * torch.exp(-0.5 * (d.pow(2) * inv_l2).sum(-1))
    r = d * inv_l2
    Ar_a = torch.einsum("aij,abj->abi", Aa, r)
    Ar_b = torch.einsum("bij,abj->abi", Ab, r)
    P = torch.einsum("aij,j,bkj->abik", Aa, inv_l2, Ab)
    return k[..., None, None] * (P - Ar_a.unsqueeze(-1) * Ar_b.unsqueeze(-2))


def fit_plain(case: Case, trajs, max_iter: int = 200) -> Fitted:
    """Plain exact GP-PHS (the reference, ~100 lines): time-GP derivatives, *observed* states as inputs,
    closed-form SE kernel, one learned i.i.d. noise, J/R entries and GP hyperparameters by torch
    L-BFGS on the exact marginal likelihood, one start (lengthscales = state std, signal variance
    matched to the targets, noise 1 % of their variance)."""
    start = time.perf_counter()
    est = estimate_derivatives([tr.t for tr in trajs], [tr.x for tr in trajs])
    X = est.x  # observed states
    U = None if trajs[0].u is None else torch.cat([tr.u for tr in trajs])
    structure = case.make_structure()
    n, N = case.n, X.shape[0]
    with torch.no_grad():
        Y = est.dx - structure.input_term(X, U)
    y = Y.reshape(-1)
    log_l = torch.log(X.std(0)).clone().requires_grad_(True)

    def A_of(x: Tensor) -> Tensor:
        A = structure.interconnection(None if structure.is_constant else x)
        return A.expand(x.shape[0], n, n) if A.dim() == 2 else A

    with torch.no_grad():
        A0 = A_of(X[:64]).mean(0)
        gain = (A0 @ torch.diag(X.std(0).pow(-2)) @ A0.T).diagonal().mean()
        tv = Y.var(0).mean()
    log_sf2 = torch.log(tv / gain).clone().requires_grad_(True)
    log_sn2 = torch.log(1e-2 * tv).clone().requires_grad_(True)
    params = [log_l, log_sf2, log_sn2] + [p for p in structure.parameters() if p.requires_grad]
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=max_iter, max_eval=int(1.25 * max_iter), tolerance_grad=1e-9,
                            tolerance_change=1e-9, history_size=50, line_search_fn="strong_wolfe")
    eye = torch.eye(N * n, dtype=D64)

    def nll() -> Tensor:
        A = A_of(X)
        K = _se_phs_blocks(X, X, A, A, log_sf2.exp(), torch.exp(-2 * log_l)).transpose(1, 2).reshape(N * n, N * n)
        L = psd_safe_cholesky(K + log_sn2.exp() * eye)
        alpha = torch.cholesky_solve(y.unsqueeze(-1), L)
        return (0.5 * (y @ alpha.squeeze(-1)) + L.diagonal().log().sum()) / (N * n)

    def closure() -> Tensor:
        opt.zero_grad()
        loss = nll()
        loss.backward()
        return loss

    try:
        opt.step(closure)
    except (torch.linalg.LinAlgError, RuntimeError):  # a failed line-search step: keep the last iterate
        pass
    with torch.no_grad():
        A = A_of(X)
        sf2, inv_l2 = log_sf2.exp(), torch.exp(-2 * log_l)
        K = _se_phs_blocks(X, X, A, A, sf2, inv_l2).transpose(1, 2).reshape(N * n, N * n)
        L = psd_safe_cholesky(K + log_sn2.exp() * eye)
        alpha = torch.cholesky_solve(y.unsqueeze(-1), L).squeeze(-1).view(N, n)
        c = torch.einsum("bji,bj->bi", A, alpha)  # A_b^T alpha_b  (N, n)
    seconds = time.perf_counter() - start

    def H(x: Tensor) -> Tensor:
        with torch.no_grad():
            d = x[:, None, :] - X[None]
            k = sf2 * torch.exp(-0.5 * (d.pow(2) * inv_l2).sum(-1))
            return (k * ((d * inv_l2) * c).sum(-1)).sum(-1)  # cov(H(x), f_b) = k r^T A_b^T

    def grad_H(x: Tensor) -> Tensor:
        d = x[:, None, :] - X[None]
        k = sf2 * torch.exp(-0.5 * (d.pow(2) * inv_l2).sum(-1))
        r = d * inv_l2
        return (k.unsqueeze(-1) * (inv_l2 * c - r * (r * c).sum(-1, keepdim=True))).sum(1)

    def field(u):
        def f(t: Tensor, x: Tensor) -> Tensor:
            xb = x.reshape(-1, n)
            A = A_of(xb)
            out = torch.einsum("bij,bj->bi", A, grad_H(xb))
            if u is not None:
                out = out + structure.input_term(xb, u(t).reshape(-1))
            return out.reshape(x.shape)
        return f

    def roll(x0: Tensor, t: Tensor, u) -> Tensor:
        from torchdiffeq import odeint
        with torch.no_grad():
            return odeint(field(u), x0.clone(), t, rtol=1e-6, atol=1e-8)

    entries = {k: float(v.detach()) for k, v in case.entries(structure).items()}
    return Fitted(entries, H, roll, None, seconds)


# ---------------------------------------------------------------------------------------- evaluation
def centred_rel_rmse(pred: Tensor, true: Tensor) -> float:
    err = (pred - pred.mean()) - (true - true.mean())
    return float(err.pow(2).mean().sqrt() / true.std())


#: how the band edges are read off the S sampled trajectories: "weibull" (the library's
#: :func:`phs_torch.bands.quantiles`, positions p (S + 1): a band whose expected coverage equals its level) or
#: "linear" (torch.quantile, positions 1 + p (S - 1): the estimator of the runs before the library moved to
#: the former; with S = 64 it covers 92.1 % at a nominal 95 % even for an exact posterior)
QUANTILE_METHOD = "weibull"


def quantile_bands(traj: Tensor, levels=LEVELS) -> tuple[Tensor, Tensor]:
    lv = torch.tensor(levels, dtype=D64)
    p = torch.cat([(1 - lv) / 2, (1 + lv) / 2])
    q = quantiles(traj, p, dim=1) if QUANTILE_METHOD == "weibull" else torch.quantile(traj, p, dim=1)  # (2L, T, n)
    return q[: len(levels)], q[len(levels):]


def evaluate(case: Case, fitted: Fitted, samples: int, seed: int, cache: dict) -> dict:
    """All metrics of one fitted model (see the module doc)."""
    scale = cache["state_std"]
    info = {k: v for k, v in fitted.info.items() if k != "identification"}
    out: dict = {"entries": fitted.entries, "seconds": fitted.seconds, "warnings": fitted.warnings, "info": info}
    out["entry_errors"] = {k: abs(v - case.true_entries[k]) / abs(case.true_entries[k]) for k, v in fitted.entries.items()}
    se = info.get("entry_se", {})
    out["entry_z"] = {k: abs(v - case.true_entries[k]) / se[k] for k, v in fitted.entries.items() if se.get(k, 0) > 0}
    t = case.test_times()
    for where in ("inside", "outside"):
        pts = cache[f"H_points_{where}"]
        out[f"H_rel_rmse_{where}"] = centred_rel_rmse(fitted.hamiltonian(pts), case.system.hamiltonian(pts))
        traj_err, cover, width = [], {lv: [] for lv in LEVELS}, []
        for b, test in enumerate(case.tests(where)):
            truth = cache[f"truth_{where}"][b]
            try:
                mean = fitted.rollout(test.x0, t, test.u)
                e = ((mean - truth) / scale).pow(2).mean()
                traj_err.append(float(e.sqrt()) if torch.isfinite(e) else float("inf"))
            except Exception:  # noqa: BLE001  (a diverging rollout)
                traj_err.append(float("inf"))
            if fitted.sample is not None and samples > 0:
                try:
                    with warnings.catch_warnings(record=True) as caught:
                        warnings.simplefilter("always")
                        paths = fitted.sample(test.x0, t, test.u, samples, 10_000 + seed)
                    if "identification" in fitted.info:  # sample_identified's warning (the other recipes have none)
                        flagged = any("energies above the training data" in str(w.message) for w in caught)
                        out.setdefault(f"energy_warnings_{where}", []).append(flagged)
                        median = paths.nanmedian(1).values  # (T, n): what the library's flags look at
                        if bool(torch.isfinite(median).all()):
                            model = fitted.info["identification"].model
                            out.setdefault(f"flag_energy_{where}", []).append(float(model.relative_energy(median).max()))
                            out.setdefault(f"flag_distance_{where}", []).append(float(model.training_distance(median).max()))
                    lo, hi = quantile_bands(paths)
                    inside = (truth >= lo) & (truth <= hi)  # (L, T, n)
                    for i, lv in enumerate(LEVELS):
                        cover[lv].append(float(inside[i].to(D64).mean()))
                    out.setdefault(f"coverage_tests_{where}", []).append([float(inside[i].to(D64).mean()) for i in range(len(LEVELS))])
                    width.append(float(((hi[-1] - lo[-1]) / scale).mean()))
                except Exception as err:  # noqa: BLE001  (e.g. a sample whose trajectory diverges): scored as no coverage
                    out.setdefault("errors", []).append(f"sampling {where} {b}: {err!r}")
                    for lv in LEVELS:
                        cover[lv].append(0.0)
                    width.append(float("inf"))
        out[f"traj_nrmse_{where}"] = sum(traj_err) / len(traj_err)
        if width:
            out[f"coverage_{where}"] = {f"{lv:g}": sum(c) / len(c) for lv, c in cover.items()}
            out[f"width95_{where}"] = sum(width) / len(width)
    return out


def case_cache(case: Case) -> dict:
    clean = torch.cat([tr.x_true for tr in case.clean_training()])
    gen = torch.Generator().manual_seed(0)
    idx = torch.randperm(clean.shape[0], generator=gen)[:MAX_H_POINTS]
    cache = {"state_std": clean.std(0), "H_points_inside": clean[idx]}
    for where in ("inside", "outside"):
        cache[f"truth_{where}"] = [case.test_truth(test) for test in case.tests(where)]
    out_pts = torch.cat(cache["truth_outside"])
    idx = torch.randperm(out_pts.shape[0], generator=gen)[:MAX_H_POINTS]
    cache["H_points_outside"] = out_pts[idx]
    return cache


# ---------------------------------------------------------------------------------------- tables
def _mean(values: list[float]) -> float:
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else float("nan")


def coverage_criteria(rows: list[list[dict]], where: str) -> tuple[list[bool], list[bool]]:
    """Per system (``rows``: the runs of each system): whether it meets the 95 % criterion (mean coverage in
    [90, 98] %, no seed below 80 %) and whether it also has the 50 / 80 / 90 % levels within 7 points."""
    ok, levels = [], []
    for runs in rows:
        mean = _mean([r[f"coverage_{where}"]["0.95"] for r in runs])
        ok.append(0.9 <= mean <= 0.98 and min(r[f"coverage_{where}"]["0.95"] for r in runs) >= 0.8)
        levels.append(ok[-1] and all(abs(_mean([r[f"coverage_{where}"][f"{lv:g}"] for r in runs]) - lv) <= 0.07
                                     for lv in LEVELS[:-1]))
    return ok, levels


def summarise(results: dict, recipes: list[str]) -> None:
    systems = list(results)
    print("\n=== identification: worst relative entry error over seeds (entry), entries at a bound / warned")
    for name in systems:
        line = f"{name:<12}"
        for rec in recipes:
            runs = results[name].get(rec, [])
            if not runs:
                continue
            worst, which = 0.0, ""
            for run in runs:
                for k, e in run["entry_errors"].items():
                    if e > worst:
                        worst, which = e, k
            nwarn = sum(1 for run in runs if run["warnings"])
            line += f" | {rec}: {100 * worst:6.1f}% ({which}) warn {nwarn}/{len(runs)}"
            zs = [z for run in runs for z in run.get("entry_z", {}).values()]
            if zs:
                line += f" |err|/se max {max(zs):.1f}, <= 2 in {sum(z <= 2 for z in zs)}/{len(zs)}"
        print(line)
    for where in ("inside", "outside"):
        print(f"\n=== {where}: H rel RMSE | traj nRMSE | coverage 50/80/90/95 | width95 (means over seeds; min 95 % cov over seeds)")
        for name in systems:
            for rec in recipes + ["plain"]:
                runs = results[name].get(rec, [])
                if not runs:
                    continue
                h = _mean([r[f"H_rel_rmse_{where}"] for r in runs])
                tr = _mean([r[f"traj_nrmse_{where}"] for r in runs])
                line = f"{name:<12} {rec:<22} H {h:6.3f} traj {tr:7.3f}"
                if f"coverage_{where}" in runs[0]:
                    cov = [_mean([r[f"coverage_{where}"][f"{lv:g}"] for r in runs]) for lv in LEVELS]
                    mn = min(r[f"coverage_{where}"]["0.95"] for r in runs)
                    line += " cov " + "/".join(f"{100 * c:4.0f}" for c in cov) + f" (min {100 * mn:3.0f})"
                    line += f" w95 {_mean([r[f'width95_{where}'] for r in runs]):6.3f}"
                line += f"  fit {_mean([r['seconds'] for r in runs]):5.1f}s"
                flags = [f for r in runs for f in r.get(f"energy_warnings_{where}", [])]
                if flags:  # sample_identified's warning that the band reaches energies above the training data's
                    line += f"  energy warning {sum(flags)}/{len(flags)} tests"
                print(line)
    print("\n=== overall per recipe (mean over systems of the seed means): cov inside / outside at 95 %, "
          "systems with mean 95 % cov in [90, 98] and no seed < 80 %")
    for rec in recipes:
        rows = [results[name][rec] for name in systems if results[name].get(rec)]
        if not rows or "coverage_inside" not in rows[0][0]:
            continue
        for where in ("inside", "outside"):
            means = [_mean([r[f"coverage_{where}"]["0.95"] for r in runs]) for runs in rows]
            ok, levels = coverage_criteria(rows, where)
            print(f"{rec:<22} {where:<8} mean {100 * _mean(means):5.1f}  ok {sum(ok)}/{len(rows)}, also 50/80/90 % "
                  f"within 7 points: {sum(levels)}/{len(rows)}")


def unflagged(runs: list[dict], where: str) -> tuple[int, int, list[float] | None, list[float]]:
    """The tests on which ``sample_identified`` did not warn that the band leaves the training energies: their
    number, the number of tests, the mean coverage per level over them (None without any), and per seed with
    any the mean 95 % coverage over them (runs saved before per-test coverages were kept: (0, 0, None, []))."""
    kept, total, seeds = [], 0, []
    for r in runs:
        flags, covs = r.get(f"energy_warnings_{where}"), r.get(f"coverage_tests_{where}")
        if not flags or not covs or len(flags) != len(covs):
            return 0, 0, None, []
        mine = [c for flagged, c in zip(flags, covs) if not flagged]
        total += len(flags)
        kept += mine
        if mine:
            seeds.append(_mean([c[-1] for c in mine]))
    mean = [_mean([c[i] for c in kept]) for i in range(len(LEVELS))] if kept else None
    return len(kept), total, mean, seeds


def summarise_unflagged(results: dict, recipes: list[str]) -> None:
    """The coverage criterion restricted to the tests without the energy warning (per system: mean 95 % coverage
    in [90, 98] %, no seed's mean below 80 %; in brackets also 50 / 80 / 90 % within 7 points)."""
    for rec in recipes:
        lines = []
        for where in ("inside", "outside"):
            ok = levels = systems = 0
            for name in results:
                runs = results[name].get(rec, [])
                k, total, mean, seeds = unflagged(runs, where)
                if mean is None:
                    continue
                systems += 1
                good = 0.9 <= mean[-1] <= 0.98 and min(seeds) >= 0.8
                ok += good
                levels += good and all(abs(m - lv) <= 0.07 for m, lv in zip(mean[:-1], LEVELS[:-1]))
                lines.append(f"{name:<12} {where:<8} {k:3d}/{total:<3d} tests unflagged  cov "
                             + "/".join(f"{100 * m:4.0f}" for m in mean) + f" (min seed {100 * min(seeds):3.0f})"
                             + ("  ok" if good else ""))
            if systems:
                lines.append(f"{'':<12} {where:<8} ok {ok}/{systems} systems with unflagged tests ({levels} at all levels)")
        if lines:
            print(f"\n=== {rec}: coverage over the tests without the energy warning")
            print("\n".join(lines))


def markdown(results: dict, recipes: list[str]) -> None:
    """The tables of docs/generalisation.md: per system the main recipe against ``previous`` and ``plain``; per recipe the
    means over the systems (coverage, errors relative to plain, the worst identification error)."""
    main_recipe = recipes[0]
    print("| system | n, m | recipe | worst entry error | H rel RMSE in / out | traj nRMSE in / out | "
          "95 % coverage in / out (min) | H, traj vs plain (in) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, recs in results.items():
        case = get_suite_case(name)
        plain = recs.get("plain", [])
        for rec in [main_recipe, "previous-prefit", "previous", "plain"]:
            runs = recs.get(rec, [])
            if not runs:
                continue
            worst = max((e for r in runs for e in r["entry_errors"].values()), default=0.0)
            h = [_mean([r[f"H_rel_rmse_{w}"] for r in runs]) for w in ("inside", "outside")]
            tr = [_mean([r[f"traj_nrmse_{w}"] for r in runs]) for w in ("inside", "outside")]
            cov = ""
            if "coverage_inside" in runs[0]:
                cov = " / ".join(f"{100 * _mean([r[f'coverage_{w}']['0.95'] for r in runs]):.0f} "
                                 f"({100 * min(r[f'coverage_{w}']['0.95'] for r in runs):.0f})" for w in ("inside", "outside"))
            ratio = ""
            if plain and rec != "plain":
                hp, tp = (_mean([r[k] for r in plain]) for k in ("H_rel_rmse_inside", "traj_nrmse_inside"))
                ratio = f"{h[0] / hp:.2f}, {tr[0] / tp:.2f}"
            label = f"**{name}**" if rec == main_recipe else ""
            size = f"{case.n}, {case.m}" if rec == main_recipe else ""
            print(f"| {label} | {size} | {rec} | {100 * worst:.1f} % | {h[0]:.3f} / {h[1]:.3f} | {tr[0]:.3f} / {tr[1]:.3f} "
                  f"| {cov} | {ratio} |")
    print("\n| recipe | coverage inside 50 / 80 / 90 / 95 % | outside 50 / 80 / 90 / 95 % | systems ok in / out "
          "(95 %: mean in 90-98, no seed < 80; in brackets also 50 / 80 / 90 % within 7 points) "
          "| H rel RMSE in (mean) | traj nRMSE in (mean) | worst entry error |")
    print("|---|---|---|---|---|---|---|")
    for rec in recipes:
        rows = [results[name][rec] for name in results if results[name].get(rec)]
        if not rows or "coverage_inside" not in rows[0][0]:
            continue
        cells, oks = [], []
        for where in ("inside", "outside"):
            cells.append(" / ".join(f"{100 * _mean([_mean([r[f'coverage_{where}'][f'{lv:g}'] for r in runs]) for runs in rows]):.0f}"
                                    for lv in LEVELS))
            ok, levels = coverage_criteria(rows, where)
            oks.append(f"{sum(ok)} ({sum(levels)})")
        h = _mean([_mean([r["H_rel_rmse_inside"] for r in runs]) for runs in rows])
        tr = _mean([_mean([r["traj_nrmse_inside"] for r in runs]) for runs in rows])
        worst = max(e for runs in rows for r in runs for e in r["entry_errors"].values())
        print(f"| {rec} | {cells[0]} | {cells[1]} | {oks[0]} / {oks[1]} of {len(rows)} | {h:.4f} | {tr:.4f} | {100 * worst:.0f} % |")


# ---------------------------------------------------------------------------------------- main
def _merge(paths: list[Path]) -> dict:
    results: dict = {}
    for path in paths:
        for name, recs in json.loads(path.read_text()).items():
            for rec, runs in recs.items():
                for run in runs:  # bands that failed everywhere (saved before failures were scored): no coverage
                    if "coverage_inside" in run or any("coverage_inside" in r for r in runs):
                        for where in ("inside", "outside"):
                            run.setdefault(f"coverage_{where}", {f"{lv:g}": 0.0 for lv in LEVELS})
                            run.setdefault(f"width95_{where}", float("inf"))
                results.setdefault(name, {}).setdefault(rec, []).extend(runs)
    return results


def _line(name: str, seed: int, rec: str, out: dict, total: float) -> str:
    ent = ", ".join(f"{k} {v:.4g}" for k, v in out["entries"].items())
    cov = ""
    if "coverage_inside" in out and "coverage_outside" in out:
        cov = (" cov95 in/out " + f"{100 * out['coverage_inside']['0.95']:.0f}/{100 * out['coverage_outside']['0.95']:.0f}"
               + f" cov50 {100 * out['coverage_inside']['0.5']:.0f}/{100 * out['coverage_outside']['0.5']:.0f}")
    warn = f" WARN {out['warnings']}" if out["warnings"] else ""
    return (f"{name:<12} s{seed} {rec:<18} {ent} | H {out['H_rel_rmse_inside']:.3f}/{out['H_rel_rmse_outside']:.3f}"
            f" traj {out['traj_nrmse_inside']:.3f}/{out['traj_nrmse_outside']:.3f}{cov} fit {out['seconds']:.1f}s"
            f" total {total:.1f}s{warn}")


def flag_table(results: dict, recipe: str = "identify") -> None:
    """Per system: the peaks of the band medians' relative energy and training distance (the library's two
    extrapolation checks, :func:`phs_torch.bands.warn_extrapolated_band`), and how many inside / outside tests the
    library's defaults flag (over all seeds)."""
    from phs_torch.bands import DEFAULT_WARN_DISTANCE, DEFAULT_WARN_ENERGY

    print(f"\n=== extrapolation flags of {recipe} (defaults: relative energy > {DEFAULT_WARN_ENERGY:g} or distance > "
          f"{DEFAULT_WARN_DISTANCE:g} training stds)")
    print("| system | inside: max distance, max energy | flagged inside | outside: min distance, min energy "
          "| outside flagged by energy / by distance / by either |")
    print("|---|---|---|---|---|")
    for name, recs in results.items():
        runs = [r for r in recs.get(recipe, []) if "flag_distance_inside" in r]
        if not runs:
            continue
        row = {}
        for where in ("inside", "outside"):
            d = [v for r in runs for v in r[f"flag_distance_{where}"]]
            e = [v for r in runs for v in r[f"flag_energy_{where}"]]
            by_e = sum(v > DEFAULT_WARN_ENERGY for v in e)
            by_d = sum(v > DEFAULT_WARN_DISTANCE for v in d)
            either = sum(a > DEFAULT_WARN_ENERGY or b > DEFAULT_WARN_DISTANCE for a, b in zip(e, d))
            row[where] = (d, e, by_e, by_d, either, len(d))
        d, e, _, _, either, k = row["inside"]
        do, eo, by_e, by_d, either_o, ko = row["outside"]
        print(f"| {name} | {max(d):.2f}, {max(e):.2f} | {either}/{k} | {min(do):.2f}, {min(eo):.2f} "
              f"| {by_e}/{ko} / {by_d}/{ko} / {either_o}/{ko} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--systems", nargs="+", default=list(SUITE_CASES), choices=list(SUITE_CASES) + list(HELDOUT_CASES),
                        help="default: the eight suite cases; the held-out ones by name (or --heldout)")
    parser.add_argument("--heldout", action="store_true", help="run the held-out cases instead of --systems")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--recipes", nargs="+", default=["previous"], help=f"from {sorted(RECIPES)}")
    parser.add_argument("--samples", type=int, default=64, help="sample paths per band (0: no bands)")
    parser.add_argument("--plain", action="store_true", help="also fit the plain exact GP-PHS reference")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--longer", type=float, default=1.0,
                        help="every training trajectory this many times longer (same step; the large-data suite: 20)")
    parser.add_argument("--quantiles", choices=["weibull", "linear"], default="weibull",
                        help="band edges from the samples: the library's p (S + 1) positions (Hyndman & Fan type 6, "
                             "default) or torch.quantile's (type 7, the runs before the library used type 6)")
    parser.add_argument("--json", type=Path, default=None, help="write the results (after every system)")
    parser.add_argument("--merge", type=Path, nargs="+", default=None, help="print the tables of saved runs")
    parser.add_argument("--markdown", action="store_true", help="with --merge: the tables of docs/generalisation.md (the first recipe "
                        "of --recipes, or of the files, is the main one)")
    parser.add_argument("--flags", action="store_true", help="with --merge: the extrapolation flags' table")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    global QUANTILE_METHOD
    QUANTILE_METHOD = args.quantiles
    start_all = time.perf_counter()
    if args.merge:
        results = _merge(args.merge)
        recipes = sorted({r for recs in results.values() for r in recs if r != "plain"}, key=lambda r: (r != "previous", r))
        if args.flags:
            flag_table(results)
            return
        if args.markdown:
            order = [r for r in args.recipes if r in recipes] if args.recipes != ["previous"] else []
            markdown(results, order + [r for r in recipes if r not in order])
            return
        summarise(results, recipes)
        summarise_unflagged(results, recipes)
        print(f"\ntotal time: {time.perf_counter() - start_all:.1f} s")
        return
    for rec in args.recipes:
        if rec not in RECIPES:
            parser.error(f"unknown recipe {rec!r}; choose from {sorted(RECIPES)}")
    recipes = [r for r in args.recipes if r != "plain"]
    todo = recipes + (["plain"] if args.plain or "plain" in args.recipes else [])
    results: dict = {}
    fits = 0
    if args.heldout:
        args.systems = list(HELDOUT_CASES)
    for name in args.systems:
        case = get_suite_case(name)
        if args.longer != 1.0:
            case = replace(case, training=[replace(spec, t_end=spec.t_end * args.longer) for spec in case.training])
        cache = case_cache(case)
        results[name] = {}
        for seed in args.seeds:
            trajs = case.training_data(seed)
            for rec in todo:
                t0 = time.perf_counter()
                try:
                    fitted = RECIPES[rec](case, trajs, seed)
                    out = evaluate(case, fitted, 0 if rec == "plain" else args.samples, seed, cache)
                except Exception as err:  # noqa: BLE001
                    traceback.print_exc()
                    print(f"{name} seed {seed} {rec}: FAILED {err!r}", flush=True)
                    continue
                fits += 1
                out["seed"] = seed
                results[name].setdefault(rec, []).append(out)
                print(_line(name, seed, rec, out, time.perf_counter() - t0), flush=True)
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
    summarise(results, recipes)
    summarise_unflagged(results, recipes)
    print(f"\ntotal time: {time.perf_counter() - start_all:.1f} s ({fits} fits, {len(args.systems)} systems, "
          f"{len(args.seeds)} seeds, {args.threads} thread{'s' if args.threads > 1 else ''})")


if __name__ == "__main__":
    main()
