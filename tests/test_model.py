"""ExactPHSModel and fit_exact: predictions against an independent dense GP (numpy), gpytorch's own
predictive distribution and autograd; recovery of H and of the damping on simulated systems (the
magnet oscillator, a 4-state two-mass system with two inputs, a state-dependent R); clear errors;
exact (Cholesky, never CG) numerics, determinism, dtypes and devices; multi-start fitting."""

from __future__ import annotations

import math
import warnings

import gpytorch
import numpy as np
import pytest
import torch
from torch import nn

from phs_torch import (
    DiagonalDissipation,
    ExactPHSModel,
    FactorDissipation,
    PHSStructure,
    SkewSymmetricMatrix,
    exact_mll_loss,
    fit_exact,
    prepare_data,
)
from phs_torch.systems import KnownPHS, magnet_gradient, magnet_hamiltonian, magnet_oscillator, magnet_training_data, simulate

D64 = torch.float64


def magnet_structure(r0: float = 0.5) -> PHSStructure:
    return PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0]), R=DiagonalDissipation(2, [0.0, r0], [False, True]), G=[[0.0], [1.0]])


def learned_r(structure: PHSStructure) -> float:
    return float(structure.dissipation()[1, 1].detach())


def quiet_fit(model: ExactPHSModel, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit_exact(model, **kwargs)


# ------------------------------------------------------------------ an independent SE GP-PHS in numpy
class DenseSEPHS:
    """Dense GP-PHS posterior for constant A and an SE kernel, written from the formulas (numpy only):
    k = sf2 exp(-|x - x'|^2_Lambda / 2), r = Lambda^{-1}(x - x'), d2k/dx dx'^T = k (Lambda^{-1} - r r^T),
    cov(f(x), f(x')) = A d2k A^T, cov(H(x), f(x')) = (A k r)^T, cov(grad H(x), f(x')) = d2k A^T."""

    def __init__(self, X: np.ndarray, Y: np.ndarray, A: np.ndarray, sf2: float, ls: np.ndarray, noise: np.ndarray):
        self.X, self.A, self.sf2, self.ls = X, A, sf2, ls
        self.N, self.n = X.shape
        Ky = self.k_ff(X, X) + np.diag(np.broadcast_to(noise, (self.N * self.n,)))
        self.Ky = Ky
        self.y = Y.reshape(-1)  # point-major
        self.alpha = np.linalg.solve(Ky, self.y)

    def _pieces(self, X1: np.ndarray, X2: np.ndarray):
        diff = X1[:, None, :] - X2[None, :, :]
        k = self.sf2 * np.exp(-0.5 * ((diff / self.ls) ** 2).sum(-1))
        r = diff / self.ls**2
        hess = k[..., None, None] * (np.diag(self.ls**-2.0) - r[..., :, None] * r[..., None, :])
        return k, r, hess

    @staticmethod
    def _point_major(blocks: np.ndarray) -> np.ndarray:
        N1, N2, a, b = blocks.shape
        return blocks.transpose(0, 2, 1, 3).reshape(N1 * a, N2 * b)

    def k_ff(self, X1, X2):
        _, _, hess = self._pieces(X1, X2)
        return self._point_major(self.A @ hess @ self.A.T)

    def c_hf(self, Xs):
        k, r, _ = self._pieces(Xs, self.X)
        return ((k[..., None] * r) @ self.A.T).reshape(len(Xs), -1)

    def c_gf(self, Xs):
        _, _, hess = self._pieces(Xs, self.X)
        return self._point_major(hess @ self.A.T)

    def _explained(self, C):
        return np.einsum("ij,ji->i", C, np.linalg.solve(self.Ky, C.T))

    def derivative(self, Xs):
        C = self.k_ff(Xs, self.X)
        prior = np.diag(self.k_ff(Xs, Xs))
        return (C @ self.alpha).reshape(-1, self.n), (prior - self._explained(C)).reshape(-1, self.n)

    def hamiltonian(self, Xs):
        C = self.c_hf(Xs)
        return C @ self.alpha, self.sf2 - self._explained(C)

    def gradient(self, Xs):
        C = self.c_gf(Xs)
        M = len(Xs)
        cov = self.sf2 * np.diag(self.ls**-2.0)[None] - np.einsum(
            "mia,mja->mij", C.reshape(M, self.n, -1), np.linalg.solve(self.Ky, C.T).T.reshape(M, self.n, -1)
        )
        return (C @ self.alpha).reshape(M, self.n), cov


SF2, LS, NOISE = 1.7, np.array([0.8, 1.3, 1.1]), 0.02


@pytest.fixture(scope="module")
def small():
    """A 3-state model with a full learnable R = L L^T, fixed J, constant G (3, 2), N = 40, fixed
    hyperparameters (no training), and the same posterior built independently in numpy."""
    gen = torch.Generator().manual_seed(3)
    N = 40
    X = torch.randn(N, 3, dtype=D64, generator=gen)
    U = torch.randn(N, 2, dtype=D64, generator=gen)
    dX = torch.stack([X[:, 1].sin(), X[:, 2] - X[:, 0], (X[:, 0] * X[:, 1]).cos()], 1)
    G = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.5, -1.0]], dtype=D64)
    R0 = torch.tensor([[0.3, 0.1, 0.0], [0.1, 0.2, 0.05], [0.0, 0.05, 0.4]], dtype=D64)
    structure = PHSStructure(3, J=SkewSymmetricMatrix(3, [0.5, 1.0, -0.7]), R=FactorDissipation(3, R0), G=G)
    model = ExactPHSModel(X, dX, structure, U, initialize=False)
    # (tensors: gpytorch's setters round Python floats through float32)
    model.covar_module.base_kernel.outputscale = torch.tensor(SF2, dtype=D64)
    model.covar_module.base_kernel.base_kernel.lengthscale = torch.tensor(LS, dtype=D64)
    model.likelihood.noise = torch.tensor(NOISE, dtype=D64)
    model.eval()
    A = structure.interconnection().detach().numpy()
    Y = (dX - U @ G.T).numpy()  # the model subtracts G u from the derivatives
    ref = DenseSEPHS(X.numpy(), Y, A, SF2, LS, np.array(NOISE))
    Xs = torch.cat([torch.randn(6, 3, dtype=D64, generator=gen), X[:2] + 0.01, torch.full((1, 3), 6.0, dtype=D64)])
    return model, ref, Xs, G, A


