"""VariationalPHSModel: inter-domain strategy vs dense formulas, optimal q vs exact GP, ELBO bound, training."""

from __future__ import annotations

import gpytorch
import pytest
import torch

from phs_torch import DiagonalDissipation, ExactPHSModel, PHSStructure
from phs_torch.data import as_dataset, prepare_data
from phs_torch.models import VariationalPHSModel, select_inducing_points
from phs_torch.sampling import sample_hamiltonians
from phs_torch.systems import magnet_hamiltonian, magnet_training_data
from phs_torch.training import fit_variational, variational_elbo_loss

DT = torch.float64


def structure(r: float = 0.1, learn: bool = False) -> PHSStructure:
    return PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, r], [False, learn]),
                        G=[[0.0], [1.0]])


def set_hyperparameters(model, lengthscale=(1.5, 1.5), outputscale=4.0) -> None:
    base = model.covar_module.base_kernel
    base.base_kernel.lengthscale = torch.tensor(lengthscale, dtype=DT)
    base.outputscale = outputscale


def grid(lo: float, hi: float, k: int) -> torch.Tensor:
    g = torch.linspace(lo, hi, k, dtype=DT)
    a, b = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([a.reshape(-1), b.reshape(-1)], -1)


def set_optimal_q(model: VariationalPHSModel, x: torch.Tensor, y: torch.Tensor, noise: torch.Tensor) -> None:
    """Closed-form optimal whitened q(v) for a Gaussian likelihood (Titsias): S = (I + A S^-1 A^T)^-1, m = S A S^-1 y."""
    kernel = model.covar_module
    Z = model.inducing_points.detach()
    jitter = model.variational_strategy.jitter_val
    with torch.no_grad():
        L = torch.linalg.cholesky(kernel.hamiltonian_covariance(Z, Z) + jitter * torch.eye(len(Z), dtype=DT))
        A = torch.linalg.solve_triangular(L, kernel.hamiltonian_cross_covariance(Z, x), upper=False)
        precision = torch.eye(len(Z), dtype=DT) + (A / noise) @ A.T
        S = torch.linalg.inv(precision)
        m = S @ (A @ (y / noise))
        dist = model.variational_strategy._variational_distribution
        dist.variational_mean.copy_(m)
        dist.chol_variational_covar.copy_(torch.linalg.cholesky(0.5 * (S + S.T)))
        model.variational_strategy.variational_params_initialized.fill_(1)


@pytest.fixture(scope="module")
def small_data():
    gen = torch.Generator().manual_seed(0)
    x = 2.5 * torch.rand(60, 2, generator=gen, dtype=DT) * 2 - 2.5
    s = structure()
    grad = torch.stack([x[:, 0] - 2 * torch.sin(x[:, 0]), x[:, 1]], -1)
    A = s.interconnection().detach()
    y = grad @ A.T + 0.05 * torch.randn(x.shape, generator=gen, dtype=DT)
    return x, y


def test_predictive_matches_dense_formulas(small_data):
    x, _ = small_data
    Z = select_inducing_points(x, 12)
    model = VariationalPHSModel(Z, structure(), variational_distribution="cholesky")
    set_hyperparameters(model)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        dist = model.variational_strategy._variational_distribution
        dist.variational_mean.copy_(torch.randn(12, generator=gen, dtype=DT))
        dist.chol_variational_covar.copy_(torch.tril(0.3 * torch.randn(12, 12, generator=gen, dtype=DT)) + 0.5 * torch.eye(12, dtype=DT))
        model.variational_strategy.variational_params_initialized.fill_(1)
    model.eval()
    xt = x[:7]
    out = model(xt)
    kernel = model.covar_module
    jitter = model.variational_strategy.jitter_val
    with torch.no_grad():
        Kuu = kernel.hamiltonian_covariance(Z, Z) + jitter * torch.eye(12, dtype=DT)
        L = torch.linalg.cholesky(Kuu)
        Kuf = kernel.hamiltonian_cross_covariance(Z, xt)
        Kff = kernel(xt).to_dense() + jitter * torch.eye(14, dtype=DT)
        m = dist.variational_mean
        Ls = dist.chol_variational_covar.tril()
        Linv_Kuf = torch.linalg.solve_triangular(L, Kuf, upper=False)
        mean = Linv_Kuf.T @ m
        cov = Kff - Linv_Kuf.T @ Linv_Kuf + Linv_Kuf.T @ (Ls @ Ls.T) @ Linv_Kuf
        torch.testing.assert_close(out.mean.detach(), mean, rtol=0, atol=1e-10)
        torch.testing.assert_close(out.covariance_matrix.detach(), cov, rtol=0, atol=1e-9)
        # the shared prediction interface gives the same f
        f_mean, f_var = model.predict_derivative(xt, return_var=True)
        torch.testing.assert_close(f_mean.reshape(-1), mean, rtol=0, atol=1e-10)
        torch.testing.assert_close(f_var.reshape(-1), (cov - jitter * torch.eye(14, dtype=DT)).diagonal(), rtol=0, atol=1e-9)


