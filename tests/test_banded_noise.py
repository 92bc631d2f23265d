"""The error model at scale: the banded joint posterior (windows vs the dense posterior), the banded
errors-in-variables covariance (vs the dense one), its block innovations filter (exact for a full band: W^T W =
Sigma^{-1}, the log-determinant), the collapsed bound with it (vs the dense correlated-noise Titsias bound), and
the one recipe's variational model (learned vs true entries, against the exact model's)."""

from __future__ import annotations

import importlib
import math
import warnings

import pytest
import torch

from phs_torch.derivatives import (
    BandedJoint,
    TimeGPJoint,
    banded_joint_posterior,
    estimate_derivatives_matern,
    joint_posterior,
)
from phs_torch.likelihoods import learned_noise_covar
from phs_torch.models import VariationalPHSModel, select_inducing_points
from phs_torch.noise import (
    BandedNoise,
    block_innovations,
    errors_in_variables_band,
    errors_in_variables_covariance,
    trajectory_positions,
)
from phs_torch.bands import sample_identified
from phs_torch.structure import PHSStructure
from phs_torch.training import collapsed, collapsed_bound, identify

D64 = torch.float64


@pytest.fixture(scope="module")
def two_trajectories():
    gen = torch.Generator().manual_seed(0)
    ts = [torch.linspace(0, 6, 30, dtype=D64), torch.linspace(0, 4, 20, dtype=D64)]
    xs = [torch.stack([torch.sin(t), torch.cos(1.3 * t)], -1) + 0.05 * torch.randn(t.numel(), 2, generator=gen, dtype=D64)
          for t in ts]
    estimate, joint = estimate_derivatives_matern(ts, xs)
    jacobian = 0.5 * torch.randn(estimate.t.shape[0], 2, 2, generator=gen, dtype=D64)
    return estimate, joint, jacobian


def test_full_band_equals_dense_covariance(two_trajectories):
    estimate, joint, jacobian = two_trajectories
    position = trajectory_positions(estimate.trajectory)
    noise = BandedNoise(errors_in_variables_band(BandedJoint.from_dense(joint, 29), position, jacobian), position)
    dense = errors_in_variables_covariance(joint, jacobian)
    assert torch.allclose(noise.dense(), dense, rtol=0, atol=1e-12 * float(dense.abs().max()))
    rows = torch.tensor([0, 3, 4, 29, 31, 45])  # a subset, across the two trajectories
    n = 2
    idx = (rows[:, None] * n + torch.arange(n)).reshape(-1)
    assert torch.allclose(noise.dense(rows), dense[idx][:, idx], rtol=0, atol=1e-12 * float(dense.abs().max()))


def test_block_innovations_exact_for_a_full_band(two_trajectories):
    estimate, joint, jacobian = two_trajectories
    position = trajectory_positions(estimate.trajectory)
    band = errors_in_variables_band(BandedJoint.from_dense(joint, 29), position, jacobian)
    white, N, n = 1e-3, band.shape[0], 2
    W, logdet = block_innovations(band, position, 1.0, white)
    filt = torch.zeros(N * n, N * n, dtype=D64)
    for t in range(N):
        for d in range(int(position[t]) + 1):
            filt[t * n:(t + 1) * n, (t - d) * n:(t - d + 1) * n] = W[t, d]
    Sigma = errors_in_variables_covariance(joint, jacobian) + white * torch.eye(N * n, dtype=D64)
    precision = torch.linalg.inv(Sigma)
    assert float((filt.T @ filt - precision).abs().max() / precision.abs().max()) < 1e-9
    assert math.isclose(float(logdet.sum()), float(torch.logdet(Sigma)), rel_tol=1e-10)
    # a subset of rows gives the same rows of the filter
    rows = torch.tensor([5, 6, 40])
    W_rows, logdet_rows = block_innovations(band, position, 1.0, white, rows)
    assert torch.allclose(W_rows, W[rows]) and torch.allclose(logdet_rows, logdet[rows])