def test_derivative_matches_dense_gp_and_gpytorch(small):
    model, ref, Xs, G, _ = small
    mean, var = model.predict_derivative(Xs, return_var=True)
    mean_ref, var_ref = ref.derivative(Xs.numpy())
    assert mean.shape == var.shape == (9, 3)
    np.testing.assert_allclose(mean.detach().numpy(), mean_ref, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(var.detach().numpy(), var_ref, rtol=1e-8, atol=1e-11)
    # the library's own dense kernel matrix gives the same K_y
    with torch.no_grad():
        K = model.covar_module(model.train_x).to_dense() + NOISE * torch.eye(120, dtype=D64)
    np.testing.assert_allclose(K.numpy(), ref.Ky, rtol=1e-12, atol=1e-13)
    # gpytorch's predictive distribution of the latent f (eval mode), flattened point-major
    with torch.no_grad():
        post = model(Xs)
    np.testing.assert_allclose(post.mean.numpy(), mean_ref.reshape(-1), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(post.variance.numpy(), var_ref.reshape(-1), rtol=1e-6, atol=1e-9)
    # an input adds G u
    u = torch.tensor([0.3, -1.2], dtype=D64)
    with_u = model.predict_derivative(Xs, u=u)
    np.testing.assert_allclose(with_u.detach().numpy(), mean_ref + (G @ u).numpy(), rtol=1e-9, atol=1e-11)


def test_hamiltonian_and_gradient_match_dense_gp_and_autograd(small):
    model, ref, Xs, G, A = small
    H, H_var = model.predict_hamiltonian(Xs, return_var=True)
    H_ref, H_var_ref = ref.hamiltonian(Xs.numpy())
    np.testing.assert_allclose(H.detach().numpy(), H_ref, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(H_var.detach().numpy(), H_var_ref, rtol=1e-8, atol=1e-11)
    # the dense formula with the kernel's own cross-covariance
    _, alpha = model.posterior_cache()
    with torch.no_grad():
        cross = model.covar_module.hamiltonian_cross_covariance(Xs, model.train_x)
    np.testing.assert_allclose((cross @ alpha).numpy(), H_ref, rtol=1e-9, atol=1e-11)

    grad = model.predict_gradient(Xs)
    grad_ref, _ = ref.gradient(Xs.numpy())
    np.testing.assert_allclose(grad.detach().numpy(), grad_ref, rtol=1e-9, atol=1e-11)
    # d/dx of the predicted H is the predicted grad H
    x = Xs.clone().requires_grad_(True)
    (g_auto,) = torch.autograd.grad(model.predict_hamiltonian(x).sum(), x)
    np.testing.assert_allclose(g_auto.numpy(), grad_ref, rtol=1e-9, atol=1e-11)
    # the mean vector field is A times the mean gradient
    np.testing.assert_allclose(model.predict_derivative(Xs).detach().numpy(), grad_ref @ A.T, rtol=1e-9, atol=1e-11)


def test_output_matches_dense_gp(small):
    model, ref, Xs, G, _ = small
    y, y_var = model.predict_output(Xs, return_var=True)
    grad_ref, cov_ref = ref.gradient(Xs.numpy())
    Gn = G.numpy()
    assert y.shape == y_var.shape == (9, 2)
    np.testing.assert_allclose(y.detach().numpy(), grad_ref @ Gn, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(y_var.detach().numpy(), np.einsum("ia,mij,ja->ma", Gn, cov_ref, Gn), rtol=1e-8, atol=1e-11)


def test_hamiltonian_variance_small_near_data_prior_far_away(small):
    model, _, Xs, _, _ = small
    # (the data see grad H only: at an isolated training point H's variance stays near the prior, since
    # cov(H(x), grad H(x)) = 0; where the points are dense it falls)
    _, var_train = model.predict_hamiltonian(model.train_x, return_var=True)
    _, var_far = model.predict_hamiltonian(torch.full((1, 3), 20.0, dtype=D64), return_var=True)
    var_train = var_train.detach()
    assert bool((var_train >= 0).all())
    assert float(var_train.median()) < 0.2 * SF2  # measured: median 0.18 = 0.11 SF2 (min 0.17, max 1.69)
    assert float(var_far.detach()) == pytest.approx(SF2, rel=1e-9)  # no information far away: the prior


# ------------------------------------------------------------------ recovery on simulated systems
def test_magnet_hamiltonian_and_damping_recovered(magnet_fit):
    """N = 201 noisy (std 0.1) points, time-GP derivatives. Measured: r = 0.092 (seeds 0-2: 0.092-0.102),
    centred-H RMSE 0.10 on the 560 grid points within 0.3 of the trajectory (H varies with std 2.5 there;
    0.15 on the whole [-4, 4]^2 grid)."""
    model, traj = magnet_fit
    r = learned_r(model.structure)
    assert abs(r - 0.1) < 0.15 * 0.1, r
    g = torch.arange(-4.0, 4.01, 0.2, dtype=D64)
    grid = torch.cartesian_prod(g, g)
    near = torch.cdist(grid, traj.x_true).min(1).values < 0.3  # grid points inside the data region
    grid = grid[near]
    assert grid.shape[0] > 200
    H = model.predict_hamiltonian(grid).detach()
    H_true = magnet_hamiltonian(grid)
    err = ((H - H.mean()) - (H_true - H_true.mean())).pow(2).mean().sqrt()
    assert float(err) < 0.2, float(err)
    assert float(err) < 0.1 * float(H_true.std())


def test_magnet_exact_derivatives_give_exact_damping():
    """Noise-free states and true derivatives: measured r = 0.1000004, max vector-field error 2e-5."""
    traj = magnet_training_data(num_points=151, noise_std=0.0, t_end=30.0)
    data = prepare_data(traj.t, traj.x_true, u=traj.u, dx=traj.dx_true)
    model = ExactPHSModel.from_data(data, magnet_structure())
    quiet_fit(model)
    assert learned_r(model.structure) == pytest.approx(0.1, rel=0.02)
    # the learned vector field reproduces the true one in the data region
    x = traj.x_true[::7]
    true = magnet_oscillator().derivative(x)
    np.testing.assert_allclose(model.predict_derivative(x).detach().numpy(), true.numpy(), atol=2e-4)


# two masses, two springs, two dampers, a force on each mass
M1, M2, K1, K2, D1, D2 = 1.0, 2.0, 1.0, 1.5, 0.3, 0.2


def two_mass_hamiltonian(x: torch.Tensor) -> torch.Tensor:
    q1, q2, p1, p2 = x.unbind(-1)
    return p1**2 / (2 * M1) + p2**2 / (2 * M2) + K1 * q1**2 / 2 + K2 * (q2 - q1) ** 2 / 2


def two_mass_input(t: torch.Tensor) -> torch.Tensor:
    t = torch.as_tensor(t, dtype=D64)
    return torch.stack([0.5 * torch.sin(1.3 * t), 0.5 * torch.cos(0.7 * t)])


def two_mass_structure(d) -> tuple[torch.Tensor, torch.Tensor, PHSStructure]:
    J = torch.zeros(4, 4, dtype=D64)
    J[:2, 2:], J[2:, :2] = torch.eye(2), -torch.eye(2)
    G = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=D64)
    R = DiagonalDissipation(4, [0.0, 0.0, *d], [False, False, True, True])
    return J, G, PHSStructure(4, J=J, R=R, G=G)


def test_four_states_two_inputs_recover_damping():
    """n = 4, m = 2: one trajectory of 151 points (std 0.03 noise), time-GP derivatives.
    Measured: d = (0.293, 0.195) for (0.3, 0.2); held-out rollout RMSE 0.026 (state std 0.72)."""
    J, G, _ = two_mass_structure([D1, D2])
    true = KnownPHS(two_mass_hamiltonian, PHSStructure(4, J=J, R=torch.diag(torch.tensor([0, 0, D1, D2], dtype=D64)), G=G))
    t = torch.linspace(0.0, 25.0, 151, dtype=D64)
    traj = simulate(true, torch.tensor([1.0, -0.5, 0.0, 0.5]), t, two_mass_input, noise_std=0.03, seed=0)
    assert traj.u.shape == (151, 2)
    data = prepare_data(traj.t, traj.x, u=traj.u)
    _, _, structure = two_mass_structure([1.0, 1.0])
    model = ExactPHSModel.from_data(data, structure)
    quiet_fit(model)
    d = structure.dissipation().diagonal().detach()
    assert d[:2].tolist() == [0.0, 0.0]
    assert float(d[2]) == pytest.approx(D1, rel=0.1)
    assert float(d[3]) == pytest.approx(D2, rel=0.1)
    # held out: another initial state, the same input, 0..10 s
    t_test = torch.linspace(0.0, 10.0, 51, dtype=D64)
    x0 = torch.tensor([-0.5, 0.5, 0.3, 0.0], dtype=D64)
    x_true = true.simulate(x0, t_test, two_mass_input)
    x_pred = model.rollout(x0, t_test, two_mass_input)
    assert x_pred.shape == (51, 4)
    rmse = float((x_pred - x_true).pow(2).mean().sqrt())
    assert rmse < 0.1, rmse
    assert rmse < 0.2 * float(x_true.std())


class StateDissipation(nn.Module):
    """R(x) = diag(0, r (1 + tanh(x1)^2 / 2)), r = softplus(raw) > 0 learned."""

    def __init__(self, r: float) -> None:
        super().__init__()
        self.raw = nn.Parameter(torch.tensor(math.log(math.expm1(r)), dtype=D64))

    @property
    def r(self) -> float:
        return float(nn.functional.softplus(self.raw.detach()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = nn.functional.softplus(self.raw) * (1 + 0.5 * torch.tanh(x[..., 0]) ** 2)
        return torch.diag_embed(torch.stack([torch.zeros_like(d), d], -1))


def test_state_dependent_dissipation_trains_toward_truth():
    """Magnet H with a state-dependent R(x): 121 noisy (std 0.05) points; r from 0.5 to (measured) 0.095."""
    J = torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=D64)
    true = KnownPHS(magnet_hamiltonian, PHSStructure(2, J=J, R=StateDissipation(0.1)), magnet_gradient)
    traj = simulate(true, torch.tensor([4.0, 0.0]), torch.linspace(0.0, 30.0, 121, dtype=D64), noise_std=0.05, seed=0)
    R = StateDissipation(0.5)
    structure = PHSStructure(2, J=J, R=R)
    assert not structure.is_constant
    model = ExactPHSModel.from_data(prepare_data(traj.t, traj.x), structure)
    assert any(p is R.raw for p in model.parameters())
    quiet_fit(model)
    assert R.r == pytest.approx(0.1, rel=0.15)


# ------------------------------------------------------------------ errors name the argument
@pytest.fixture(scope="module")
def tiny():
    gen = torch.Generator().manual_seed(0)
    X = torch.randn(20, 2, dtype=D64, generator=gen)
    dX = magnet_oscillator().derivative(X)
    return X, dX


def test_bad_training_data_is_refused(tiny):
    X, dX = tiny
    s = magnet_structure
    bad = X.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="train_x"):
        ExactPHSModel(bad, dX, s())
    bad = dX.clone()
    bad[0, 0] = float("inf")
    with pytest.raises(ValueError, match="train_dx"):
        ExactPHSModel(X, bad, s())
    with pytest.raises(ValueError, match="train_x"):
        ExactPHSModel(torch.randn(20, 3, dtype=D64), dX, s())  # 3 columns for n = 2
    with pytest.raises(ValueError, match="train_x"):
        ExactPHSModel(X[:, 0], dX, s())  # 1-D
    with pytest.raises(ValueError, match="train_dx"):
        ExactPHSModel(X, dX[:, :1], s())
    with pytest.raises(ValueError, match="train_dx"):
        ExactPHSModel(X, dX[:15], s())  # rows mismatch
    with pytest.raises(ValueError, match="train_u"):
        ExactPHSModel(X, dX, s(), torch.zeros(15, 1, dtype=D64))
    with pytest.raises(ValueError, match="train_u"):
        ExactPHSModel(X, dX, s(), torch.zeros(20, 2, dtype=D64))  # m = 1
    bad_u = torch.zeros(20, 1, dtype=D64)
    bad_u[2] = float("nan")
    with pytest.raises(ValueError, match="train_u"):
        ExactPHSModel(X, dX, s(), bad_u)
    no_input = PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0]), R=DiagonalDissipation(2, [0.0, 0.1]))
    with pytest.raises(ValueError, match="train_u"):
        ExactPHSModel(X, dX, no_input, torch.zeros(20, 1, dtype=D64))  # u given without G
    with pytest.raises(ValueError, match="noise"):
        ExactPHSModel(X, dX, s(), noise=torch.ones(20, 3, dtype=D64))
    with pytest.raises(ValueError, match="noise"):
        ExactPHSModel(X, dX, s(), noise=torch.ones(19, 2, dtype=D64))
    with pytest.raises(ValueError, match="noise"):
        ExactPHSModel(X, dX, s(), noise=-torch.ones(20, 2, dtype=D64))
    with pytest.raises(ValueError, match="noise"):
        ExactPHSModel(X, dX, s(), noise=torch.full((20, 2), float("nan"), dtype=D64))
    with pytest.raises(TypeError, match="structure"):
        ExactPHSModel(X, dX, "magnet")


