"""Explicit polynomial basis functions of H (Rasmussen & Williams 2006, Sec. 2.7): the monomials (vs
autograd and the pre-fit's loop), the marginal likelihood (vs a dense multivariate normal), the weights'
posterior (vs the joint Gaussian of weights and targets), the samples (Monte Carlo moments vs the exact
posterior of H under the augmented kernel), the checkpoint spec, identify with the basis."""

from __future__ import annotations

import pytest
import torch

from phs_torch import sample_hamiltonians
from phs_torch.models import ExactPHSModel, PolynomialBasis, PolynomialMean, as_hamiltonian_mean
from phs_torch.models.polynomial import monomial_gradients, monomial_powers, monomial_values
from phs_torch.structure import DiagonalDissipation, PHSStructure
from phs_torch.training import fit_exact, identify
from phs_torch.training.basis import BasisPrior, basis_design, basis_marginal_loss, condition_on_basis
from phs_torch.training.prefit import polynomial_gradients

D64 = torch.float64
J2 = [[0.0, 1.0], [-1.0, 0.0]]


def _loop_gradients(z: torch.Tensor, degree: int) -> torch.Tensor:
    """Reference: the gradient of every monomial, one exponent at a time (``(N, K, n)``, the same order)."""
    import itertools

    N, n = z.shape
    cols = []
    for d in range(1, degree + 1):
        for combo in itertools.combinations_with_replacement(range(n), d):
            powers = torch.bincount(torch.tensor(combo), minlength=n)
            g = z.new_zeros(N, n)
            for i in range(n):
                if powers[i]:
                    lowered = powers.clone()
                    lowered[i] -= 1
                    g[:, i] = powers[i] * torch.prod(z ** lowered.to(z), -1)
            cols.append(g)
    return torch.stack(cols, 1)


def test_monomials_against_autograd_and_the_prefit_loop():
    z = torch.randn(7, 3, dtype=D64, generator=torch.Generator().manual_seed(0))
    z[0, 1] = 0.0  # the exclusive products must be exact at 0
    P = monomial_powers(3, 4)
    assert P.shape == (34, 3) and bool((P.sum(-1) >= 1).all()) and bool((P.sum(-1) <= 4).all())
    zg = z.clone().requires_grad_(True)
    values = monomial_values(zg, P)
    auto = torch.stack([torch.autograd.grad(values[:, k].sum(), zg, retain_graph=True)[0] for k in range(P.shape[0])], 1)
    assert torch.allclose(monomial_gradients(z, P), auto, atol=1e-12)
    assert torch.allclose(monomial_gradients(z, P), _loop_gradients(z, 4), atol=1e-12)
    assert torch.equal(polynomial_gradients(z, 4), monomial_gradients(z, P))  # the pre-fit's are these
    basis = PolynomialBasis(torch.tensor([0.5, -1.0, 2.0], dtype=D64), torch.tensor([2.0, 0.5, 1.0], dtype=D64), 4)
    x = torch.randn(5, 3, dtype=D64).requires_grad_(True)
    phi = basis.features(x)
    (g,) = torch.autograd.grad(phi[:, 7].sum(), x)
    assert torch.allclose(basis.gradients(x.detach())[:, 7], g, atol=1e-12)


@pytest.fixture(scope="module")
def model_and_basis():
    gen = torch.Generator().manual_seed(1)
    x = 1.5 * torch.randn(40, 2, generator=gen, dtype=D64)
    grad = torch.stack([x[:, 0] + x[:, 0] ** 3, x[:, 1]], -1)
    A = torch.tensor(J2, dtype=D64) - torch.diag(torch.tensor([0.0, 0.3], dtype=D64))
    dx = grad @ A.T + 0.05 * torch.randn(40, 2, generator=gen, dtype=D64)
    model = ExactPHSModel(x, dx, PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 0.5], [False, True])))
    basis = PolynomialBasis(x.mean(0), x.std(0), 2)
    return model, basis


def test_basis_marginal_loss_is_the_gaussian_likelihood_of_the_augmented_covariance(model_and_basis):
    model, basis = model_and_basis
    model.train()
    b2 = 3.0
    with torch.no_grad():
        Phi = basis_design(model, basis)
        cov = model.training_covariance() + b2 * Phi @ Phi.T
        y = model.train_targets
        ref = -torch.distributions.MultivariateNormal(torch.zeros_like(y), cov).log_prob(y) / y.numel()
        assert float(basis_marginal_loss(model, BasisPrior(basis, b2, learn=False))) == pytest.approx(float(ref), rel=1e-10)
    # the design is A grad phi at each training state (point-major)
    A = model.structure.interconnection()
    assert torch.allclose(Phi.view(40, 2, -1), torch.einsum("ij,bkj->bik", A, basis.gradients(model.train_x)))