def test_collapsed_bound_with_banded_noise_matches_dense_titsias(two_trajectories):
    """log N(y | 0, Q + Sigma) - tr(Sigma^{-1} (K - Q)) / 2, per output, by dense linear algebra."""
    estimate, joint, jacobian = two_trajectories
    position = trajectory_positions(estimate.trajectory)
    noise = BandedNoise(errors_in_variables_band(BandedJoint.from_dense(joint, 29), position, jacobian), position)
    model = VariationalPHSModel(select_inducing_points(estimate.x_smooth, 12), PHSStructure(2, J=[[0, 1], [-1, 0]],
                                                                                               R=[[0, 0], [0, 0.1]]))
    model.likelihood.noise = 1e-2
    x, y = estimate.x_smooth, estimate.dx
    bound = collapsed_bound(model, x, y, banded_noise=noise)
    N, n = x.shape
    with torch.no_grad():
        jitter = model.variational_strategy.jitter_val
        Z = model.variational_strategy.inducing_points
        k = model.covar_module
        Kuu = k.hamiltonian_covariance(Z, Z) + jitter * torch.eye(Z.shape[0], dtype=D64)
        Kuf = k.hamiltonian_cross_covariance(Z, x)
        Kff = k.forward(x, x) + jitter * torch.eye(N * n, dtype=D64)
        Q = Kuf.T @ torch.linalg.solve(Kuu, Kuf)
        white = learned_noise_covar(model.likelihood).noise.reshape(-1)[0]
        Sigma = errors_in_variables_covariance(joint, jacobian) + white * torch.eye(N * n, dtype=D64)
        C, v = Q + Sigma, y.reshape(-1)
        log_marginal = -0.5 * (v @ torch.linalg.solve(C, v) + torch.logdet(C) + N * n * math.log(2 * math.pi))
        reference = (log_marginal - 0.5 * torch.trace(torch.linalg.solve(Sigma, Kff - Q))) / (N * n)
    assert math.isclose(float(bound), float(reference), rel_tol=1e-9)
    bound.backward()  # differentiable in the hyperparameters and the learned noise
    assert model.likelihood.noise_covar.raw_noise.grad is not None


def test_whitened_rows_do_not_depend_on_the_rows_beside_them(two_trajectories):
    """A row's whitened functional reads its own predecessors only: any subset of rows (contiguous or not, across
    the trajectories' boundary) whitens to the same values as all rows at once."""
    from phs_torch.training.whitened import banded_rows

    estimate, joint, jacobian = two_trajectories
    position = trajectory_positions(estimate.trajectory)
    band = errors_in_variables_band(BandedJoint.from_dense(joint, 5), position, jacobian)
    model = VariationalPHSModel(select_inducing_points(estimate.x_smooth, 10), PHSStructure(2, J=[[0, 1], [-1, 0]],
                                                                                               R=[[0, 0], [0, 0.1]]))
    L = model.variational_strategy.inducing_factor(model.variational_strategy.inducing_points)
    x, y = estimate.x_smooth, estimate.dx
    with torch.no_grad():
        every = banded_rows(model, L, x, y, band, position, 1.0, 1e-2, torch.arange(x.shape[0]))
        for rows in (torch.tensor([0, 3, 4, 17, 29, 30, 31, 44]), torch.arange(27, 36)):
            some = banded_rows(model, L, x, y, band, position, 1.0, 1e-2, rows)
            for got, want in ((some.A, every.A[:, rows]), (some.y, every.y[rows]), (some.prior, every.prior[rows]),
                              (some.logdet, every.logdet[rows])):
                torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("contiguous", [True, False])