def _base(kind: str):
    if kind == "se":
        return None
    return gpytorch.kernels.ScaleKernel(gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=2)).to(DT)


@pytest.mark.parametrize("kind", ["se", "matern52"])
def test_dense_inducing_grid_with_optimal_q_reproduces_the_exact_posterior(small_data, kind):
    """Also for the Matern-5/2 prior on H, whose closed-form cross-covariances both models use; its rougher paths
    need a denser grid (the error falls from 0.39 at 15 x 15 to 0.20 at 25 x 25 and 0.05 at 35 x 35)."""
    x, y = small_data
    noise = 0.05**2
    exact = ExactPHSModel(x, y, structure(), initialize=False, base_kernel=_base(kind))
    set_hyperparameters(exact)
    exact.likelihood.noise = noise
    exact.eval()
    Z = grid(-3.5, 3.5, 15 if kind == "se" else 35)  # 225 (1225) inducing values of H cover the data region densely
    model = VariationalPHSModel(Z, structure(), variational_distribution="cholesky", base_kernel=_base(kind))
    set_hyperparameters(model)
    set_optimal_q(model, x, y.reshape(-1), torch.full((120,), noise, dtype=DT))
    model.eval()
    xt = grid(-2.0, 2.0, 9)
    with torch.no_grad():
        H_e, v_e = exact.predict_hamiltonian(xt, return_var=True)
        H_v, v_v = model.predict_hamiltonian(xt, return_var=True)
        f_e = exact.predict_derivative(xt)
        f_v = model.predict_derivative(xt)
    # H is identified up to a constant (the data see only grad H): compare centred values
    tol = 2e-2 if kind == "se" else 6e-2
    torch.testing.assert_close(H_v - H_v.mean(), H_e - H_e.mean(), rtol=0, atol=tol)
    torch.testing.assert_close(f_v, f_e, rtol=0, atol=tol)
    assert float((f_v - f_e).abs().max()) < tol * float(f_e.abs().max())


def test_elbo_is_a_lower_bound_of_the_exact_marginal_likelihood(small_data):
    x, y = small_data
    noise = 0.05**2
    exact = ExactPHSModel(x, y, structure(), initialize=False)
    set_hyperparameters(exact)
    exact.likelihood.noise = noise
    exact.train()
    with torch.no_grad():
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(exact.likelihood, exact)
        exact_mll = float(mll(exact(x), exact.train_targets))  # per output
    elbos = []
    for Z in (select_inducing_points(x, 20), grid(-3.5, 3.5, 15)):
        model = VariationalPHSModel(Z, structure(), variational_distribution="cholesky")
        set_hyperparameters(model)
        model.likelihood.noise = noise
        set_optimal_q(model, x, y.reshape(-1), torch.full((120,), noise, dtype=DT))
        model.train()
        mll_v = gpytorch.mlls.VariationalELBO(model.likelihood, model, num_data=120)
        with torch.no_grad():
            elbos.append(-float(variational_elbo_loss(model, mll_v, x, y)))
    assert max(elbos) <= exact_mll + 1e-9
    # more inducing values tighten the bound; 225 of them on a dense grid make it nearly exact
    assert elbos[1] > elbos[0]
    assert elbos[1] > exact_mll - 0.05