def test_weights_posterior_is_the_joint_gaussian_conditional(model_and_basis):
    model, basis = model_and_basis
    b2 = 2.0
    with torch.no_grad():
        Phi = basis_design(model, basis)
        Ky = model.training_covariance()
        y = model.train_targets.clone()
        S = Ky + b2 * Phi @ Phi.T  # cov(y); cov(beta, y) = b2 Phi^T
        beta_ref = b2 * Phi.T @ torch.linalg.solve(S, y)
        C_ref = b2 * torch.eye(Phi.shape[1], dtype=D64) - b2 * b2 * Phi.T @ torch.linalg.solve(S, Phi)
    mean = condition_on_basis(model, BasisPrior(basis, b2, learn=False))
    try:
        assert torch.allclose(mean.weights, beta_ref, rtol=1e-7, atol=1e-9)
        assert torch.allclose(mean.weight_covariance, C_ref, rtol=1e-6, atol=1e-9)
        # the model now regresses y - Phi beta_bar and predicts phi^T beta_bar + GP mean
        assert torch.allclose(model.train_targets, y - Phi @ mean.weights, atol=1e-10)
    finally:
        model.hamiltonian_mean = None
        model.train()


def test_samples_have_the_moments_of_the_augmented_gp_posterior():
    """Sampled H (weights drawn per path) vs the exact posterior under k + b^2 phi phi^T, H(x0) pinned."""
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(25, 2, generator=gen, dtype=D64) * 2 - 1
    dx = torch.stack([x[:, 1], -x[:, 0] - 0.2 * x[:, 1]], -1) + 0.05 * torch.randn(25, 2, generator=gen, dtype=D64)
    model = ExactPHSModel(x, dx, PHSStructure(2, J=J2, R=[[0.0, 0.0], [0.0, 0.2]]))
    with torch.no_grad():
        model.covar_module.base_kernel.outputscale = 0.5
        model.covar_module.base_kernel.base_kernel.lengthscale = 0.8
        model.likelihood.noise = 1e-2
    basis = PolynomialBasis(torch.zeros(2, dtype=D64), torch.ones(2, dtype=D64), 2)
    b2 = 0.7
    condition_on_basis(model, BasisPrior(basis, b2, learn=False))
    kernel = model.covar_module
    xt = torch.tensor([[0.0, 0.0], [0.5, -0.3], [2.5, 1.0], [-3.0, 0.5]], dtype=D64)  # inside and far outside
    with torch.no_grad():
        Phi = basis_design(model, basis)
        y = model.train_targets + Phi @ model.hamiltonian_mean.weights  # the original targets
        Sy = model.training_covariance() + b2 * Phi @ Phi.T
        cross = kernel.hamiltonian_cross_covariance(xt, x) + b2 * basis.features(xt) @ Phi.T  # (4, N n)
        prior = kernel.hamiltonian_covariance(xt, xt) + b2 * basis.features(xt) @ basis.features(xt).T
        mean = cross @ torch.linalg.solve(Sy, y)
        cov = prior - cross @ torch.linalg.solve(Sy, cross.T)
        # differences from the first point: H is defined up to a constant only in the data
        D = torch.tensor([[-1.0, 1, 0, 0], [-1.0, 0, 1, 0], [-1.0, 0, 0, 1]], dtype=D64)
        ref_mean, ref_var = D @ mean, (D @ cov @ D.T).diagonal()
        paths = sample_hamiltonians(model, 4000, seed=0, num_features=4096)
        h = paths(xt) @ D.T  # (S, 3)
        assert torch.allclose(D @ model.predict_hamiltonian(xt), ref_mean, atol=1e-8)
    assert torch.allclose(h.mean(0), ref_mean, atol=4 * (ref_var.sqrt() / 60).max())
    assert torch.allclose(h.var(0), ref_var, rtol=0.12)
    assert float(ref_var[2]) > 5 * float(ref_var[0])  # the spread grows away from the data


def test_polynomial_mean_spec_round_trips_and_bad_specs_are_named():
    basis = PolynomialBasis([0.1, 0.2], [1.0, 2.0], 3)
    C = torch.eye(basis.num_features, dtype=D64) * 0.1
    mean = PolynomialMean(basis, torch.arange(basis.num_features, dtype=D64), C)
    again = as_hamiltonian_mean(mean.spec(), 2)
    x = torch.randn(6, 2, dtype=D64)
    assert torch.equal(again(x), mean(x)) and torch.equal(again.weight_covariance, C)
    with pytest.raises(ValueError, match=r"needs the field\(s\) \['weights'\]"):
        as_hamiltonian_mean({"type": "polynomial", "center": [0, 0], "scale": [1, 1], "degree": 2}, 2)
    with pytest.raises(ValueError, match="`weights` must be 9 finite numbers"):
        PolynomialMean(basis, torch.zeros(3, dtype=D64))
    with pytest.raises(ValueError, match="scale > 0"):
        PolynomialBasis([0.0, 0.0], [1.0, 0.0], 2)