def test_the_lagged_filter_product_and_its_gradients_equal_the_stacked_product(contiguous):
    """The whitened rows' filter product (its own backward pass) against the plain batched product of each row's
    filter with its stacked predecessors, and autograd's first and second derivatives of it."""
    from phs_torch.training.whitened import _BandedProduct

    gen = torch.Generator().manual_seed(3)
    B, w, n, c = 9, 3, 2, 5
    start = torch.arange(B) if contiguous else torch.tensor([0, 1, 2, 5, 6, 9, 10, 11, 14])
    S = int(start[-1]) + w + 1
    F = torch.randn(B, n, (w + 1) * n, generator=gen, dtype=torch.float64, requires_grad=True)
    R = torch.randn(S, n, c, generator=gen, dtype=torch.float64, requires_grad=True)
    stacks = torch.stack([R[s:s + w + 1].reshape((w + 1) * n, c) for s in start.tolist()])  # (B, (w + 1) n, c)
    expected = F @ stacks
    out = _BandedProduct.apply(F, R, None if contiguous else start)
    assert torch.allclose(out, expected, rtol=0, atol=1e-13)
    probe = torch.randn(B, n, c, generator=gen, dtype=torch.float64)
    grads = torch.autograd.grad((out * probe).sum(), (F, R), retain_graph=True)
    expected_grads = torch.autograd.grad((expected * probe).sum(), (F, R), retain_graph=True)
    for got, want in zip(grads, expected_grads):
        assert torch.allclose(got, want, rtol=0, atol=1e-13)
    # twice differentiable (the Laplace approximation's Hessian of the bound)
    second = torch.autograd.grad(sum((g.square()).sum() for g in torch.autograd.grad((out * out).sum(), (F, R),
                                                                                      create_graph=True)), (F, R))
    expected_second = torch.autograd.grad(sum((g.square()).sum() for g in torch.autograd.grad(
        (expected * expected).sum(), (F, R), create_graph=True)), (F, R))
    for got, want in zip(second, expected_second):
        assert torch.allclose(got, want, rtol=1e-12, atol=1e-10)


def test_windowed_joint_posterior_approaches_the_dense_one():
    """Windows overlapping by 2w of several lengthscales: the band equals the dense posterior's lags closely."""
    gen = torch.Generator().manual_seed(1)
    s = torch.linspace(0, 30, 900, dtype=D64)
    y = torch.stack([torch.sin(2 * s), torch.cos(0.7 * s)]) + 0.05 * torch.randn(2, 900, generator=gen, dtype=D64)
    ell, sf2 = torch.tensor([0.3, 0.8], dtype=D64), torch.tensor([1.0, 1.0], dtype=D64)
    s2, c = torch.full((2,), 0.0025, dtype=D64), torch.zeros(2, dtype=D64)
    width = 24  # 0.8 s of 1/30 s steps per lag: the half-overlap spans 1 lengthscale of the slow component, 2.4 of the fast
    dense = joint_posterior("matern52", s, y, ell, sf2, s2, c)
    band = BandedJoint.from_dense(TimeGPJoint([dense["Cxx"]], [dense["Cdx"]], [dense["Cdd"]]), width)
    x, dx, (xx, dxb, xd, dd) = banded_joint_posterior("matern52", s, y, ell, sf2, s2, c, width=width, window=200)
    assert float((x - dense["x"]).abs().max()) < 1e-3
    assert float((dx - dense["dx"]).abs().max() / dense["dx"].abs().max()) < 1e-2
    for got, ref in zip((xx, dxb, xd, dd), (band.xx[0], band.dx[0], band.xd[0], band.dd[0])):
        assert float((got - ref).abs().max() / ref.abs().max()) < 2e-2