def test_bad_prediction_calls_are_refused(tiny):
    X, dX = tiny
    model = ExactPHSModel(X, dX, magnet_structure())
    model.train()
    for call in (model.predict_derivative, model.predict_hamiltonian, model.predict_gradient, model.predict_output):
        with pytest.raises(RuntimeError, match="eval"):
            call(X)
    with pytest.raises(RuntimeError, match="eval"):
        model.rollout(X[0], torch.linspace(0, 1, 5))
    model.eval()
    for call in (model.predict_derivative, model.predict_hamiltonian, model.predict_gradient, model.predict_output):
        with pytest.raises(ValueError, match="`x`"):
            call(torch.zeros(4, 3, dtype=D64))
        with pytest.raises(ValueError, match="`x`"):
            call(torch.zeros(2, dtype=D64))
        with pytest.raises(ValueError, match="`x`"):
            call(torch.tensor([[0.0, float("nan")]], dtype=D64))
    with pytest.raises(ValueError, match="`u`"):
        model.predict_derivative(X, u=torch.zeros(2, dtype=D64))
    with pytest.raises(ValueError, match="`u`"):
        model.predict_derivative(X[:5], u=torch.zeros(3, 1, dtype=D64))  # 3 rows for 5 states
    with pytest.raises(ValueError, match="`u`"):
        model.predict_derivative(X[:5], u=torch.tensor([float("nan")], dtype=D64))
    ok = model.predict_derivative(X[:5], u=torch.ones(5, 1, dtype=D64)) - model.predict_derivative(X[:5])
    torch.testing.assert_close(ok.detach(), torch.tensor([[0.0, 1.0]] * 5, dtype=D64))  # G u, u per row
    t = torch.linspace(0, 1, 5, dtype=D64)
    with pytest.raises(ValueError, match="`t`"):
        model.rollout(X[0], t.flip(0))
    with pytest.raises(ValueError, match="`t`"):
        model.rollout(X[0], torch.tensor([0.0, 0.5, 0.5, 1.0]))
    with pytest.raises(ValueError, match="`x0`"):
        model.rollout(torch.zeros(3, dtype=D64), t)
    with pytest.raises(ValueError, match="`x0`"):
        model.rollout(torch.tensor([float("nan"), 0.0]), t)
    no_input = ExactPHSModel(X, dX, PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0]))).eval()
    with pytest.raises(ValueError, match="G"):
        no_input.predict_output(X)
    with pytest.raises(ValueError, match="`u`"):
        no_input.rollout(X[0], t, u=torch.ones(1, dtype=D64))


