"""The robust identification path: the joint time-GP error model (Monte Carlo vs closed form), the
errors-in-variables covariance (vs the dense linear map), the Matern kernel's derivatives (vs autograd),
the standardised structure (a congruence), the polynomial pre-fit (learned vs true entries), the
warnings for entries at a bound, the DiagonalDissipation start, and identify() end to end: learned vs
true damping, unit invariance (x scaled by 1e8, t by 1e3), calibrated bands."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from torchdiffeq import odeint

from phs_torch.bands import sample_identified
from phs_torch.derivatives import TimeGPJoint, joint_posterior, stationary_terms
from phs_torch.models import ExactPHSModel
from phs_torch.noise import DenseNoiseGaussianLikelihood, errors_in_variables_covariance
from phs_torch.structure import (
    DiagonalDissipation,
    PHSStructure,
    Standardisation,
    StandardisedStructure,
)
from phs_torch.training import boundary_messages, fit_exact, identify, prefit_structure
from phs_torch.training.prefit import polynomial_gradients

D64 = torch.float64
J2 = [[0.0, 1.0], [-1.0, 0.0]]


def test_joint_posterior_matches_monte_carlo():
    """Posterior errors of (x, dx) for draws from the SE prior have the covariances of joint_posterior."""
    gen = torch.Generator().manual_seed(0)
    N, ell, sf2, s2 = 25, 0.7, 1.3, 0.05
    s = torch.linspace(0, 5, N, dtype=D64)
    K, Dm, K2 = stationary_terms("se", s[:, None] - s[None], torch.tensor(ell, dtype=D64), torch.tensor(sf2, dtype=D64))
    prior = torch.cat([torch.cat([K, Dm.T], 1), torch.cat([Dm, K2], 1)])
    L = torch.linalg.cholesky(prior + 1e-10 * torch.eye(2 * N, dtype=D64))
    z = (L @ torch.randn(2 * N, 4000, generator=gen, dtype=D64)).T  # (draws, 2N)
    y = z[:, :N] + math.sqrt(s2) * torch.randn(4000, N, generator=gen, dtype=D64)
    one = lambda v: torch.tensor([v], dtype=D64)
    post = joint_posterior("se", s, y, one(ell).expand(4000), one(sf2).expand(4000), one(s2).expand(4000), torch.zeros(4000, dtype=D64))
    ex, ed = post["x"] - z[:, :N], post["dx"] - z[:, N:]
    for emp, ref in ((ex.T @ ex / 4000, post["Cxx"][0]), (ed.T @ ex / 4000, post["Cdx"][0]), (ed.T @ ed / 4000, post["Cdd"][0])):
        assert float((emp - ref).norm() / ref.norm()) < 0.1


@pytest.mark.parametrize("kind", ["se", "matern52", "matern72"])
def test_kernel_derivatives_against_autograd(kind):
    tau = torch.linspace(-2, 2, 41, dtype=D64).requires_grad_(True)
    k, k1, mk2 = stationary_terms(kind, tau, torch.tensor(0.8, dtype=D64), torch.tensor(1.7, dtype=D64))
    (g,) = torch.autograd.grad(k.sum(), tau, create_graph=True)
    (h,) = torch.autograd.grad(g.sum(), tau)
    away = tau.detach().abs() > 1e-6  # |tau| is not twice differentiable by autograd at 0
    assert torch.allclose(k1.detach()[away], g.detach()[away], atol=1e-10)
    assert torch.allclose(mk2.detach()[away], -h[away], atol=1e-9)


def test_errors_in_variables_covariance_is_the_linear_map_of_the_joint():
    """Sigma = [I, -Jf] C [I, -Jf]^T for the joint covariance C of (e_d, e_x), components independent."""
    gen = torch.Generator().manual_seed(1)
    N, n = 6, 2
    blocks = [(lambda M: M @ M.T)(torch.randn(2 * N, 2 * N, generator=gen, dtype=D64)) for _ in range(n)]
    joint = TimeGPJoint([torch.stack([b[N:, N:] for b in blocks])], [torch.stack([b[:N, N:] for b in blocks])],
                        [torch.stack([b[:N, :N] for b in blocks])])
    Jf = torch.randn(N, n, n, generator=gen, dtype=D64)
    C = torch.zeros(2 * N * n, 2 * N * n, dtype=D64)
    for j, b in enumerate(blocks):
        idx = torch.cat([torch.arange(N) * n + j, N * n + torch.arange(N) * n + j])
        C[idx[:, None], idx[None, :]] = b
    T = torch.zeros(N * n, 2 * N * n, dtype=D64)
    T[:, : N * n] = torch.eye(N * n, dtype=D64)
    for p in range(N):
        T[p * n : (p + 1) * n, N * n + p * n : N * n + (p + 1) * n] = -Jf[p]
    reference = T @ C @ T.T
    assert torch.allclose(errors_in_variables_covariance(joint, Jf), reference, atol=1e-10 * float(reference.abs().max()))
    with pytest.raises(ValueError, match="`jacobian` must have shape"):
        errors_in_variables_covariance(joint, Jf[:-1])


def test_dense_noise_likelihood_adds_the_fixed_covariance_at_the_training_outputs():
    gen = torch.Generator().manual_seed(2)
    x, dx = torch.randn(5, 2, generator=gen, dtype=D64), torch.randn(5, 2, generator=gen, dtype=D64)
    M = torch.randn(10, 10, generator=gen, dtype=D64)
    Sigma = M @ M.T
    model = ExactPHSModel(x, dx, PHSStructure(2, J=J2), likelihood=DenseNoiseGaussianLikelihood(Sigma))
    plain = ExactPHSModel(x, dx, PHSStructure(2, J=J2), noise=torch.zeros(5, 2, dtype=D64))
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if "fixed_covariance" not in k}, strict=False)
    K = model.training_covariance() - Sigma - model.likelihood.noise * torch.eye(10, dtype=D64)
    assert torch.allclose(K, plain.covar_module(x).to_dense(), atol=1e-10)


def test_dense_noise_scale_is_learned_by_the_marginal_likelihood():
    """Derivatives of a harmonic oscillator with noise drawn from c Sigma (c = 0.3, Sigma dense, correlated along
    the trajectory): the learned scale recovers c, and the noise at the training outputs is c Sigma + s0^2 I."""
    gen = torch.Generator().manual_seed(3)
    N, c_true = 150, 0.3
    th = torch.linspace(0, 4 * math.pi, N, dtype=D64)
    x = torch.stack([1.5 * torch.cos(th), 1.5 * torch.sin(th)], -1)
    dx = x @ torch.tensor(J2, dtype=D64).T  # J grad H, H = |x|^2 / 2
    lag = (torch.arange(N)[:, None] - torch.arange(N)[None]).abs().to(D64)
    Sigma = torch.kron(0.05 * torch.exp(-lag / 4), torch.eye(2, dtype=D64))  # point-major (N 2, N 2)
    e = torch.linalg.cholesky(c_true * Sigma) @ torch.randn(2 * N, generator=gen, dtype=D64)
    model = ExactPHSModel(x, dx + e.view(N, 2), PHSStructure(2, J=J2),
                          likelihood=DenseNoiseGaussianLikelihood(Sigma, learn_scale=True))
    with torch.no_grad():
        model.likelihood.noise = 1e-4
    assert float(model.likelihood.covariance_scale) == 1.0  # the start
    fit_exact(model, check_bounds=False, start="given")
    c = float(model.likelihood.covariance_scale.detach())
    assert abs(c - c_true) < 0.3 * c_true, c
    noise = model.likelihood._shaped_noise_covar(torch.Size([2 * N])).to_dense()
    assert torch.allclose(noise, c * Sigma + model.likelihood.noise.detach() * torch.eye(2 * N, dtype=D64), atol=1e-12)
    fixed = DenseNoiseGaussianLikelihood(Sigma)
    assert float(fixed.covariance_scale) == 1.0 and not any("scale" in k for k, _ in fixed.named_parameters())


def test_standardised_structure_is_a_congruence():
    s = PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 0.3], [False, True]), G=[[0.0], [2.0]])
    st = Standardisation(torch.tensor([0.1, -0.2], dtype=D64), torch.tensor([2.0, 0.5], dtype=D64), 0.7, 1.9)
    w = StandardisedStructure(s, st)
    Dinv = torch.diag(1 / st.D)
    assert torch.allclose(w.interconnection(), st.c * st.T * Dinv @ s.interconnection() @ Dinv)
    assert torch.allclose(w.skew(), -w.skew().T)
    xs = torch.randn(3, 2, dtype=D64)
    assert torch.allclose(w.input_matrix(xs), (st.T / st.D)[:, None] * s.input_matrix(st.data_states(xs)))
    assert {n for n, _ in w.named_parameters()} and all(p in set(w.parameters()) for p in s.parameters())


def test_polynomial_gradients_against_autograd():
    z = torch.randn(7, 3, dtype=D64, requires_grad=True)
    g = polynomial_gradients(z.detach(), 3)
    assert g.shape == (7, 3 + 6 + 10, 3)
    monomial = z[:, 0] * z[:, 1].pow(2)  # degree 3 combination (0, 1, 1): index 3 + 6 + 3
    (ref,) = torch.autograd.grad(monomial.sum(), z)
    assert torch.allclose(g[:, 12], ref)


def _pendulum(noise: float, seed: int, t_end: float = 20.0, points: int = 201):
    def f(t, x):
        return torch.stack([x[..., 1], -2 * torch.sin(x[..., 0]) - 0.2 * x[..., 1]], -1)

    t = torch.linspace(0, t_end, points, dtype=D64)
    x = odeint(f, torch.tensor([2.0, 0.0], dtype=D64), t, rtol=1e-9, atol=1e-11)
    gen = torch.Generator().manual_seed(seed)
    return f, t, x, x + noise * x.std(0) * torch.randn(x.shape, generator=gen, dtype=D64)


def test_prefit_finds_the_true_damping_from_a_wrong_start():
    _, t, x, _ = _pendulum(0.0, 0)
    dx = torch.stack([x[:, 1], -2 * torch.sin(x[:, 0]) - 0.2 * x[:, 1]], -1)
    s = PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 5.0], [False, True]))
    result = prefit_structure(s, x, dx, degree=6)
    assert float(s.dissipation()[1, 1]) == pytest.approx(0.2, rel=0.02) and not result.warnings
    assert result.jacobian.shape == (201, 2, 2)
    flat = PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.3, 0.3], [True, True]))  # R_11 has no effect in range
    assert any("poorly identified" in m or "not identified" in m for m in prefit_structure(flat, x, dx, degree=6).warnings)


def test_an_entry_at_its_bound_is_named():
    s = PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 1e-13], [False, True]))
    assert len(boundary_messages(s)) == 1 and "entry R[2,2] ended at its lower bound 0" in boundary_messages(s)[0]
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(30, 2, generator=gen, dtype=D64)
    model = ExactPHSModel(x, x @ torch.tensor(J2, dtype=D64).T, PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 0.5], [False, True])))
    with pytest.warns(UserWarning, match=r"ended at its lower bound 0"):  # undamped data: the damping goes to 0
        fit_exact(model)


def test_a_state_dependent_parameter_at_its_bound_is_named():
    import gpytorch

    class Damping(gpytorch.Module):  # R(x) = diag(0, c (1 + x_1^2)), c >= 0
        def __init__(self) -> None:
            super().__init__()
            self.register_parameter("raw_c", torch.nn.Parameter(torch.tensor(-40.0, dtype=D64)))
            self.register_constraint("raw_c", gpytorch.constraints.Positive())

        def forward(self, x):
            c = self.raw_c_constraint.transform(self.raw_c)
            out = torch.zeros(*x.shape[:-1], 2, 2, dtype=x.dtype)
            out[..., 1, 1] = c * (1 + x[..., 0] ** 2)
            return out

    messages = boundary_messages(PHSStructure(2, J=J2, R=Damping()))
    assert len(messages) == 1 and "entry R.raw_c[0] ended at its lower bound 0" in messages[0]


def test_learnable_damping_without_a_value_starts_at_one():
    assert DiagonalDissipation(2, learnable=[False, True])().diagonal().tolist() == pytest.approx([0.0, 1.0])
    with pytest.warns(UserWarning, match=r"learnable R entries \[1\] start at 0"):
        assert float(DiagonalDissipation(2, [0.0, 0.0], [False, True])()[1, 1]) == pytest.approx(1.0)


@pytest.fixture(scope="module")
def identified():
    f, t, x, noisy = _pendulum(0.03, 0)
    s = PHSStructure(2, J=J2, R=DiagonalDissipation(2, learnable=[False, True]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return f, t, noisy, s, identify(t, noisy, s)


def test_identify_learns_the_damping_and_h(identified):
    f, t, noisy, s, ident = identified
    assert float(s.dissipation()[1, 1]) == pytest.approx(0.2, rel=0.05) and ident.warnings == []
    x = torch.tensor([[0.5, 0.3], [1.0, -0.5], [-1.2, 0.8]], dtype=D64)
    H = ident.hamiltonian(x)
    truth = x[:, 1] ** 2 / 2 + 2 * (1 - torch.cos(x[:, 0]))
    assert torch.allclose(H - H[0], truth - truth[0], atol=0.03)
    tt = torch.linspace(0, 10, 101, dtype=D64)
    x0 = torch.tensor([1.5, 0.0], dtype=D64)
    xtrue = odeint(f, x0, tt, rtol=1e-9, atol=1e-11)
    assert float((ident.rollout(x0, tt) - xtrue).pow(2).mean().sqrt()) < 0.03
    samples = sample_identified(ident, x0, tt, num_samples=32, seed=0)
    lo, hi = samples.quantile(0.025, 1), samples.quantile(0.975, 1)
    assert samples.shape == (101, 32, 2) and float(((xtrue >= lo) & (xtrue <= hi)).double().mean()) > 0.8


def test_bands_above_the_training_energies_are_flagged(identified):
    """relative_energy against the true H on the smoothed training states; sample_identified warns exactly when
    the band's median rises above the training data's energies."""
    _, _, _, _, ident = identified

    def true_h(x):
        return x[..., 1] ** 2 / 2 + 2 * (1 - torch.cos(x[..., 0]))

    Ht = true_h(ident.estimate.x_smooth)
    x = torch.tensor([[2.8, 0.0], [0.5, 0.5], [0.0, 0.0]], dtype=D64)
    expected = (true_h(x) - Ht.min()) / (Ht.max() - Ht.min())
    got = ident.relative_energy(x)
    assert torch.allclose(got[1:], expected[1:], atol=0.01)  # inside: H is learned
    assert float(got[0]) == pytest.approx(float(expected[0]), rel=0.05)  # above the data: H is extrapolated
    assert float(ident.relative_energy(x[:1])) > 1.2  # above any training state
    tt = torch.linspace(0, 2, 21, dtype=D64)
    with pytest.warns(UserWarning, match="energies above the training data's"):
        sample_identified(ident, x[0], tt, num_samples=8, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sample_identified(ident, torch.tensor([1.0, 0.0], dtype=D64), tt, num_samples=8, seed=0)
        sample_identified(ident, x[0], tt, num_samples=8, seed=0, warn_energy=None, warn_distance=None)


def test_identification_computes_its_laplace_approximation_once(identified, monkeypatch):
    """The bands and the standard errors share one Hessian, and the shared covariance gives the same standard
    errors as a fresh, independent computation."""
    import sys

    from phs_torch.training import entry_standard_errors, laplace_structure

    _, _, _, s, ident = identified
    fresh = type(ident)(ident.model, ident.structure, ident.standardisation, ident.estimate)
    calls = []
    monkeypatch.setattr(sys.modules["phs_torch.training.identification"], "laplace_structure",
                        lambda m, objective=None: calls.append(1) or laplace_structure(m, objective))
    x0, tt = torch.tensor([1.0, 0.0], dtype=D64), torch.linspace(0, 2, 11, dtype=D64)
    first = sample_identified(fresh, x0, tt, num_samples=4, seed=0)
    again = sample_identified(fresh, x0, tt, num_samples=4, seed=0)
    shared = fresh.entry_standard_errors()
    assert len(calls) == 1 and fresh.structure_posterior() is fresh.structure_posterior()
    assert torch.equal(first, again)
    independent = entry_standard_errors(ident.model)
    assert shared.keys() == independent.keys() and len(shared) == 1
    for key, (value, se) in independent.items():
        assert shared[key][0] == value == pytest.approx(float(s.dissipation()[1, 1]))
        assert se > 0 and shared[key][1] == pytest.approx(se, rel=1e-12)


@pytest.mark.parametrize("a, s", [(1e8, 1e3), (1e-3, 1e3), (1e3, 1e-3)])
def test_identify_is_unit_invariant(identified, a, s):
    """x scaled by a and t by s: the same damping (J is fixed, so R is relative to it) and H scaled by a^2 / s."""
    _, t, noisy, structure, ident = identified
    s2 = PHSStructure(2, J=J2, R=DiagonalDissipation(2, learnable=[False, True]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scaled = identify(t * s, noisy * a, s2)
    assert float(s2.dissipation()[1, 1]) == pytest.approx(float(structure.dissipation()[1, 1]), rel=1e-6)
    x = torch.tensor([[0.5, 0.3], [1.0, -0.5]], dtype=D64)
    h, h2 = ident.hamiltonian(x), scaled.hamiltonian(x * a) / (a * a / s)
    assert float(h2[1] - h2[0]) == pytest.approx(float(h[1] - h[0]), rel=1e-5)
    tt = torch.linspace(0, 5, 11, dtype=D64)
    x0 = torch.tensor([1.5, 0.0], dtype=D64)
    assert torch.allclose(scaled.rollout(x0 * a, tt * s) / a, ident.rollout(x0, tt), atol=1e-6)


def test_identify_takes_measured_derivatives():
    """Measured (noisy) derivatives and states of the damped pendulum: no time-GP; the noise is their variances."""
    f, t, x, _ = _pendulum(0.0, 0)
    gen = torch.Generator().manual_seed(5)
    dx = f(t, x)
    sd = 0.02 * dx.std(0)
    dx_noisy = dx + sd * torch.randn(dx.shape, generator=gen, dtype=D64)
    x_noisy = x + 0.002 * x.std(0) * torch.randn(x.shape, generator=gen, dtype=D64)
    s = PHSStructure(2, J=J2, R=DiagonalDissipation(2, learnable=[False, True]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify(t, x_noisy, s, dx=dx_noisy, dx_var=sd.square().expand_as(x).clone())
    assert float(s.dissipation()[1, 1]) == pytest.approx(0.2, rel=0.03)
    assert ident.estimate.hyperparameters == [{}] and torch.equal(ident.estimate.dx, dx_noisy)
    fixed = ident.model.likelihood.fixed_covariance.diagonal().reshape(-1, 2)  # the variances, standardised
    assert torch.allclose(fixed, (sd * ident.standardisation.T / ident.standardisation.D).square().expand_as(fixed))
    q = torch.tensor([[0.5, 0.3], [1.0, -0.5], [-1.2, 0.8]], dtype=D64)
    H, truth = ident.hamiltonian(q), q[:, 1] ** 2 / 2 + 2 * (1 - torch.cos(q[:, 0]))
    assert torch.allclose(H - H[0], truth - truth[0], atol=0.03)


def test_identify_refuses_missing_inputs():
    s = PHSStructure(2, J=J2, G=[[0.0], [1.0]])
    with pytest.raises(ValueError, match="`u`: the structure has m = 1"):
        identify(torch.linspace(0, 1, 20, dtype=D64), torch.randn(20, 2, dtype=D64), s)


def test_laplace_holds_an_entry_at_its_bound_and_approximates_the_others():
    """With R[1,1] driven to 0, the Laplace approximation of R[2,2] equals that of the model where R[1,1] is fixed at 0."""
    from phs_torch.training import laplace_structure

    gen = torch.Generator().manual_seed(3)
    x = torch.randn(30, 2, generator=gen, dtype=D64)
    dx = x @ torch.tensor(J2, dtype=D64).T - 0.3 * torch.stack([torch.zeros(30, dtype=D64), x[:, 1]], -1)
    both = ExactPHSModel(x, dx, PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.5, 0.5], [True, True])))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit_exact(both)
    assert float(both.structure.dissipation()[0, 0]) < 1e-8
    post = laplace_structure(both)
    assert float(post.covariance[0].abs().max()) == 0.0 and float(post.covariance[1, 1]) > 0
    one = ExactPHSModel(x, dx, PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 0.5], [False, True])))
    one.load_state_dict({k: v for k, v in both.state_dict().items() if "structure" not in k}, strict=False)
    with torch.no_grad():
        one.structure.R.entries.raw_learned.copy_(both.structure.R.entries.raw_learned[1:])
    assert float(post.covariance[1, 1]) == pytest.approx(float(laplace_structure(one).covariance[0, 0]), rel=1e-6)
    draws = post.sample(5, torch.Generator().manual_seed(0))
    assert torch.all(draws[:, 0] == post.mean[0]) and float(draws[:, 1].std()) > 0


def test_entry_standard_errors_match_finite_differences_of_the_marginal_likelihood():
    """se of R[2,2] = softplus'(raw) / sqrt(d^2 NLL / d raw^2), the curvature by central differences."""
    from phs_torch.training import entry_standard_errors, exact_mll_loss

    gen = torch.Generator().manual_seed(5)
    x = torch.randn(40, 2, generator=gen, dtype=D64)
    A = torch.tensor(J2, dtype=D64) - torch.diag(torch.tensor([0.0, 0.3], dtype=D64))
    dx = x @ A.T + 0.05 * torch.randn(40, 2, generator=gen, dtype=D64)
    model = ExactPHSModel(x, dx, PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 0.5], [False, True])))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit_exact(model)
    (label, (value, se)), = entry_standard_errors(model).items()
    raw = model.structure.R.entries.raw_learned
    r0, h = float(raw), 1e-4

    def total(r: float) -> float:
        with torch.no_grad():
            raw.fill_(r)
            return float(exact_mll_loss(model.train())) * model.train_targets.numel()

    curvature = (total(r0 + h) - 2 * total(r0) + total(r0 - h)) / h**2
    total(r0)
    assert label == "R[2,2]" and value == pytest.approx(float(model.structure.dissipation()[1, 1]))
    assert se == pytest.approx(float(torch.sigmoid(torch.tensor(r0))) / math.sqrt(curvature), rel=1e-3)
    assert 0 < se < 0.2 * value