def test_windows_on_one_grid_share_their_operators_and_give_the_per_window_posterior(monkeypatch):
    """Uniform sampling: every window reuses the first window's operators; the result equals the posterior
    computed window by window (the path irregular sampling takes), and a cache carries them to the next call."""
    import phs_torch.derivatives.banded as banded

    gen = torch.Generator().manual_seed(2)
    s = torch.linspace(0, 20, 700, dtype=D64)
    y = torch.stack([torch.sin(2 * s), torch.cos(0.7 * s)]) + 0.05 * torch.randn(2, 700, generator=gen, dtype=D64)
    ell, sf2 = torch.tensor([0.3, 0.8], dtype=D64), torch.tensor([1.0, 2.0], dtype=D64)
    s2, c = torch.tensor([0.0025, 0.004], dtype=D64), torch.tensor([0.1, -0.2], dtype=D64)
    cache: dict = {}
    shared = banded_joint_posterior("matern52", s, y, ell, sf2, s2, c, width=8, window=128, overlap=40, cache=cache)
    assert len(cache) == 1
    monkeypatch.setattr(banded, "_SAME_GRID", -1.0)  # no window matches the first: one posterior per window
    each = banded_joint_posterior("matern52", s, y, ell, sf2, s2, c, width=8, window=128, overlap=40)
    for got, ref in zip((shared[0], shared[1], *shared[2]), (each[0], each[1], *each[2])):
        assert float((got - ref).abs().max() / ref.abs().max()) < 1e-9


def test_windows_overlap_by_the_posteriors_reach_on_dense_data():
    """Dense precise data: the posterior's reach is far below the prior's 3 lengthscales, and windows that overlap
    by it (the default of the windowed estimator) still give the dense posterior's band and means to 1e-5."""
    from phs_torch.derivatives.banded import posterior_reach

    gen = torch.Generator().manual_seed(3)
    t = torch.arange(1200, dtype=D64) * 0.02
    x = torch.stack([torch.sin(t) + 0.3 * torch.sin(3.1 * t), torch.cos(1.3 * t)], 1)
    x = x + 0.01 * torch.randn(1200, 2, generator=gen, dtype=D64)
    dense, joint = estimate_derivatives_matern([t], [x])
    h = dense.hyperparameters[0]
    steps = float(h["lengthscale"].max()) / 0.02
    reach = posterior_reach("matern52", h["lengthscale"], h["outputscale"], h["noise"], 0.02, math.ceil(3 * steps))
    assert 16 < reach < steps  # within one lengthscale, not three
    flat = posterior_reach("matern52", h["lengthscale"], torch.zeros(2, dtype=D64), h["noise"], 0.02, 40)
    assert flat == 40  # a component without signal has no resolved reach: the cap
    windowed, band = estimate_derivatives_matern([t], [x], window=128, hyperparameters=[h])
    ref = BandedJoint.from_dense(joint, band.width)
    assert float((windowed.dx - dense.dx).abs().max() / dense.dx.abs().max()) < 1e-5
    for got, want in zip((band.xx, band.dx, band.xd, band.dd), (ref.xx, ref.dx, ref.xd, ref.dd)):
        assert float((got[0] - want[0]).abs().max() / want[0].abs().max()) < 1e-5


def _pendulum(suite_case, seed: int, points: int = 120):
    """The suite's damped pendulum (b = 0.12), the first ``points`` samples of its two noisy trajectories."""
    case = suite_case("pendulum")
    data = case.training_data(seed)
    return [d.t[:points] for d in data], [d.x[:points] for d in data], case


def test_identify_variational_learns_the_damping_like_the_exact_model(suite_case):
    t, x, case = _pendulum(suite_case, 0)
    d = case.true_entries["b"]
    found = {}
    for kind in ("exact", "variational"):
        structure = case.make_structure()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ident = identify(t, x, structure, model=kind, num_inducing=48, band=8)
        found[kind] = float(case.entries(structure)["b"])
        assert type(ident.model).__name__ == ("ExactPHSModel" if kind == "exact" else "VariationalPHSModel")
    assert abs(found["variational"] - d) / d < 0.05
    assert abs(found["variational"] - found["exact"]) / found["exact"] < 0.05
    # its J/R Laplace approximation is that of the collapsed bound: a standard error like the exact model's
    value, se = next(iter(ident.entry_standard_errors().values()))
    assert se > 0 and abs(value - d) < 4 * se
    # and its bands draw J/R from it: wider than with point J/R, around the mean trajectory
    x0, tt = x[0][0], torch.linspace(0, 4, 21, dtype=D64)
    point = sample_identified(ident, x0, tt, num_samples=16, structure_posterior=None)
    laplace = sample_identified(ident, x0, tt, num_samples=16)
    assert point.shape == laplace.shape == (21, 16, 2)
    assert bool((laplace[-1].std(0) > point[-1].std(0)).all())
    assert float((laplace[-1].median(0).values - ident.rollout(x0, tt)[-1]).abs().max()) < 3 * float(laplace[-1].std(0).max())