def test_predictions_are_consistent(small_data):
    x, y = small_data
    model = VariationalPHSModel(select_inducing_points(x, 16), structure(), variational_distribution="cholesky")
    set_hyperparameters(model)
    set_optimal_q(model, x, y.reshape(-1), torch.full((120,), 0.05**2, dtype=DT))
    model.eval()
    xt = x[:5].clone().requires_grad_(True)
    H = model.predict_hamiltonian(xt)
    (grad,) = torch.autograd.grad(H.sum(), xt)
    torch.testing.assert_close(model.predict_gradient(x[:5]), grad, rtol=0, atol=1e-10)
    A = model.structure.interconnection().detach()
    torch.testing.assert_close(model.predict_derivative(x[:5]), grad @ A.T, rtol=0, atol=1e-10)
    y_out = model.predict_output(x[:5])
    torch.testing.assert_close(y_out, grad[:, 1:2], rtol=0, atol=1e-10)
    _, var = model.predict_hamiltonian(x[:5], return_var=True)
    assert bool((var >= 0).all())


def test_training_recovers_the_damping_on_the_magnet_case():
    data = magnet_training_data(num_points=251, t_end=25.0, seed=0)
    prepared = prepare_data(data.t, data.x, u=data.u)
    s = structure(r=1.0, learn=True)
    model = VariationalPHSModel(select_inducing_points(prepared.x, 64), s)
    dataset = as_dataset(prepared)
    from phs_torch.models.initialization import initialize_from_data

    initialize_from_data(model.covar_module, model.likelihood, prepared.x, s.drift_targets(prepared.x, prepared.dx, prepared.u))
    result = fit_variational(model, dataset, epochs=600, batch_size=251)
    assert result.losses[-1] < result.losses[0]
    r = float(model.structure.dissipation()[1, 1])
    assert abs(r - 0.1) < 0.015, r
    g = grid(-2.5, 2.5, 11)
    H = model.predict_hamiltonian(g).detach()
    Ht = magnet_hamiltonian(g)
    assert float(((H - H.mean()) - (Ht - Ht.mean())).pow(2).mean().sqrt()) < 0.3


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="inducing_points"):
        VariationalPHSModel(torch.zeros(5, 3, dtype=DT), structure())
    with pytest.raises(ValueError, match="inducing_points"):
        VariationalPHSModel(torch.full((5, 2), float("nan"), dtype=DT), structure())
    with pytest.raises(ValueError, match="variational_distribution"):
        VariationalPHSModel(torch.zeros(5, 2, dtype=DT), structure(), variational_distribution="meanfield")
    with pytest.raises(ValueError, match="num_inducing"):
        select_inducing_points(torch.zeros(5, 2, dtype=DT), 0)
    model = VariationalPHSModel(torch.randn(5, 2, dtype=DT), structure())
    with pytest.raises(RuntimeError, match="eval"):
        model.predict_hamiltonian(torch.zeros(3, 2, dtype=DT))


def test_collapsed_bound_equals_the_elbo_at_the_optimal_q_and_bounds_it_otherwise(small_data):
    from phs_torch.training import collapsed_bound, set_optimal_variational_distribution

    x, y = small_data
    noise = torch.full_like(y, 0.05**2)
    model = VariationalPHSModel(select_inducing_points(x, 20), structure(), variational_distribution="cholesky")
    set_hyperparameters(model)
    model.likelihood.noise = 1e-4
    mll = gpytorch.mlls.VariationalELBO(model.likelihood, model, num_data=120)
    model.train()
    with torch.no_grad():
        bound = float(collapsed_bound(model, x, y, noise, chunk=7))  # chunks of 7 points: accumulation tested too
        elbo_prior_q = -float(variational_elbo_loss(model, mll, x, y, noise))
    set_optimal_variational_distribution(model, x, y, noise)
    model.train()
    with torch.no_grad():
        elbo_optimal_q = -float(variational_elbo_loss(model, mll, x, y, noise))
    assert elbo_prior_q < bound
    assert abs(elbo_optimal_q - bound) < 1e-8


def test_collapsed_fit_and_warm_started_minibatches_recover_the_damping():
    from phs_torch.models.initialization import initialize_from_data
    from phs_torch.training import fit_collapsed

    data = magnet_training_data(num_points=251, t_end=25.0, seed=0)
    prepared = prepare_data(data.t, data.x, u=data.u)
    for warm in (False, True):
        s = structure(r=1.0, learn=True)
        model = VariationalPHSModel(select_inducing_points(prepared.x, 64), s)
        dataset = as_dataset(prepared)
        initialize_from_data(model.covar_module, model.likelihood, prepared.x, s.drift_targets(prepared.x, prepared.dx, prepared.u))
        if warm:
            result = fit_variational(model, dataset, epochs=5, batch_size=64, lr=0.003, natural_lr=0.02,
                                     warm_start_points=200)
            assert result.epochs == 5
        else:
            fit_collapsed(model, dataset, max_iter=100)
        r = float(model.structure.dissipation()[1, 1])
        assert abs(r - 0.1) < 0.012, (warm, r)