def test_identify_with_the_basis_recovers_the_damping_of_a_quartic_oscillator():
    from torchdiffeq import odeint

    A = torch.tensor(J2, dtype=D64) - torch.diag(torch.tensor([0.0, 0.25], dtype=D64))

    def f(t, x):
        return torch.stack([x[..., 0] + x[..., 0] ** 3, x[..., 1]], -1) @ A.T

    t = torch.linspace(0, 15, 301, dtype=D64)
    clean = odeint(f, torch.tensor([1.4, 0.0], dtype=D64), t, rtol=1e-9, atol=1e-11)
    noisy = clean + 0.01 * torch.randn(clean.shape, generator=torch.Generator().manual_seed(4), dtype=D64)
    s = PHSStructure(2, J=J2, R=DiagonalDissipation(2, learnable=[False, True]))
    ident = identify(t, noisy, s, basis_degree=4)
    assert float(s.dissipation()[1, 1]) == pytest.approx(0.25, rel=0.05)
    mean = ident.model.hamiltonian_mean
    assert isinstance(mean, PolynomialMean) and mean.basis.degree == 4 and "basis_prior" not in dict(ident.model.named_modules())
    # the quartic part of H = p^2/2 + q^2/2 + q^4/4 is in the weights: H(q, 0) from the model vs the truth, far outside
    q = torch.tensor([[0.0, 0.0], [2.5, 0.0]], dtype=D64)
    h = ident.hamiltonian(q)
    assert float(h[1] - h[0]) == pytest.approx(2.5**2 / 2 + 2.5**4 / 4, rel=0.1)
    assert identify(t, noisy, PHSStructure(2, J=J2, R=DiagonalDissipation(2, learnable=[False, True]))).model.hamiltonian_mean is None
    with pytest.raises(ValueError, match="`basis_degree`"):
        identify(t, noisy, PHSStructure(2, J=J2), basis_degree=0)
    with pytest.raises(ValueError, match="`basis_variance`"):
        identify(t, noisy, PHSStructure(2, J=J2), basis_variance=-1.0)


def test_fit_exact_minimises_a_given_objective_with_learned_basis_variances(model_and_basis):
    model, basis = model_and_basis
    prior = BasisPrior(basis, 1.0)
    model.basis_prior = prior  # trained with the model's hyperparameters
    try:
        fit = fit_exact(model, start="given", max_iter=30, objective=lambda m: basis_marginal_loss(m, prior))
        model.train()
        assert fit.loss == pytest.approx(float(basis_marginal_loss(model, prior)), rel=1e-12)
        assert fit.losses[0] > fit.loss and not torch.allclose(prior.variances(), torch.ones(2, dtype=D64))
        assert prior.feature_variances().shape == (basis.num_features,)
        assert torch.equal(prior.feature_variances()[:2], prior.variances()[:1].expand(2))  # degree 1: x1, x2
    finally:
        del model.basis_prior


def test_a_model_with_a_polynomial_mean_round_trips_through_a_checkpoint_exactly(tmp_path):
    gen = torch.Generator().manual_seed(6)
    x = torch.randn(30, 2, generator=gen, dtype=D64)
    dx = torch.stack([x[:, 1], -x[:, 0] - x[:, 0] ** 3 - 0.2 * x[:, 1]], -1)
    structure = lambda: PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 0.5], [False, True]))
    model = ExactPHSModel(x, dx, structure())
    condition_on_basis(model, BasisPrior(PolynomialBasis(x.mean(0), x.std(0), 4), 10.0, learn=False))
    path = tmp_path / "model.pt"
    torch.save({"payload": model.training_payload(), "state": model.state_dict()}, path)
    saved = torch.load(path, weights_only=True)
    again = ExactPHSModel.from_payload(saved["payload"], structure())
    again.load_state_dict(saved["state"])
    again.eval()
    xt = torch.randn(7, 2, generator=gen, dtype=D64) * 2
    assert torch.equal(again.predict_hamiltonian(xt), model.predict_hamiltonian(xt))
    assert torch.equal(again.hamiltonian_mean.weight_covariance, model.hamiltonian_mean.weight_covariance)
    a, b = (sample_hamiltonians(m, 8, seed=1)(xt) for m in (model, again))
    assert torch.equal(a, b)


def test_the_variational_sampler_refuses_a_weight_posterior_it_cannot_draw():
    from phs_torch.models import VariationalPHSModel

    basis = PolynomialBasis([0.0, 0.0], [1.0, 1.0], 2)
    mean = PolynomialMean(basis, torch.zeros(basis.num_features, dtype=D64), torch.eye(basis.num_features, dtype=D64))
    model = VariationalPHSModel(torch.randn(6, 2, dtype=D64), PHSStructure(2, J=J2), hamiltonian_mean=mean)
    with pytest.raises(ValueError, match="supported for the exact model only"):
        sample_hamiltonians(model, 4, seed=0)
    Z = torch.randn(6, 2, dtype=D64)
    fixed = VariationalPHSModel(Z, PHSStructure(2, J=J2),
                                hamiltonian_mean=PolynomialMean(basis, torch.arange(basis.num_features, dtype=D64)))
    plain = VariationalPHSModel(Z, PHSStructure(2, J=J2))
    x = torch.randn(3, 2, dtype=D64)
    # without a weight posterior the polynomial is every path's mean part, on top of the same q(u) paths
    h, h0 = sample_hamiltonians(fixed, 4, seed=0)(x), sample_hamiltonians(plain, 4, seed=0)(x)
    assert torch.allclose(h, h0 + fixed.hamiltonian_mean(x), atol=1e-10)