def test_identify_variational_refuses_what_it_cannot_do(suite_case):
    t, x, case = _pendulum(suite_case, 1, 40)
    structure = case.make_structure()
    with pytest.raises(ValueError, match="Matern"):
        identify(t, x, structure, model="variational", time_kernel="se")
    with pytest.raises(ValueError, match="basis_degree"):
        identify(t, x, structure, model="variational", basis_degree=2)
    with pytest.raises(ValueError, match="`model`"):
        identify(t, x, structure, model="sparse")


def test_banded_elbo_at_the_optimal_q_is_the_collapsed_bound(two_trajectories):
    """The minibatch ELBO of the banded noise, summed over blocks, equals the collapsed bound at q = q*; and
    fit_variational with it trains (the loss falls) from the prior."""
    from phs_torch.training import fit_variational, set_optimal_variational_distribution
    from phs_torch.training.variational import banded_elbo_loss
    from torch.utils.data import TensorDataset

    estimate, joint, jacobian = two_trajectories
    position = trajectory_positions(estimate.trajectory)
    noise = BandedNoise(errors_in_variables_band(BandedJoint.from_dense(joint, 6), position, jacobian), position)
    structure = PHSStructure(2, J=[[0, 1], [-1, 0]], R=[[0, 0], [0, 0.1]])
    model = VariationalPHSModel(select_inducing_points(estimate.x_smooth, 12), structure, learn_inducing_locations=False)
    model.likelihood.noise = 1e-2
    x, y = estimate.x_smooth, estimate.dx
    with torch.no_grad():
        set_optimal_variational_distribution(model, x, y, banded_noise=noise)
        bound = float(collapsed_bound(model, x, y, banded_noise=noise))
        N = x.shape[0]
        blocks = [torch.arange(a, min(N, a + 16)) for a in range(0, N, 16)]
        total = sum(float(banded_elbo_loss(model, x, y, noise, rows)) * rows.numel() for rows in blocks) / N
    assert math.isclose(-total, bound, rel_tol=1e-9)
    rows = TensorDataset(x, y, x.new_zeros(N, 0), torch.zeros_like(x))
    fresh = VariationalPHSModel(select_inducing_points(x, 12), PHSStructure(2, J=[[0, 1], [-1, 0]], R=[[0, 0], [0, 0.1]]),
                                learn_inducing_locations=False)
    result = fit_variational(fresh, rows, epochs=30, batch_size=16, lr=0.01, banded_noise=noise, warm_start_points=None)
    assert result.losses[-1] < result.losses[0] - 0.5