# ------------------------------------------------------------------ numerics
def magnet_cloud(N: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    X = 6 * torch.rand(N, 2, dtype=D64, generator=gen) - 3
    return X, magnet_oscillator().derivative(X) + 0.01 * torch.randn(N, 2, dtype=D64, generator=gen)


def dense_nll(model: ExactPHSModel) -> torch.Tensor:
    """-log p(y) / (N n) with a dense Cholesky (torch.linalg), outside gpytorch."""
    y = model.train_targets
    K = model.covar_module.forward(model.train_x, model.train_x)
    K = K + model.likelihood.noise * torch.eye(y.numel(), dtype=y.dtype)
    L = torch.linalg.cholesky(K)
    a = torch.cholesky_solve(y.unsqueeze(-1), L).squeeze(-1)
    return 0.5 * (y @ a + 2 * L.diagonal().log().sum() + y.numel() * math.log(2 * math.pi)) / y.numel()


def test_mll_is_exact_above_max_cholesky_size():
    """N n = 900 > gpytorch's max_cholesky_size (800): value and gradient equal a dense Cholesky
    computation (gpytorch's default would use CG/Lanczos here: measured 0.27 off)."""
    X, dX = magnet_cloud(450)
    model = ExactPHSModel(X, dX, PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0]), R=DiagonalDissipation(2, [0.0, 0.3], [False, True])))
    model.train()
    loss = exact_mll_loss(model)
    ref = dense_nll(model)
    assert abs(float(loss.detach()) - float(ref.detach())) < 1e-8
    params = [p for p in model.parameters() if p.requires_grad and p.numel()]
    g = torch.autograd.grad(loss, params)
    g_ref = torch.autograd.grad(ref, params)
    for a, b in zip(g, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-10)
    # predictions at this size are exact too (posterior mean = K_*X K_y^{-1} y by a dense solve)
    model.eval()
    with torch.no_grad():
        Ky = model.covar_module.forward(X, X) + model.likelihood.noise * torch.eye(900, dtype=D64)
        mean_ref = model.covar_module.forward(X[:5], X) @ torch.linalg.solve(Ky, model.train_targets)
        mean = model(X[:5]).mean
    torch.testing.assert_close(mean, mean_ref, rtol=1e-8, atol=1e-10)


