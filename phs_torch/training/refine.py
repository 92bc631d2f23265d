r"""Simulation-error refinement of a fitted GP-PHS: multiple shooting over short windows of the record.

An equation-error fit weights the data by the errors of the estimated derivatives; a small bias of the
vector field then accumulates over a long free-run simulation. The refinement adds the error of
*simulations* of many short windows of the measured output (multiple shooting, Bock & Plitt, IFAC 1984;
the truncated simulation loss of SUBNET, Beintema, Toth & Schoukens, 2021, arXiv 2012.07697) to the fit's
own objective and maximises the sum.

Windows. A window b starts at sample :math:`s_b` of a trajectory, from the time-GP's smoothed state
:math:`\hat x_b = \mathbb{E}[x(t_{s_b})]`, and runs L samples with the recorded input shifted to its start;
its simulation :math:`\tilde x_{b,k}` (k = 0..L-1) is scored on the measured output components
:math:`y_{b,k} = C x(t_{s_b + k}) + e` (the positions for second-order data):

.. math::
    \ell_{sim}(\theta) = \sum_b \sum_{k=1}^{L-1} \log N\big(y_{b,k} \mid C \tilde x_{b,k}(\theta),\,
    \sigma_{sim}^2\big),

with :math:`\sigma^2_{sim}` learned (its optimum is the mean squared simulation error, so the term is
scale-free). All B windows of a minibatch are one batch of initial states of ONE fixed-step torchdiffeq
call on the common relative time grid; the input of window b at relative time s is the record's signal at
:math:`t_{s_b} + s`. Minibatches of windows are drawn at random, and the minibatch sum is scaled by
W / B (W windows in all) to an unbiased estimate of the full sum.

Variational model (:class:`~phs_torch.models.VariationalPHSModel`, whitened inducing values v,
:math:`q(v) = N(m, S)` with S = L_S L_S^T made explicit from the fitted distribution). The refined objective
is an ELBO with both kinds of evidence and the KL term:

.. math::
    \mathcal{L}(m, S, \theta) = \mathbb{E}_{q}[\log p(y_{eq} \mid v, \theta)]
      + \ell_{sim}(\theta, m) - \mathrm{KL}(N(m, S) \,\|\, N(0, I)),

where the equation-error term is that of the collapsed bound's statistics
(:mod:`phs_torch.training.collapsed`, whitened rows with a
:class:`~phs_torch.noise.RegressionNoise`) for an explicit q,

.. math::
    \mathbb{E}_q[\log p(y_{eq} \mid v)] = -\tfrac12\big(y^\top \Sigma^{-1} y - 2 m^\top A \Sigma^{-1} y
      + m^\top A\Sigma^{-1}A^\top m + \mathrm{tr}(A\Sigma^{-1}A^\top S) + \log|\Sigma| + P \log 2\pi\big)
      - \tfrac12 \mathrm{tr}\,\Sigma^{-1}(K_{ff} - A^\top A),

evaluated on a random block of consecutive rows per step (scaled to all rows); at
:math:`S = (I + A\Sigma^{-1}A^\top)^{-1}`, :math:`m = S A \Sigma^{-1} y` it equals the collapsed bound. The
simulation term uses the posterior-mean vector field (the plug-in :math:`v = m`, a first-order
approximation of its expectation), so S is informed by the equation error and the KL term, m, the kernel
hyperparameters, the learnable J/R/G entries and the noise by both. The result is again a posterior over H
(its samples, its bands).

Exact model (:class:`~phs_torch.models.ExactPHSModel`): the objective is the log marginal likelihood plus
:math:`\ell_{sim}` with the posterior-mean field :math:`K(x, X) K_y^{-1} y`, differentiable in the
hyperparameters, J/R/G and the noise (a type-II maximum of both kinds of evidence); the model stays the
exact GP posterior on its data.

Both kinds of evidence come from the same record, so the refined posterior counts the data twice (a
generalised-Bayes posterior, weighted by ``equation_weight``); the bands of the refined model are checked by
their coverage on held-out data (``experiments/silverbox_refine.py``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky
from torch import Tensor, nn

from ..data import PHSData
from ..dynamics import PHSVectorField, RecordedInput, rollout
from ..kernels.closed_form import radial_coefficients
from ..models import ExactPHSModel, VariationalPHSModel
from ..noise import RegressionNoise
from ..validation import check_int, check_positive
from .exact import exact_mll_loss
from .whitened import whitened_statistics

__all__ = ["RefineResult", "ShootingWindows", "fitted_start_states", "refine_simulation", "shooting_windows",
           "simulate_windows", "simulation_loss", "window_rmse"]

PHSModel = ExactPHSModel | VariationalPHSModel


# ---------------------------------------------------------------------------------------------- windows
@dataclass
class ShootingWindows:
    """Windows of a measured record, in the model's units and time.

    Attributes:
        start_time: ``(W,)`` the record's time at each window's first sample (on the signal's time axis).
        start_state: ``(W, n)`` the smoothed state at each window's first sample.
        outputs: ``(W, L, k)`` the measured output components at the window's L samples.
        output_index: the k state components that are measured (the output is ``x[..., output_index]``).
        grid: ``(L,)`` the relative sample times of a window, ``grid[0] = 0``.
        signal: the recorded input on the record's time axis (model units), or None without input.
    """

    start_time: Tensor
    start_state: Tensor
    outputs: Tensor
    output_index: list[int]
    grid: Tensor
    signal: RecordedInput | None = None

    @property
    def num_windows(self) -> int:
        return self.start_state.shape[0]

    @property
    def length(self) -> int:
        return self.grid.shape[0]

    def to(self, reference: Tensor) -> "ShootingWindows":
        """The windows on ``reference``'s dtype and device."""
        move = lambda v: v.to(dtype=reference.dtype, device=reference.device)  # noqa: E731
        signal = None if self.signal is None else self.signal.to(dtype=reference.dtype, device=reference.device)
        return ShootingWindows(move(self.start_time), move(self.start_state), move(self.outputs),
                               list(self.output_index), move(self.grid), signal)


def _record_units(data: PHSData) -> tuple[Tensor, Tensor, Tensor, list[int]]:
    """The record in the model's units: times ``(N,)``, smoothed states ``(N, n)``, measured outputs
    ``(N, k)`` and the measured components."""
    est = data.estimate
    units = data.units
    n = data.x.shape[1]
    if est.order == 2:
        k = n // 2
        index = list(range(k))
        if units is None:
            return est.t, est.x_smooth, est.x[:, :k], index
        states = units.states(est.x_smooth[:, :k], est.x_smooth[:, k:])
        measured = units.states(est.x[:, :k], est.x_smooth[:, k:])[:, :k]
        return units.time(est.t), states, measured, index
    return est.t, est.x_smooth, est.x, list(range(n))


def shooting_windows(data: PHSData, length: int, *, stride: int | None = None, gap: int = 16) -> ShootingWindows:
    r"""The windows of ``length`` samples of every trajectory of ``data`` (from
    :func:`~phs_torch.data.prepare_data`), starting every ``stride`` samples (default ``length``: windows
    that tile the record), each inside one trajectory.

    The trajectories must be sampled on one uniform interval (a window's samples are the fixed-step solver's
    output grid). Their inputs become one :class:`~phs_torch.dynamics.RecordedInput` on a joined time axis,
    the trajectories ``gap`` sample intervals apart (the cubic spline bridges the gaps; no window reaches
    into one). Second-order data: the output is the measured position, the start states the smoothed
    (position, velocity); first-order data: all state components.
    """
    if not isinstance(data, PHSData):
        raise TypeError(f"`data` must be a PHSData (from phs_torch.prepare_data); got {type(data).__name__}")
    length = check_int(length, "length", minimum=2)
    stride = length if stride is None else check_int(stride, "stride")
    gap = check_int(gap, "gap")
    t, states, measured, index = _record_units(data)
    trajectory = data.estimate.trajectory
    lengths = torch.bincount(trajectory).tolist() if trajectory.numel() else []
    dts = torch.cat([torch.diff(part) for part in torch.split(t, lengths) if part.numel() > 1])
    if dts.numel() == 0:
        raise ValueError("`data` must have a trajectory of at least two samples")
    dt = float(dts.median())
    if float((dts - dt).abs().max()) > 1e-6 * dt:
        raise ValueError("the trajectories of `data` must be sampled on one uniform interval; got intervals from "
                         f"{float(dts.min()):g} to {float(dts.max()):g}")
    axis, starts, start_times = [], [], []
    offset, first = 0.0, 0
    for N_k in lengths:
        local = t[first : first + N_k] - t[first]
        axis.append(local + offset)
        for s in range(0, N_k - length + 1, stride):
            starts.append(first + s)
            start_times.append(offset + float(local[s]))
        offset += float(local[-1]) + gap * dt
        first += N_k
    if not starts:
        raise ValueError(f"`length` = {length} is longer than every trajectory of `data` (longest {max(lengths)})")
    idx = torch.tensor(starts, dtype=torch.long)
    windows = idx[:, None] + torch.arange(length)[None]
    signal = None if data.u is None else RecordedInput(torch.cat(axis), data.u)
    return ShootingWindows(torch.tensor(start_times, dtype=t.dtype), states[idx], measured[windows], index,
                           torch.arange(length, dtype=t.dtype) * dt, signal)


# ---------------------------------------------------------------------------------------------- drift
class _ShiftedSignal:
    """``s -> u(t_b + s)`` for a batch of window starts ``t_b (B,)``: ``(B, m)``."""

    def __init__(self, signal: RecordedInput, start: Tensor) -> None:
        self.signal, self.start = signal, start

    def __call__(self, s: Tensor) -> Tensor:
        return self.signal(self.start + s)


class _TabulatedSignal(_ShiftedSignal):
    """:class:`_ShiftedSignal` with the input tabulated at the stage times of torchdiffeq's fixed-step ``rk4``
    (the 3/8 rule: stages at :math:`t_0 + j h / 3`) over a window of ``duration``: one spline evaluation of all
    ``(B, 3 D / h + 1)`` stage times instead of one per stage; a time off that grid falls back to the spline.
    (Written here because torchdiffeq evaluates an input callable per stage and has no tabulated inputs.)"""

    def __init__(self, signal: RecordedInput, start: Tensor, step: float, duration: float) -> None:
        super().__init__(signal, start)
        self.unit = step / 3.0
        count = int(round(duration / self.unit)) + 1
        s = torch.arange(count, dtype=start.dtype, device=start.device) * self.unit
        self.table = signal((start[:, None] + s).reshape(-1)).reshape(start.shape[0], count, -1)  # (B, count, m)

    def __call__(self, s: Tensor) -> Tensor:
        j = float(s) / self.unit
        k = round(j)
        if abs(j - k) < 1e-6 and 0 <= k < self.table.shape[1]:
            return self.table[:, k]
        return super().__call__(s)


class _PosteriorMeanDrift(nn.Module):
    r"""The posterior-mean drift :math:`C(x) w + A \nabla m(x)` in the model's units with given pseudo-weights
    ``w (P,)`` (the model's own predictions detach them; here they carry the graph to the parameters).

    For a variational model with a constant structure and a radial (SE, Matern-5/2) kernel the field is
    evaluated directly from the radial coefficients (``phs_torch.kernels.closed_form``): with
    :math:`c_1(z, x)` the kernel's first radial coefficient, :math:`\nabla_x \mathrm{cov}(H(z), H(x)) =
    c_1 \Lambda^{-1}(z - x)`, so :math:`(J - R)\nabla(H - m)(x) = A \Lambda^{-1}\sum_j w_j c_1(z_j, x)
    (z_j - x)`, the hyperparameters and A formed once per step instead of once per solver stage."""

    def __init__(self, model: PHSModel, weights: Tensor) -> None:
        super().__init__()
        self.model, self.weights = model, weights
        kernel = model.covar_module
        radial = kernel.radial_hyperparameters() if kernel.use_closed_form else None
        self.fast = isinstance(model, VariationalPHSModel) and model.structure.is_constant and radial is not None
        if self.fast:
            self.kind, self.scale, self.inv_lam = radial
            self.A = model.structure.interconnection()
            self.Z = model.inducing_points.detach()

    def forward(self, x: Tensor) -> Tensor:
        model = self.model
        if self.fast:
            flat = x.reshape(-1, model.n)
            diff = self.Z - flat.unsqueeze(-2)  # (B, M, n): z_j - x
            c1, _ = radial_coefficients(self.kind, (diff.square() * self.inv_lam).sum(-1), self.scale)  # (B, M)
            grad = ((c1 * self.weights).unsqueeze(-1) * diff).sum(-2) * self.inv_lam  # (B, n)
            if model.hamiltonian_mean is not None:  # A (grad(H - m) + grad m), A formed once
                grad = grad + model.hamiltonian_mean.gradient(flat)
            return (grad @ self.A.T).view(x.shape)
        flat = x.reshape(-1, model.n)
        out = (model._pseudo_cross(flat, "derivative") @ self.weights).view(x.shape)
        return out if model.hamiltonian_mean is None else out + model.mean_drift(x)


def simulate_windows(model: PHSModel, windows: ShootingWindows, index: Tensor, weights: Tensor, *,
                     substeps: int = 2, start_state: Tensor | None = None) -> Tensor:
    """Simulations ``(L, B, n)`` of the windows ``index (B,)`` from their start states (or ``start_state (B, n)``,
    e.g. :func:`fitted_start_states`), in ONE fixed-step RK4
    torchdiffeq call (``substeps`` steps per sample interval) of the model's posterior-mean field with
    pseudo-weights ``weights`` (differentiable in them and in the model's parameters). A variational model with a
    constant structure and a radial kernel runs the closed-form drift (J - R formed once) with the input tabulated
    at the solver's stage times, in the library's :class:`~phs_torch.dynamics.PHSVectorField`."""
    start = windows.start_time[index]
    step = float(windows.grid[1] - windows.grid[0]) / substeps
    drift = _PosteriorMeanDrift(model, weights)
    G = model.structure.G
    signal = None
    if windows.signal is not None:
        tabulated = drift.fast and (G is None or G.is_constant)
        signal = (_TabulatedSignal(windows.signal, start, step, float(windows.grid[-1])) if tabulated
                  else _ShiftedSignal(windows.signal, start))
    field = PHSVectorField(drift, model.structure, signal)
    x0 = windows.start_state[index] if start_state is None else start_state
    return rollout(field, x0, windows.grid, method="rk4", options={"step_size": step}, n=model.n)


def fitted_start_states(model: PHSModel, windows: ShootingWindows, index: Tensor, weights: Tensor, *,
                        substeps: int = 2, iterations: int = 2, step: float = 1e-4) -> Tensor:
    r"""Least-squares start states ``(B, n)`` of the windows ``index (B,)`` for the model's posterior-mean field:
    :math:`\min_{x_0} \sum_{k=0}^{L-1} \| y_{b,k} - C \tilde x_{b,k}(x_0) \|^2` per window by ``iterations``
    Gauss-Newton steps from the smoothed states, the sensitivities :math:`\partial \tilde x / \partial x_0` by
    forward differences of ``step`` (n + 1 batched simulations a step, no graph).

    Multiple shooting's start states as free variables (Bock & Plitt, 1984) instead of the time-GP's: a window's
    error is then the model's error over the window, not the start state's. Used as the refinement's starts, the
    gradient at them is the partial one in the model's parameters (variable projection, Golub & Pereyra, 1973).
    """
    iterations = check_int(iterations, "iterations", minimum=0)
    step = check_positive(step, "step")
    measured = windows.outputs[index].flatten(1)  # (B, L k)
    x0 = windows.start_state[index].detach().clone()
    n = x0.shape[-1]

    def outputs(start: Tensor) -> Tensor:
        sim = simulate_windows(model, windows, index, weights, substeps=substeps, start_state=start)
        return sim[:, :, windows.output_index].transpose(0, 1).flatten(1)  # (B, L k)

    eye = torch.eye(n, dtype=x0.dtype, device=x0.device)
    with torch.no_grad():
        for _ in range(iterations):
            base = outputs(x0)
            J = torch.stack([(outputs(x0 + step * e) - base) / step for e in eye], -1)  # (B, L k, n)
            JtJ = J.transpose(1, 2) @ J
            ridge = 1e-12 * JtJ.diagonal(dim1=1, dim2=2).sum(-1)[:, None, None] * eye
            x0 = x0 + torch.linalg.solve(JtJ + ridge, J.transpose(1, 2) @ (measured - base).unsqueeze(-1)).squeeze(-1)
    return x0


def simulation_loss(simulated: Tensor, windows: ShootingWindows, index: Tensor) -> Tensor:
    """The sum of squared output errors of simulations ``(L, B, n)`` of the windows ``index (B,)``, over
    their samples after the first: a scalar."""
    predicted = simulated[1:, :, windows.output_index].transpose(0, 1)  # (B, L - 1, k)
    return (predicted - windows.outputs[index, 1:]).square().sum()


# ---------------------------------------------------------------------------------------------- objective
class _ExplicitVariational(nn.Module):
    r"""An explicit whitened q(v) = N(m, L_S L_S^T) relative to the fitted one N(m_0, L_0 L_0^T):
    :math:`m = m_0 + L_0 \delta`, :math:`L_S = L_0 (\mathrm{tril}(E, -1) + \mathrm{diag}(e^{\epsilon}))`, so that
    Adam's steps are in units of the fitted posterior's spread (which is far narrower than the prior's)."""

    def __init__(self, mean: Tensor, covariance: Tensor) -> None:
        super().__init__()
        self.register_buffer("mean0", mean.detach().clone())
        self.register_buffer("factor0", psd_safe_cholesky(covariance.detach()))
        M = mean.shape[0]
        self.shift = nn.Parameter(torch.zeros(M, dtype=mean.dtype, device=mean.device))
        self.log_diagonal = nn.Parameter(torch.zeros(M, dtype=mean.dtype, device=mean.device))
        self.lower = nn.Parameter(torch.zeros(M, M, dtype=mean.dtype, device=mean.device))

    @property
    def mean(self) -> Tensor:
        return self.mean0 + self.factor0 @ self.shift

    def factor(self) -> Tensor:
        return self.factor0 @ (torch.tril(self.lower, -1) + torch.diag_embed(self.log_diagonal.exp()))

    def kl(self) -> Tensor:
        r""":math:`\mathrm{KL}(N(m, S) \| N(0, I)) = \tfrac12(\mathrm{tr} S + m^\top m - M - \log|S|)`."""
        F, m = self.factor(), self.mean
        log_det = 2.0 * (self.factor0.diagonal().log().sum() + self.log_diagonal.sum())
        return 0.5 * (F.square().sum() + m @ m - m.numel() - log_det)


def expected_log_likelihood(stats: dict[str, Tensor], mean: Tensor, factor: Tensor, outputs: int) -> Tensor:
    """The equation-error term :math:`\\mathbb{E}_q[\\log p(y \\mid v)]` of the module doc from the collapsed
    bound's statistics (``AiA``, ``Aiy``, ``yiy``, ``logdet``, ``trace``) for q = N(mean, factor factor^T)."""
    AiA = stats["AiA"]
    quadratic = stats["yiy"] - 2.0 * mean @ stats["Aiy"] + mean @ AiA @ mean + (AiA * (factor @ factor.T)).sum()
    return -0.5 * (quadratic + stats["logdet"] + outputs * math.log(2 * math.pi)) - 0.5 * stats["trace"]


@dataclass
class RefineResult:
    """What :func:`refine_simulation` did: the objective per step (negative, per equation-error and window
    output), the windows' simulation RMSE in the model's output units before and after (all windows, the
    posterior-mean field), the learned output noise std and the seconds."""

    losses: list[float] = field(default_factory=list)
    rmse_before: float = math.nan
    rmse_after: float = math.nan
    output_noise_std: float = math.nan
    seconds: float = 0.0


def window_rmse(model: PHSModel, windows: ShootingWindows, *, substeps: int = 2, batch: int = 512,
                start_states: str = "smoothed") -> float:
    """The root-mean-square output error of the posterior-mean simulations of all windows (their samples after
    the first) from the smoothed or the fitted (:func:`fitted_start_states`) start states."""
    with torch.no_grad():
        weights = model._pseudo_weights() if not model.training else None
        total, count = 0.0, 0
        for index in torch.split(torch.arange(windows.num_windows, device=windows.start_state.device), batch):
            x0 = fitted_start_states(model, windows, index, weights, substeps=substeps) if start_states == "fitted" else None
            sim = simulate_windows(model, windows, index, weights, substeps=substeps, start_state=x0)
            total += float(simulation_loss(sim, windows, index))
            count += index.numel() * (windows.length - 1) * len(windows.output_index)
    return math.sqrt(total / count)


def refine_simulation(model: PHSModel, data: PHSData, *, windows: ShootingWindows | None = None,
                      window_length: int = 64, windows_per_batch: int = 64, steps: int = 200, lr: float = 3e-3,
                      regression_noise: RegressionNoise | None = None, equation_rows: int = 4096,
                      equation_weight: float = 1.0, substeps: int = 2, seed: int = 0,
                      schedule: str = "cosine", start_states: str = "smoothed") -> RefineResult:
    r"""Refine a fitted model by the simulation error of short windows of its record (module doc): Adam on the
    posterior (variational: q(v)'s mean and covariance; exact: its data's posterior), the kernel
    hyperparameters, the learnable J/R/G entries and the noise (the likelihood's, or ``regression_noise``'s
    with a variational model fitted with one).

    Args:
        model: a fitted :class:`~phs_torch.models.ExactPHSModel` or
            :class:`~phs_torch.models.VariationalPHSModel` (fixed inducing locations stay fixed).
        data: the :class:`~phs_torch.data.PHSData` it was fitted on (equation-error rows, and the record the
            windows are cut from).
        windows: the windows (:func:`shooting_windows`); default those of ``window_length`` samples tiling
            ``data``.
        windows_per_batch: windows per step (B), drawn without replacement from all W.
        steps, lr: Adam steps and learning rate.
        start_states: ``"smoothed"`` (the time-GP's smoothed states) or ``"fitted"`` (each step, the minibatch's
            least-squares start states for the current field, :func:`fitted_start_states`; multiple shooting).
        schedule: ``"cosine"`` (the rate annealed to 0 over the steps, so that the result is not left where
            the last minibatches' noisy steps put it) or ``"constant"``.
        regression_noise: the :class:`~phs_torch.noise.RegressionNoise` a variational model was fitted with
            (``fit_collapsed(regression_noise=)``); refined with the rest.
        equation_rows: consecutive equation-error rows per step (variational model; all when larger than N).
        equation_weight: the weight of the equation-error evidence (1: both kinds as likelihoods).
        substeps: RK4 steps per sample interval of the windows' simulations.
        seed: the seed of the minibatch draws.

    Returns:
        :class:`RefineResult`; the model is left in eval mode with the refined parameters (the variational
        q(v) written back to its distribution).
    """
    if not isinstance(model, (ExactPHSModel, VariationalPHSModel)):
        raise TypeError(f"`model` must be an ExactPHSModel or a VariationalPHSModel; got {type(model).__name__}")
    if not isinstance(data, PHSData):
        raise TypeError(f"`data` must be a PHSData (from phs_torch.prepare_data); got {type(data).__name__}")
    if regression_noise is not None and not isinstance(regression_noise, RegressionNoise):
        raise TypeError(f"`regression_noise` must be a RegressionNoise; got {type(regression_noise).__name__}")
    if regression_noise is not None and isinstance(model, ExactPHSModel):
        raise ValueError("`regression_noise` is for a variational model; an exact model holds its noise in its likelihood")
    windows_per_batch = check_int(windows_per_batch, "windows_per_batch")
    steps = check_int(steps, "steps", minimum=0)
    lr = check_positive(lr, "lr")
    if start_states not in ("smoothed", "fitted"):
        raise ValueError(f"`start_states` must be 'smoothed' or 'fitted'; got {start_states!r}")
    if schedule not in ("cosine", "constant"):
        raise ValueError(f"`schedule` must be 'cosine' or 'constant'; got {schedule!r}")
    equation_rows = check_int(equation_rows, "equation_rows")
    equation_weight = check_positive(equation_weight, "equation_weight", allow_zero=True)
    substeps = check_int(substeps, "substeps")
    reference = model._reference
    windows = (shooting_windows(data, window_length) if windows is None else windows).to(reference)
    if windows.start_state.shape[1] != model.n:
        raise ValueError(f"the windows have states of {windows.start_state.shape[1]} components; the model has n = {model.n}")
    start = time.perf_counter()
    model.eval()
    result = RefineResult(rmse_before=window_rmse(model, windows, substeps=substeps, start_states=start_states))
    W, B = windows.num_windows, min(windows_per_batch, windows.num_windows)
    generator = torch.Generator().manual_seed(seed)
    outputs_per_window = (windows.length - 1) * len(windows.output_index)
    log_output_variance = nn.Parameter(torch.tensor(2.0 * math.log(max(result.rmse_before, 1e-12)), dtype=reference.dtype,
                                                    device=reference.device))
    x, dx = data.x.to(reference), data.dx.to(reference)
    u = None if data.u is None else data.u.to(reference)
    known = data.regression_noise.to(reference)
    N = x.shape[0]
    excluded = set()
    explicit: _ExplicitVariational | None = None
    if isinstance(model, VariationalPHSModel):
        q = model.variational_strategy.variational_distribution
        explicit = _ExplicitVariational(q.mean.detach(), q.covariance_matrix.detach())
        excluded = {id(p) for p in model.variational_distribution_parameters()}
        if regression_noise is not None:  # its learned part replaces the likelihood's noise
            excluded |= {id(p) for p in model.likelihood.parameters()}
            regression_noise.to(reference)
    params = [p for p in model.parameters() if p.requires_grad and id(p) not in excluded]
    if explicit is not None:
        params += list(explicit.parameters())
    if regression_noise is not None:
        params += [p for p in regression_noise.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params + [log_output_variance], lr=lr)
    annealing = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(steps, 1)) if schedule == "cosine" else None
    equation_outputs = N * model.n
    total_outputs = equation_outputs + W * outputs_per_window
    model.train()
    for _ in range(steps):
        opt.zero_grad()
        index = torch.randperm(W, generator=generator)[:B].to(reference.device)
        if explicit is not None:
            rows = min(equation_rows, N)
            first = int(torch.randint(0, N - rows + 1, (1,), generator=generator))
            block = slice(first, first + rows)
            stats = _equation_statistics(model, x[block], dx[block], None if u is None else u[block], known[block],
                                         regression_noise)
            scale = N / rows
            stats = {k: (v if k == "L" else v * scale) for k, v in stats.items()}
            evidence = expected_log_likelihood(stats, explicit.mean, explicit.factor(), equation_outputs) - explicit.kl()
            weights = torch.linalg.solve_triangular(stats["L"].T, explicit.mean.unsqueeze(-1), upper=True).squeeze(-1)
        else:
            evidence = -exact_mll_loss(model) * equation_outputs
            L = psd_safe_cholesky(model.training_covariance())
            weights = torch.cholesky_solve(model.train_targets.unsqueeze(-1), L).squeeze(-1)
        x0 = None
        if start_states == "fitted":
            x0 = fitted_start_states(model, windows, index, weights.detach(), substeps=substeps)
        sse = simulation_loss(simulate_windows(model, windows, index, weights, substeps=substeps, start_state=x0),
                              windows, index)
        count = B * outputs_per_window
        simulation = -0.5 * (sse / log_output_variance.exp() + count * (log_output_variance + math.log(2 * math.pi)))
        loss = -(equation_weight * evidence + simulation * (W / B)) / total_outputs
        if not torch.isfinite(loss):
            raise FloatingPointError("refine_simulation: the objective became non-finite; lower `lr`")
        loss.backward()
        opt.step()
        if annealing is not None:
            annealing.step()
        result.losses.append(float(loss.detach()))
    if explicit is not None:
        with torch.no_grad():
            F = explicit.factor()
            model.set_variational_distribution(explicit.mean, F @ F.T)
    model.eval()
    result.rmse_after = window_rmse(model, windows, substeps=substeps, start_states=start_states)
    result.output_noise_std = float(log_output_variance.detach().exp().sqrt())
    result.seconds = time.perf_counter() - start
    return result


def _equation_statistics(model: VariationalPHSModel, x: Tensor, dx: Tensor, u: Tensor | None, known: Tensor,
                         regression_noise: RegressionNoise | None) -> dict[str, Tensor]:
    """The collapsed bound's statistics of consecutive rows (one trajectory), with the likelihood's noise or a
    regression noise."""
    from .collapsed import CHUNK, _statistics

    y = model.regression_targets(x, dx, u)
    if regression_noise is None:
        return _statistics(model, x, y, known, CHUNK)
    ids = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    return whitened_statistics(model, x, y, known, regression_noise, ids, CHUNK)