def test_noise_covariance_of_thinned_rows_equals_those_rows_of_all():
    """The coarse fit's noise on the thinned rows of two trajectories (built from those rows' blocks alone) equals
    the same rows and columns of the covariance of all rows, for each noise model."""
    from phs_torch.derivatives import estimate_with_error_model
    from phs_torch.systems import get_suite_case
    from phs_torch.training.recipe import standardised_problem

    case = get_suite_case("pendulum")
    trajs = case.training_data(0)
    estimate, joint = estimate_with_error_model([tr.t for tr in trajs], [tr.x for tr in trajs])
    gen = torch.Generator().manual_seed(0)
    for noise in ("errors_in_variables", "derivatives", "diagonal"):
        problem = standardised_problem(estimate, joint, None, case.make_structure(), noise)
        rows = problem.thinned_rows(40)
        n = problem.X.shape[1]
        jacobian = torch.randn(problem.num_points, n, n, generator=gen, dtype=torch.float64)
        idx = (rows[:, None] * n + torch.arange(n)).reshape(-1)
        full = problem.noise_covariance(jacobian)
        torch.testing.assert_close(problem.noise_covariance(jacobian, rows), full[idx][:, idx], rtol=0, atol=0)
    with pytest.raises(ValueError, match="ascending"):
        problem.joint_std.restricted(rows.flip(0))