def dense_mean(model: ExactPHSModel, x: torch.Tensor) -> torch.Tensor:
    """Posterior mean of f at x (M, n) from the model's current hyperparameters, by a dense solve."""
    with torch.no_grad():
        X = model.train_x
        Ky = model.covar_module.forward(X, X) + model.likelihood.noise * torch.eye(X.numel(), dtype=X.dtype)
        return (model.covar_module.forward(x, X) @ torch.linalg.solve(Ky, model.train_targets)).view(-1, model.n)


def test_posterior_cache_follows_training():
    """Predictions use the current hyperparameters after train() -> changes -> eval(), and after a fit."""
    X, dX = magnet_cloud(30, seed=5)
    model = ExactPHSModel(X, dX, magnet_structure()).eval()
    x = X[:4] + 0.1
    before = model.predict_derivative(x).detach()
    torch.testing.assert_close(before, dense_mean(model, x), rtol=1e-9, atol=1e-11)
    model.train()
    model.covar_module.base_kernel.outputscale = 4 * model.covar_module.base_kernel.outputscale.detach()
    model.structure.R.entries.learned = 0.05
    model.eval()
    after = model.predict_derivative(x).detach()
    assert float((after - before).abs().max()) > 1e-3
    torch.testing.assert_close(after, dense_mean(model, x), rtol=1e-9, atol=1e-11)
    quiet_fit(model, max_iter=20)
    torch.testing.assert_close(model.predict_derivative(x).detach(), dense_mean(model, x), rtol=1e-9, atol=1e-11)