def test_sample_paths_from_q_match_the_variational_posterior(small_data):
    """Monte Carlo moments of pathwise samples from q(u) vs the model's H mean and variance; every
    sample is a port-Hamiltonian vector field (closed-form gradient = autograd)."""
    x, y = small_data
    model = VariationalPHSModel(select_inducing_points(x, 16), structure(), variational_distribution="cholesky")
    set_hyperparameters(model)
    set_optimal_q(model, x, y.reshape(-1), torch.full((120,), 0.05**2, dtype=DT))
    model.eval()
    xt = grid(-2.0, 2.0, 5)
    samples = sample_hamiltonians(model, 4000, num_features=4096, frequencies="quadrature", seed=0)
    with torch.no_grad():
        H = samples(xt)  # (S, 25)
        mean, var = model.predict_hamiltonian(xt, return_var=True)
    se = (var / 4000).sqrt()
    assert float(((H.mean(0) - mean).abs() / se).max()) < 4.5
    ratio = H.var(0) / var
    assert float((ratio - 1).abs().max()) < 0.15
    # the same seed gives the same paths; gradients: closed form == autograd; a sample field is a PHS
    again = sample_hamiltonians(model, 4000, num_features=4096, frequencies="quadrature", seed=0)
    torch.testing.assert_close(again(xt), H)
    small = sample_hamiltonians(model, 8, seed=1)
    xs = xt.expand(8, *xt.shape).clone()
    torch.testing.assert_close(small.gradient(xs), small.gradient(xs, method="autograd"), rtol=0, atol=1e-10)
    R = model.structure.dissipation().detach()
    g = small.gradient(xs)
    torch.testing.assert_close(small.power_balance(xs), -torch.einsum("sbi,ij,sbj->sb", g, R, g), rtol=0, atol=1e-12)


@pytest.mark.slow  # a study (tens of seconds); the default run keeps the sparse model's recovery on the magnet and the
# exact model's on these four states (test_model.py)
def test_four_states_two_inputs_recover_the_damping():
    """n = 4, m = 2 (two coupled mass-spring-dampers, 4 x 101 points, std 0.05 noise): the sparse model
    (M = 96, collapsed warm start, then minibatch epochs) learns d = (0.1, 0.2) and predicts dx/dt.
    Measured: d = (0.1016, 0.2008); dx/dt RMSE 0.043 at held-out states (std of dx/dt 0.86)."""
    from phs_torch.systems import coupled_msd, coupled_msd_data
    from phs_torch.models.initialization import initialize_from_data

    arrays = coupled_msd_data()
    t, x, u, k = (torch.as_tensor(arrays[key]) for key in ("t", "x", "u", "trajectory"))
    parts = [k == j for j in range(int(k.max()) + 1)]
    prepared = prepare_data([t[p] for p in parts], [x[p] for p in parts], u=[u[p] for p in parts])
    true = coupled_msd()
    eye, zero = torch.eye(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64)
    s = PHSStructure(4, J=true.structure.skew(),
                     R=DiagonalDissipation(4, [0.0, 0.0, 1.0, 1.0], learnable=[False, False, True, True]),
                     G=torch.cat([zero, eye], 0))
    model = VariationalPHSModel(select_inducing_points(prepared.x, 96), s)
    dataset = as_dataset(prepared)
    initialize_from_data(model.covar_module, model.likelihood, prepared.x, s.drift_targets(prepared.x, prepared.dx, prepared.u))
    fit_variational(model, dataset, epochs=3, batch_size=100, lr=0.003, natural_lr=0.02, warm_start_points=404)
    d = s.dissipation().diagonal().detach()
    assert d[:2].tolist() == [0.0, 0.0]
    assert float(d[2]) == pytest.approx(0.1, rel=0.1), d
    assert float(d[3]) == pytest.approx(0.2, rel=0.1), d
    # held-out states: the mean vector field against the true one
    model.eval()
    gen = torch.Generator().manual_seed(5)
    x_test = prepared.x[torch.randperm(prepared.num_points, generator=gen)[:50]] + 0.05 * torch.randn(50, 4, generator=gen, dtype=torch.float64)
    u_test = torch.zeros(50, 2, dtype=torch.float64)
    with torch.no_grad():
        f = model.predict_derivative(x_test, u_test)
        f_true = true.derivative(x_test, u_test)
    err = float((f - f_true).pow(2).mean().sqrt())
    assert err < 0.1 * float(f_true.std()), (err, float(f_true.std()))