def test_identify_variational_widens_its_drift_posterior_to_cover_the_smoothing_bias(suite_case, monkeypatch):
    """The suite's Duffing oscillator (10 % noise, about 25 samples per period: the time-GP's smoothing bias is a
    sizeable part of its derivative error): q(v) widened by the plug-in bias keeps its mean and gains a rank-one
    covariance term; at every state (the training states and states off them) the drift's posterior variance grows
    by the square of the shift that the plug-in bias makes in its mean (recomputed here from its definition:
    q(v)'s optimum for the targets less the twiced plug-in, the estimator applied to its smoothed states and to
    theirs); its errors against the true vector field are then about its std
    (RMS z near 1, both components), while q(v) as fitted is narrower than its errors."""
    identify_module = importlib.import_module("phs_torch.training.identify")  # (the package exports the function)
    seen = {}
    widen = identify_module.cover_smoothing_bias

    def recording(model, problem, noise, time_kernel, window):
        q = model.variational_strategy.variational_distribution
        seen.update(mean=q.mean.detach().clone(), covariance=q.covariance_matrix.detach().clone(), problem=problem,
                    noise=noise, time_kernel=time_kernel, window=window)
        return widen(model, problem, noise, time_kernel, window)

    monkeypatch.setattr(identify_module, "cover_smoothing_bias", recording)
    case = suite_case("duffing")
    data = case.training_data(0)
    t, x, u = [d.t for d in data], [d.x for d in data], [d.u for d in data]
    structure = case.make_structure()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(t, x, structure, u=u, model="variational", num_inducing=64, band=8)
    assert ident.info["bias_inflation"] > 1.2
    model, X = ident.model, torch.cat(x)
    q = model.variational_strategy.variational_distribution
    mean, covariance = q.mean.detach().clone(), q.covariance_matrix.detach().clone()
    assert torch.allclose(mean, seen["mean"], rtol=1e-9, atol=1e-12)
    added = torch.linalg.eigvalsh(covariance - seen["covariance"])
    assert float(added[-1]) > 0 and float(added[:-1].abs().max()) < 1e-8 * float(added[-1])
    # the shift of the drift's posterior mean that the plug-in bias makes, from its definition
    problem, noise = seen["problem"], seen["noise"]
    estimate = problem.estimate
    options = dict(kind=seen["time_kernel"], window=seen["window"], band=noise.band.shape[1] - 1,
                   hyperparameters=estimate.hyperparameters)
    times = estimate.split(estimate.t)
    once, _ = estimate_derivatives_matern(times, estimate.split(estimate.x_smooth), **options)
    twice, _ = estimate_derivatives_matern(times, once.split(once.x_smooth), **options)
    bias = problem.standardisation.derivatives(2 * (once.dx - estimate.dx) - (twice.dx - once.dx))
    gen = torch.Generator().manual_seed(1)
    states = torch.cat([problem.X, problem.X[::7] + 0.1 * torch.randn(problem.X[::7].shape, generator=gen, dtype=D64)])

    def drift(q_mean, q_covariance):
        model.set_variational_distribution(q_mean, q_covariance)
        model.eval()
        with torch.no_grad():
            return model._model_derivative(states, None, True)

    with torch.no_grad():
        y = model.regression_targets(problem.X, problem.DX, problem.U)
        collapsed.set_optimal_variational_distribution(model, problem.X, y - bias, banded_noise=noise)
    shifted, _ = drift(model.variational_strategy.variational_distribution.mean.detach().clone(), seen["covariance"])
    fitted_mean, fitted_var = drift(seen["mean"], seen["covariance"])
    _, widened_var = drift(mean, covariance)
    expected = fitted_var + (shifted - fitted_mean).square()
    assert torch.allclose(widened_var, expected, rtol=1e-6, atol=1e-12 * float(expected.max()))
    z = {}
    for name, cov in (("widened", covariance), ("fitted", seen["covariance"])):
        model.set_variational_distribution(mean, cov)
        model.eval()
        with torch.no_grad():
            prediction, variance = model.predict_derivative(X, None, return_var=True)
        z[name] = ((prediction - case.system.derivative(X, None)) / variance.sqrt()).square().mean(0).sqrt()
    assert bool(((z["widened"] > 0.7) & (z["widened"] < 1.3)).all()), z
    assert float(z["fitted"].max()) > 1.05, z


def test_the_band_built_in_chunks_equals_the_band_built_at_once(two_trajectories, monkeypatch):
    """Chunks of rows (here 7, across the trajectories' boundary) give the band of one chunk bit for bit."""
    import phs_torch.noise.banded as banded

    estimate, dense, jacobian = two_trajectories
    joint, position = BandedJoint.from_dense(dense, 9), trajectory_positions(estimate.trajectory)
    whole = banded.errors_in_variables_band(joint, position, jacobian)
    monkeypatch.setattr(banded, "_BAND_ROWS", 7)
    assert torch.equal(banded.errors_in_variables_band(joint, position, jacobian), whole)