def test_predictions_are_plain_tensors():
    """Predictions at x that does not require grad hold no autograd graph: `.numpy()` works, and no
    (incomplete: alpha is detached) gradient to the hyperparameters is silently offered."""
    X, dX = magnet_cloud(20, seed=6)
    model = ExactPHSModel(X, dX, magnet_structure()).eval()
    for out in (model.predict_derivative(X), model.predict_hamiltonian(X), model.predict_gradient(X), model.predict_output(X)):
        assert not out.requires_grad


def test_fit_is_deterministic_and_float64():
    X, dX = magnet_cloud(80, seed=1)
    X32 = X.float()  # float32 input is promoted
    fits = []
    for _ in range(2):
        model = ExactPHSModel(X32, dX, magnet_structure())
        result = quiet_fit(model)
        fits.append((result, {k: v.clone() for k, v in model.state_dict().items()}))
    (r1, s1), (r2, s2) = fits
    assert r1.loss == r2.loss and r1.evaluations == r2.evaluations
    for key in s1:
        assert torch.equal(s1[key], s2[key]), key
    assert all(v.dtype == D64 for v in s1.values() if v.is_floating_point())
    assert model.train_x.dtype == model.train_targets.dtype == D64
    assert model.predict_derivative(X[:3].float()).dtype == D64
    assert model.predict_hamiltonian(X[:3]).dtype == D64