def test_collapsed_multi_start_escapes_the_zero_damping_optimum():
    """M = 64 on a random 250 of the paper's 501 points: from r = 1 the collapsed fit ends at r ~ 0
    (measured 1e-109, bound 0.015 per output below the other optimum); a second start from r = 0.1
    finds r = 0.095, and the multi-start fit keeps it whatever the order."""
    from phs_torch.models.initialization import initialize_from_data
    from phs_torch.training import fit_collapsed

    data = magnet_training_data(seed=0)
    prepared = prepare_data(data.t, data.x, u=data.u)
    sub = prepared.subset(torch.randperm(501, generator=torch.Generator().manual_seed(0))[:250])

    def fresh():
        s = structure(r=1.0, learn=True)
        model = VariationalPHSModel(select_inducing_points(sub.x, 64, seed=0), s, learn_inducing_locations=False)
        dataset = as_dataset(sub)
        initialize_from_data(model.covar_module, model.likelihood, sub.x, s.drift_targets(sub.x, sub.dx, sub.u))
        return model, dataset

    def keep(model):
        pass

    def small_damping(model):
        model.structure.R.entries.learned = 0.1

    single = {}
    for start in (keep, small_damping):
        model, dataset = fresh()
        start(model)
        result = fit_collapsed(model, dataset)
        single[start.__name__] = (result.loss, float(model.structure.dissipation()[1, 1]))
    assert single["keep"][1] < 1e-3
    assert single["small_damping"][1] == pytest.approx(0.1, rel=0.1)
    assert single["small_damping"][0] < single["keep"][0] - 0.005
    for starts in ([keep, small_damping], [small_damping, keep]):
        model, dataset = fresh()
        result = fit_collapsed(model, dataset, starts=starts)
        assert not model.training
        assert result.loss == pytest.approx(single["small_damping"][0], abs=1e-10)
        assert float(model.structure.dissipation()[1, 1]) == pytest.approx(single["small_damping"][1], rel=1e-8)


def test_collapsed_fit_keeps_its_best_point_when_a_step_loses_positive_definiteness(small_data, monkeypatch):
    """A line-search trial whose K_uu is not PD (raised on the 4th evaluation here) ends the fit at the best point
    evaluated so far, with a warning, instead of raising out of L-BFGS."""
    import phs_torch.training.collapsed as collapsed_module
    from linear_operator.utils.errors import NotPSDError

    from phs_torch.training import fit_collapsed

    x, y = small_data
    dataset = torch.utils.data.TensorDataset(x, y, torch.zeros(x.shape[0], 0, dtype=DT), torch.full_like(y, 0.05**2))
    model = VariationalPHSModel(select_inducing_points(x, 20), structure(r=1.0, learn=True))
    set_hyperparameters(model)
    from phs_torch.training import split_variational_parameters

    hyper = split_variational_parameters(model)[1]  # what L-BFGS moves (q(v) is set to its optimum afterwards)
    calls, seen = {"n": 0}, []
    original = collapsed_module.collapsed_bound

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise NotPSDError("Matrix not positive definite after repeatedly adding jitter up to 1.0e-06.")
        out = original(*args, **kwargs)
        seen.append((float(out.detach()), [p.detach().clone() for p in hyper]))
        return out

    monkeypatch.setattr(collapsed_module, "collapsed_bound", failing)
    with pytest.warns(RuntimeWarning, match="a step at evaluation 4 failed .*NotPSDError.*kept the best point"):
        result = fit_collapsed(model, dataset, max_iter=20)
    best_bound, best_params = max(seen, key=lambda e: e[0])
    assert result.evaluations == 3 and len(seen) == 3 and seen[0][0] < best_bound
    assert all(torch.equal(p.detach(), b) for p, b in zip(hyper, best_params))