def test_to_float32_and_back():
    X, dX = magnet_cloud(60, seed=2)
    model = ExactPHSModel(X, dX, magnet_structure()).eval()
    ref = model.predict_derivative(X[:5]).detach()
    H_ref = model.predict_hamiltonian(X[:5]).detach()
    model.to(torch.float32)
    assert model.train_x.dtype == torch.float32
    p32 = model.predict_derivative(X[:5]).detach()
    assert p32.dtype == torch.float32
    torch.testing.assert_close(p32.double(), ref, rtol=1e-3, atol=1e-3)
    model.to(D64)
    assert all(p.dtype == D64 for p in model.parameters())
    torch.testing.assert_close(model.predict_derivative(X[:5]).detach(), ref, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(model.predict_hamiltonian(X[:5]).detach(), H_ref, rtol=1e-6, atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available")
def test_cuda_matches_cpu():
    X, dX = magnet_cloud(100, seed=3)
    model = ExactPHSModel(X, dX, magnet_structure())
    quiet_fit(model, max_iter=30)
    ref = model.predict_derivative(X[:7], return_var=True)
    H_ref = model.predict_hamiltonian(X[:7])
    model.to("cuda")
    mean, var = model.predict_derivative(X[:7].cuda(), return_var=True)
    assert mean.device.type == "cuda"
    torch.testing.assert_close(mean.cpu(), ref[0], rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(var.cpu(), ref[1], rtol=1e-6, atol=1e-10)
    torch.testing.assert_close(model.predict_hamiltonian(X[:7].cuda()).cpu(), H_ref, rtol=1e-8, atol=1e-10)
    traj = model.rollout(X[0].cuda(), torch.linspace(0, 1, 11, device="cuda"))
    assert traj.device.type == "cuda" and traj.shape == (11, 2)
    result = quiet_fit(model, max_iter=5)
    assert math.isfinite(result.loss)


# ------------------------------------------------------------------ multi-start
def test_fit_keeps_the_best_start():
    """A bad start (r ~ 1e-6 and a tiny signal variance: r stays ~0, measured loss +0.064) vs a good
    one (measured -0.063, r = 0.084): the better loss wins, whatever the order; starts that break
    down numerically (NaN lengthscale; a huge one, which drifts to NaN) are skipped."""
    traj = magnet_training_data(num_points=101, noise_std=0.15, t_end=20.0)
    data = prepare_data(traj.t, traj.x, u=traj.u, noise_scale=1.0)  # raw variances: the losses above were measured so

    def bad(model):
        model.structure.R.entries.learned = 1e-6
        model.covar_module.base_kernel.outputscale = torch.tensor(1e-3, dtype=D64)

    def good(model):
        model.structure.R.entries.learned = 0.3

    def nan_lengthscale(model):
        with torch.no_grad():
            model.covar_module.base_kernel.base_kernel.raw_lengthscale.fill_(float("nan"))

    def huge_lengthscale(model):
        model.covar_module.base_kernel.base_kernel.lengthscale = torch.tensor(50.0, dtype=D64)

    single = {}
    for name, start in (("bad", bad), ("good", good)):
        model = ExactPHSModel.from_data(data, magnet_structure())
        start(model)
        single[name] = (quiet_fit(model, start="given").loss, learned_r(model.structure))
    assert single["bad"][1] < 1e-3  # the bad start collapses r (start="given": fit_exact's pre-fit start would rescue it)
    assert single["good"][1] == pytest.approx(0.1, rel=0.25)
    assert single["good"][0] < single["bad"][0] - 0.1
    for starts in ([bad, good], [good, bad], [nan_lengthscale, bad, huge_lengthscale, good]):
        model = ExactPHSModel.from_data(data, magnet_structure())
        result = quiet_fit(model, starts=starts, start="given")
        assert not model.training
        assert result.loss == pytest.approx(single["good"][0], abs=1e-10)
        assert learned_r(model.structure) == pytest.approx(single["good"][1], rel=1e-8)
        with torch.no_grad():
            assert float(exact_mll_loss(model.train())) == pytest.approx(result.loss, abs=1e-12)
        model.eval()


def test_fit_breakdown_is_a_clear_error():
    """A fit that breaks down numerically raises FloatingPointError (not gpytorch's NanError from
    inside a Cholesky), and a multi-start fit whose every start breaks down says so."""
    X, dX = magnet_cloud(40, seed=4)
    model = ExactPHSModel(X, dX, magnet_structure())
    with torch.no_grad():
        model.covar_module.base_kernel.base_kernel.raw_lengthscale.fill_(float("nan"))
    with pytest.raises(FloatingPointError):
        quiet_fit(model)

    def nan_lengthscale(model):
        with torch.no_grad():
            model.covar_module.base_kernel.base_kernel.raw_lengthscale.fill_(float("nan"))

    fresh = ExactPHSModel(X, dX, magnet_structure())
    initial = {k: v.clone() for k, v in fresh.state_dict().items()}
    with pytest.raises(FloatingPointError, match="every start"):
        quiet_fit(fresh, starts=[nan_lengthscale, nan_lengthscale], start="given")
    for key, value in fresh.state_dict().items():  # left as it was, not at a broken start
        assert torch.equal(value, initial[key]), key


def test_the_default_prefit_start_rescues_a_collapsing_start():
    """The start under which r collapses to 0 (test above) reaches the good optimum with fit_exact's default
    pre-fit start, which sets r from a polynomial-H least-squares fit of the same data."""
    traj = magnet_training_data(num_points=101, noise_std=0.15, t_end=20.0)
    data = prepare_data(traj.t, traj.x, u=traj.u, noise_scale=1.0)
    results = {}
    for start in ("given", "prefit"):
        model = ExactPHSModel.from_data(data, magnet_structure())
        model.structure.R.entries.learned = 1e-6
        model.covar_module.base_kernel.outputscale = torch.tensor(1e-3, dtype=D64)
        results[start] = (quiet_fit(model, start=start).loss, learned_r(model.structure))
    assert results["given"][1] < 1e-3
    assert results["prefit"][1] == pytest.approx(0.1, rel=0.25) and results["prefit"][0] < results["given"][0] - 0.1


def test_training_covariance_equals_gpytorchs_marginal_covariance():
    """K_y of training_covariance (the noise operator's parts added in place) against gpytorch's own
    likelihood(model(X)).covariance_matrix, and its gradient, for the homoscedastic, the fixed-plus-learned
    diagonal and the dense errors-in-variables noise (with a learned scale)."""
    from phs_torch.noise import DenseNoiseGaussianLikelihood

    gen = torch.Generator().manual_seed(5)
    X = torch.randn(30, 2, dtype=D64, generator=gen)
    dX = torch.stack([X[:, 1], -X[:, 0] - 0.3 * X[:, 1]], 1)
    B = torch.randn(60, 60, dtype=D64, generator=gen)
    likelihoods = [None, "fixed", DenseNoiseGaussianLikelihood(0.01 * B @ B.T / 60, learn_scale=True)]
    for likelihood in likelihoods:
        fixed = torch.full((30, 2), 0.05, dtype=D64) if likelihood == "fixed" else None
        model = ExactPHSModel(X, dX, magnet_structure(), noise=fixed,
                              likelihood=None if likelihood in (None, "fixed") else likelihood)
        model.train()
        with torch.no_grad():
            for p in model.parameters():  # away from the start values, every one in play
                p.add_(0.1)
        K = model.training_covariance()
        with gpytorch.settings.max_cholesky_size(10**6):
            ref = model.likelihood(model(X)).covariance_matrix
        torch.testing.assert_close(K, ref, rtol=0, atol=1e-13)
        W = torch.randn(60, 60, dtype=D64, generator=gen)
        params = [p for p in model.parameters() if p.requires_grad]
        grads = [torch.autograd.grad((M * W).sum(), params, allow_unused=True) for M in (K, ref)]
        for a, b in zip(*grads):
            assert (a is None) == (b is None)
            if a is not None:
                torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)
