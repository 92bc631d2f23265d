"""Posterior Hamiltonian sample paths and sampled trajectory bands.

Monte Carlo moments against the exact posterior, the RFF prior against the kernel, the power balance
of every sample along its trajectory, closed form vs autograd, the Laplace Hessian against finite
differences, reproducibility, ``.to()`` and argument errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from gpytorch.kernels import RQKernel, ScaleKernel
from torch import nn

from phs_torch.bands import TrajectoryBands, quantiles, sample_rollout
from phs_torch.models import ExactPHSModel
from phs_torch.dynamics import rollout
from phs_torch.sampling import sample_hamiltonians
from phs_torch.training import StructurePosterior, laplace_structure
from phs_torch.structure import DiagonalDissipation, PHSStructure, SkewSymmetricMatrix
from phs_torch.systems import magnet_oscillator
from phs_torch.training import exact_mll_loss, fit_exact

DT = torch.float64
G_MAGNET = torch.tensor([[0.0], [1.0]], dtype=DT)


def magnet_structure(r: float = 0.3, learn: bool = True) -> PHSStructure:
    return PHSStructure(
        2,
        J=SkewSymmetricMatrix(2, [1.0]),
        R=DiagonalDissipation(2, [0.0, r], [False, learn]),
        G=G_MAGNET,
    )


def magnet_model(N: int = 30, seed: int = 0, heteroscedastic: bool = True, structure: PHSStructure | None = None) -> ExactPHSModel:
    """A small exact model on noisy derivatives of the magnet oscillator at random states (no fit)."""
    gen = torch.Generator().manual_seed(seed)
    x = 2.5 * torch.rand(N, 2, generator=gen, dtype=DT) - 1.25
    x[:, 0] *= 2.0
    u = 0.1 * torch.randn(N, 1, generator=gen, dtype=DT)
    dx = magnet_oscillator().derivative(x, u)
    noise = 0.01 + 0.02 * torch.rand(N, 2, generator=gen, dtype=DT)
    dx = dx + noise.sqrt() * torch.randn(N, 2, generator=gen, dtype=DT)
    structure = structure or magnet_structure()
    if structure.m == 0:
        u = None
    model = ExactPHSModel(x, dx, structure, u, noise=noise if heteroscedastic else None)
    base = model.covar_module.base_kernel
    base.outputscale = torch.tensor(4.0, dtype=DT)
    base.base_kernel.lengthscale = torch.tensor([1.3, 1.7], dtype=DT)
    if heteroscedastic:
        model.likelihood.second_noise = torch.tensor(1e-3, dtype=DT)
    else:
        model.likelihood.noise = torch.tensor(0.02, dtype=DT)
    return model.eval()


@pytest.fixture(scope="module")
def model() -> ExactPHSModel:
    return magnet_model()


def exact_covariance(model: ExactPHSModel, x: torch.Tensor) -> torch.Tensor:
    """Exact posterior covariance of H at x (M, n): k(x, x) - k_Hf K_y^{-1} k_fH, (M, M)."""
    with torch.no_grad():
        L, _ = model.posterior_cache()
        cross = model.covar_module.hamiltonian_cross_covariance(x, model.train_x)
        V = torch.linalg.solve_triangular(L, cross.T, upper=False)
        return model.covar_module.base_kernel(x, x).to_dense() - V.T @ V


@pytest.mark.parametrize("frequencies", ["quadrature", "random"])
def test_monte_carlo_moments_match_exact_posterior(model: ExactPHSModel, frequencies: str) -> None:
    """Mean, variance and the variance of differences H(x_i) - H(x_0) (what the gradient data identify; the
    marginal variance is dominated by the unidentified constant) against the exact posterior.

    Quadrature features represent the kernel to ~1e-9 here, so the tolerance is Monte Carlo error alone;
    random features add an O(1/sqrt(F)) kernel error (~5 % on these variances at F = 4096)."""
    S = 4000
    H = sample_hamiltonians(model, S, num_features=4096, seed=1, frequencies=frequencies)
    gen = torch.Generator().manual_seed(5)
    x = 3.0 * torch.rand(25, 2, generator=gen, dtype=DT) - 1.5
    with torch.no_grad():
        mean, var = model.predict_hamiltonian(x, return_var=True)
        values = H(x)
    assert values.shape == (S, 25)
    C = exact_covariance(model, x)
    assert torch.allclose(C.diagonal(), var)
    # mean: unbiased for any features; Monte Carlo standard error std / sqrt(S)
    z = (values.mean(0) - mean) / (var.sqrt() / math.sqrt(S))
    assert float(z.abs().max()) < 4.5, z
    D = torch.eye(25, dtype=DT)[1:] - torch.eye(25, dtype=DT)[0]
    diff_ratio = (values @ D.T).var(0) / (D @ C @ D.T).diagonal()
    ratio = values.var(0) / var
    mc = 4.5 * math.sqrt(2 / S)  # relative Monte Carlo error of a variance, 4.5 sigma
    feature_error = 0.0 if frequencies == "quadrature" else 0.12
    assert float((diff_ratio - 1).abs().max()) < mc + feature_error, diff_ratio
    assert float((ratio - 1).abs().max()) < mc + feature_error, ratio
    if frequencies == "quadrature":
        assert abs(float(diff_ratio.mean()) - 1) < 3 * math.sqrt(2 / S)
    # the gradient's mean matches the posterior mean gradient (per-sample path, closed form)
    grads = H.gradient(x[:5].expand(S, 5, 2))
    grad_mean = model.predict_gradient(x[:5])
    assert torch.allclose(grads.mean(0), grad_mean, atol=4.5 * float(grads.std(0).max()) / math.sqrt(S))


def test_homoscedastic_noise_moments() -> None:
    model = magnet_model(heteroscedastic=False)
    S = 3000
    H = sample_hamiltonians(model, S, num_features=2048, seed=2, frequencies="quadrature")
    x = torch.tensor([[0.3, -0.2], [1.5, 0.8], [-2.0, 1.0], [0.0, 0.0]], dtype=DT)
    with torch.no_grad():
        mean, var = model.predict_hamiltonian(x, return_var=True)
        values = H(x)
    C = exact_covariance(model, x)
    assert float(((values.mean(0) - mean) / (var.sqrt() / math.sqrt(S))).abs().max()) < 4.5
    emp = torch.cov(values.T)
    D = torch.eye(4, dtype=DT)[:3] - torch.eye(4, dtype=DT)[3]
    assert float(((D @ emp @ D.T).diagonal() / (D @ C @ D.T).diagonal() - 1).abs().max()) < 4.5 * math.sqrt(2 / S)


def test_rff_prior_covariance_matches_kernel(model: ExactPHSModel) -> None:
    x = torch.tensor([[0.0, 0.0], [0.5, -0.3], [1.2, 0.9], [-1.0, 2.0], [3.0, -1.0]], dtype=DT)
    with torch.no_grad():
        k = model.covar_module.base_kernel(x, x).to_dense()
    sf2 = float(model.covar_module.base_kernel.outputscale.detach())
    # the features' kernel sf^2 phi^T phi (given the frequencies): error O(sf^2 / sqrt(F / 2)) for random
    # frequencies, ~0 for the quadrature rule within its range
    H = sample_hamiltonians(model, 1, num_features=2**15, seed=3)
    phi = H.features(x)
    assert phi.shape == (5, 2**15)
    assert torch.allclose(phi.pow(2).sum(-1), torch.ones(5, dtype=DT))  # cos^2 + sin^2: exact prior variance
    assert float((sf2 * phi @ phi.T - k).abs().max()) < 5 * sf2 / math.sqrt(2**14)
    Hq = sample_hamiltonians(model, 1, num_features=2048, seed=3, frequencies="quadrature")
    assert Hq.num_features == 2048 and float(Hq.prior_path.frequency_weights.sum()) == pytest.approx(1.0)
    assert torch.allclose(sf2 * Hq.features(x) @ Hq.features(x).T, k, atol=1e-9)
    # empirical covariance of prior sample paths
    S = 6000
    H = sample_hamiltonians(model, S, num_features=2048, seed=4)
    prior = H.prior(x)  # (S, 5)
    assert prior.shape == (S, 5)
    emp = prior.T @ prior / S  # zero prior mean
    tol = sf2 * (5 * math.sqrt(2 / S) + 5 / math.sqrt(1024))
    assert float((emp - k).abs().max()) < tol
    assert abs(float(prior.mean())) < 5 * math.sqrt(sf2 / (S * 5))


def test_closed_form_gradients_match_autograd(model: ExactPHSModel) -> None:
    H = sample_hamiltonians(model, 7, num_features=256, seed=0)
    x = torch.randn(7, 4, 3, 2, dtype=DT)
    assert torch.allclose(H.gradient(x), H.gradient(x, "autograd"), atol=1e-11, rtol=1e-10)
    f_cf, f_ag = H.vector_field(), H.vector_field(method="autograd")
    with torch.no_grad():  # autograd inside a no_grad rollout
        assert torch.allclose(f_cf(torch.tensor(0.0), x), f_ag(torch.tensor(0.0), x), atol=1e-11)
    # paired evaluation equals shared evaluation at the same points, and the update is the model's cross-covariance
    xs = torch.randn(6, 2, dtype=DT)
    assert torch.allclose(H.evaluate(xs.expand(7, 6, 2)), H(xs), atol=1e-11)
    v_update = H(xs) - H.prior(xs)
    assert v_update.shape == (7, 6)


def test_chunked_evaluation_matches(model: ExactPHSModel, monkeypatch: pytest.MonkeyPatch) -> None:
    import phs_torch.sampling.paths as sampling

    H = sample_hamiltonians(model, 5, num_features=64, seed=0)
    x = torch.randn(5, 40, 2, dtype=DT)
    xs = torch.randn(40, 2, dtype=DT)
    full = (H.evaluate(x), H.gradient(x), H(xs), H.prior(xs))
    monkeypatch.setattr(sampling, "_CHUNK_ELEMENTS", 5 * 7 * 100)  # a few rows per chunk
    chunked = (H.evaluate(x), H.gradient(x), H(xs), H.prior(xs))
    for a, b in zip(full, chunked):
        assert torch.allclose(a, b, atol=1e-12)
    xg = x.clone().requires_grad_(True)  # autograd through the chunks
    (g,) = torch.autograd.grad(H.evaluate(xg).sum(), xg)
    assert torch.allclose(g, full[1], atol=1e-10)


def test_power_balance_along_trajectories() -> None:
    """d/dt H_s(x_s(t)) = -grad H_s^T R grad H_s + y^T u: the energy integrated with this right-hand side
    from H_s(x0) equals H_s evaluated at the rolled-out states, for every sample, to ~1e-8."""
    model = magnet_model()
    H = sample_hamiltonians(model, 6, num_features=256, seed=11)
    u = lambda t: 0.3 * torch.sin(2.0 * t).reshape(1)  # noqa: E731
    field = H.vector_field(u)
    x0 = torch.tensor([[1.0, 0.0], [-0.5, 0.7], [0.2, -1.0]], dtype=DT).expand(6, 3, 2).clone()

    def augmented(t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        x = z[..., :2]
        return torch.cat([field(t, x), H.power_balance(x, u(t)).unsqueeze(-1)], -1)

    t = torch.linspace(0.0, 4.0, 41, dtype=DT)
    z0 = torch.cat([x0, H.evaluate(x0).unsqueeze(-1)], -1)
    with torch.no_grad():
        z = rollout(augmented, z0, t, rtol=1e-11, atol=1e-12)
    states, energy = z[..., :2], z[..., 2]  # (T, S, B, 2), (T, S, B)
    direct = H.evaluate(states.movedim(1, 0)).movedim(0, 1)
    assert float((direct - energy).abs().max()) < 1e-8
    assert float((direct[-1] - direct[0]).abs().min()) > 1e-3  # the energy did change (not a trivial check)
    # vector-field level: dH_s/dt = grad H_s (autograd) . f_s(x) equals the right-hand side
    tk = torch.tensor(1.3, dtype=DT)
    xk = states[13]
    with torch.enable_grad():
        xg = xk.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(H.evaluate(xg).sum(), xg)
    dH = (grad * field(tk, xk)).sum(-1)
    assert torch.allclose(dH, H.power_balance(xk, u(tk)), atol=1e-11)
    # the bands' energies (integrated and evaluated) agree with the direct evaluation
    for mode in ("integrate", "evaluate"):
        bands = sample_rollout(H, x0[0], t, u, rtol=1e-10, atol=1e-12, energy=mode)
        assert torch.allclose(bands.trajectories, states, atol=1e-7)
        assert float((bands.energy - direct).abs().max()) < 1e-7


def test_no_input_samples_dissipate() -> None:
    model = magnet_model()
    H = sample_hamiltonians(model, 5, num_features=512, seed=12)
    t = torch.linspace(0.0, 10.0, 101, dtype=DT)
    bands = sample_rollout(H, torch.tensor([[1.5, 0.0]], dtype=DT), t, rtol=1e-9, atol=1e-11)
    assert bands.trajectories.shape == (101, 5, 1, 2)
    assert bands.energy.shape == (101, 5, 1)
    assert bool((bands.energy[1:] - bands.energy[:-1] <= 1e-9).all())  # passivity with u = 0


def test_state_dependent_structure() -> None:
    class StateJ(nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            a = 1.0 + 0.5 * x[..., 0] ** 2
            zero = torch.zeros_like(a)
            return torch.stack([torch.stack([zero, a], -1), torch.stack([-a, zero], -1)], -2)

    structure = PHSStructure(2, J=StateJ(), R=DiagonalDissipation(2, [0.0, 0.2]), G=G_MAGNET)
    model = magnet_model(N=20, structure=structure)
    S = 2000
    H = sample_hamiltonians(model, S, num_features=2048, seed=0)
    assert H.skew is None
    x = torch.tensor([[0.2, 0.1], [-1.0, 0.5]], dtype=DT)
    mean, var = model.predict_hamiltonian(x, return_var=True)
    values = H(x)
    assert float(((values.mean(0) - mean) / (var.sqrt() / math.sqrt(S))).abs().max()) < 4.5
    xs = torch.randn(S, 3, 2, dtype=DT)
    A = structure.interconnection(xs)
    expected = (A @ H.gradient(xs, "autograd").unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(H.vector_field()(torch.tensor(0.0), xs), expected, atol=1e-10)
    grad = H.gradient(xs)
    R = structure.dissipation(xs)
    assert torch.allclose(H.power_balance(xs), -(grad.unsqueeze(-2) @ R @ grad.unsqueeze(-1)).reshape(S, 3), atol=1e-10)
    with pytest.raises(ValueError, match="constant J/R"):
        laplace_structure(model)


def test_laplace_structure_hessian_and_samples() -> None:
    model = magnet_model(N=60, seed=0)
    fit_exact(model, max_iter=100)
    post = laplace_structure(model)
    assert isinstance(post, StructurePosterior)
    assert post.mean.shape == (1,) and post.covariance.shape == (1, 1)
    # the Hessian of the total negative log marginal likelihood against central differences
    (param,) = [p for _, p in model.structure.named_parameters() if p.requires_grad and p.numel()]
    total = lambda: float(exact_mll_loss(model.train()) * model.train_targets.numel())  # noqa: E731
    h, theta = 1e-3, param.detach().clone()
    with torch.no_grad():
        f0 = total()
        param.copy_(theta + h)
        fp = total()
        param.copy_(theta - h)
        fm = total()
        param.copy_(theta)
    model.eval()
    fd = (fp - 2 * f0 + fm) / h**2
    assert abs(1.0 / float(post.covariance) - fd) < 1e-4 * abs(fd) + 1e-3
    H = sample_hamiltonians(model, 400, num_features=1024, seed=0, structure_posterior=post)
    r = H.dissipation[:, 1, 1]
    assert bool((r > 0).all()) and bool((H.dissipation[:, 0, 0] == 0).all())
    assert torch.allclose(H.skew, model.structure.skew().detach().expand(400, 2, 2))
    raw_std = float(post.covariance.sqrt())
    r_hat = float(model.structure.dissipation()[1, 1])
    assert float(r.std()) == pytest.approx(raw_std * float(torch.sigmoid(theta)), rel=0.25)
    assert float(r.mean()) == pytest.approx(r_hat, rel=0.1)
    # the model's parameters are restored after drawing per-sample structures
    assert torch.equal(param.detach(), theta)
    # the "laplace" shortcut equals passing the posterior
    H2 = sample_hamiltonians(model, 400, num_features=1024, seed=0, structure_posterior="laplace")
    assert torch.allclose(H2.dissipation, H.dissipation)


def test_reproducible_from_seed(model: ExactPHSModel) -> None:
    a = sample_hamiltonians(model, 4, num_features=64, seed=7)
    b = sample_hamiltonians(model, 4, num_features=64, seed=7)
    c = sample_hamiltonians(model, 4, num_features=64, seed=8)
    for name, buf in a.named_buffers():
        assert torch.equal(buf, dict(b.named_buffers())[name]), name
    assert not torch.equal(a.prior_path.weights, c.prior_path.weights)
    torch.manual_seed(0)
    d = sample_hamiltonians(model, 4, num_features=64)
    torch.manual_seed(0)
    e = sample_hamiltonians(model, 4, num_features=64)
    assert torch.equal(d.updates[0].weights, e.updates[0].weights)


def test_to_moves_buffers(model: ExactPHSModel) -> None:
    H = sample_hamiltonians(model, 3, num_features=128, seed=0)
    x = torch.randn(3, 5, 2, dtype=DT)
    ref = H.evaluate(x)
    H32 = H.to(torch.float32)
    assert all(b.dtype == torch.float32 for b in H32.buffers() if b.is_floating_point())
    out = H32.evaluate(x.float())
    assert out.dtype == torch.float32 and torch.allclose(out.double(), ref, atol=1e-3, rtol=1e-3)
    H.to(torch.float64)
    assert model.train_x.dtype == DT  # the model is untouched (the samples hold copies)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda() -> None:
    model = magnet_model()
    H = sample_hamiltonians(model, 8, num_features=256, seed=0)
    x = torch.randn(8, 4, 2, dtype=DT)
    ref, grad = H.evaluate(x), H.gradient(x)
    Hc = H.to("cuda")
    assert torch.allclose(Hc.evaluate(x.cuda()).cpu(), ref, atol=1e-10)
    assert torch.allclose(Hc.gradient(x.cuda()).cpu(), grad, atol=1e-10)
    t = torch.linspace(0.0, 2.0, 21, dtype=DT)
    bands = sample_rollout(Hc, torch.tensor([1.0, 0.0], dtype=DT), t)
    assert bands.trajectories.device.type == "cuda"
    cpu = sample_rollout(sample_hamiltonians(model, 8, num_features=256, seed=0), torch.tensor([1.0, 0.0], dtype=DT), t)
    assert torch.allclose(bands.trajectories.cpu(), cpu.trajectories, atol=1e-6)
    model_cuda = magnet_model().to("cuda")
    Hg = sample_hamiltonians(model_cuda, 8, num_features=256, seed=0)  # drawn on the CPU: same numbers
    assert torch.allclose(Hg.frequencies.cpu(), H.frequencies.cpu())
    assert torch.allclose(Hg.updates[0].weights.cpu(), H.updates[0].weights.cpu(), atol=1e-8)


def test_bands_quantiles_and_coverage() -> None:
    gen = torch.Generator().manual_seed(0)
    values = torch.randn(5, 301, 2, 3, generator=gen, dtype=DT)  # (T, S, B, n)
    q = torch.tensor([0.05, 0.5, 0.975], dtype=DT)
    ref = np.quantile(values.numpy(), q.numpy(), axis=1, method="weibull")  # Hyndman & Fan definition 6
    assert torch.allclose(quantiles(values, q, dim=1), torch.from_numpy(ref))
    energy = torch.zeros(5, 301, 2, dtype=DT)
    bands = TrajectoryBands.from_trajectories(torch.arange(5, dtype=DT), values, energy, (0.5, 0.9))
    assert bands.lower.shape == (2, 5, 2, 3) and bands.mean.shape == (5, 2, 3)
    lo, hi = bands.band(0.9)
    truth = torch.where(torch.arange(3) == 0, hi + 1.0, 0.5 * (lo + hi))  # component 0 always outside
    assert bands.coverage(truth, 0.9) == pytest.approx(2 / 3)
    assert bands.coverage(truth, t_max=1.0) == {0.5: pytest.approx(2 / 3), 0.9: pytest.approx(2 / 3)}
    assert bands.width(0.9) == pytest.approx(float((hi - lo).mean()))
    with pytest.raises(ValueError, match="not one of the computed levels"):
        bands.band(0.8)
    with pytest.raises(ValueError, match="truth"):
        bands.coverage(torch.zeros(4, 3))


def test_bad_arguments(model: ExactPHSModel) -> None:
    with pytest.raises(ValueError, match="num_samples"):
        sample_hamiltonians(model, 0)
    with pytest.raises(ValueError, match="num_features"):
        sample_hamiltonians(model, 2, num_features=33)
    with pytest.raises(TypeError, match="seed"):
        sample_hamiltonians(model, 2, seed=1.5)
    with pytest.raises(TypeError, match="model"):
        sample_hamiltonians("model", 2)
    with pytest.raises(ValueError, match="structure_posterior"):
        sample_hamiltonians(model, 2, structure_posterior="mcmc")
    fixed = magnet_model(structure=magnet_structure(learn=False))
    with pytest.raises(ValueError, match="no learnable"):
        sample_hamiltonians(fixed, 2, structure_posterior="laplace")
    rq = ExactPHSModel(model.train_x, model.train_y, magnet_structure(), base_kernel=ScaleKernel(RQKernel()).double())
    with pytest.raises(ValueError, match="SE base kernel"):
        sample_hamiltonians(rq, 2)
    H = sample_hamiltonians(model, 3, num_features=16, seed=0)
    with pytest.raises(ValueError, match="3 samples in its first axis"):
        H.evaluate(torch.zeros(4, 2, dtype=DT))
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        H(torch.zeros(4, 3, dtype=DT))
    with pytest.raises(ValueError, match="method"):
        H.gradient(torch.zeros(3, 1, 2, dtype=DT), method="numeric")
    t = torch.linspace(0, 1, 5, dtype=DT)
    with pytest.raises(ValueError, match="x0"):
        sample_rollout(H, torch.zeros(2, 3), t)
    with pytest.raises(ValueError, match="levels"):
        sample_rollout(H, torch.zeros(2), t, levels=(0.5, 1.0))
    with pytest.raises(ValueError, match="energy"):
        sample_rollout(H, torch.zeros(2), t, energy="exact")
    with pytest.raises(ValueError, match="strictly increasing"):
        sample_rollout(H, torch.zeros(2), t.flip(0))
    with pytest.raises(TypeError, match="samples"):
        sample_rollout(model, torch.zeros(2), t)
    with pytest.raises(ValueError, match="input"):
        sample_hamiltonians(magnet_model(structure=PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0]))), 2).vector_field(u=1.0)


def test_compat_pred_H_std_and_sample_trajectories() -> None:
    import numpy as np

    from phs_torch.compat import Hyp, Model
    from phs_torch.systems import magnet_training_data

    train = magnet_training_data(num_points=101, seed=0)
    hyp = Hyp(sn=[0.1, True], sd=[3.0, True], l=[[2.0, 2.0], [True, True]], JR=[[0.0, 1.0, -0.5], [False, False, True]])
    G = lambda x: np.array([0.0, 1.0])  # noqa: E731
    u = lambda t: 0.1 * np.sin(t)  # noqa: E731
    dX = (train.dx_true + 0.05 * torch.randn(train.dx_true.shape, generator=torch.Generator().manual_seed(0), dtype=DT)).numpy().T
    model = Model(train.t.numpy(), train.x.numpy().T, dX=dX, G=G, u=u, hyp=hyp)  # measured dX: no time-GP fit
    model.train()
    X_test = np.array([[0.0, 1.0, -2.0], [0.0, 0.5, 1.0]])
    H, std = model.pred_H(X_test, return_std=True)
    assert np.allclose(H, model.pred_H(X_test)) and H.min() == 0.0
    _, var = model.model_.predict_hamiltonian(torch.as_tensor(X_test.T), return_var=True)
    assert np.allclose(std, var.sqrt().detach().numpy())
    t = np.linspace(0.0, 5.0, 51)
    traj = model.sample_trajectories(t, [1.0, 0.0], num_samples=8, seed=0)
    assert traj.shape == (8, 51, 2)
    assert np.array_equal(traj, model.sample_trajectories(t, [1.0, 0.0], num_samples=8, seed=0))
    assert np.allclose(traj[:, 0], [1.0, 0.0]) and traj[:, -1].std(0).max() > 0
    mean = model.pred_trajectory(t, [1.0, 0.0])
    assert np.abs(traj.mean(0) - mean).max() < 0.3
    forced = model.sample_trajectories(t[:11], [1.0, 0.0], u=lambda t: 0.5, num_samples=3, seed=0)
    assert forced.shape == (3, 11, 2) and not np.allclose(forced, traj[:3, :11])
    with pytest.raises(ValueError, match="x0"):
        model.sample_trajectories(t, [1.0, 0.0, 0.0])


def test_smoothing_autocorrelation_time() -> None:
    from phs_torch.derivatives import smoothing_autocorrelation_time
    from phs_torch.derivatives import DerivativeEstimate, measured_derivatives

    N, dt, ell = 300, 0.1, 0.5
    t = torch.arange(N, dtype=DT) * dt
    z = torch.zeros(N, 1, dtype=DT)

    def estimate(noise: float) -> DerivativeEstimate:
        hyp = {k: torch.tensor([v], dtype=DT) for k, v in
               (("lengthscale", ell), ("outputscale", 1.0), ("noise", noise), ("mean", 0.0))}
        return DerivativeEstimate(t, z, z, z, z, z, torch.zeros(N, dtype=torch.long), None, [hyp])

    # noise >> signal: the posterior error is the prior, rho_k = exp(-k^2 dt^2 / (2 l^2)), tau = sqrt(2 pi) l / dt
    tau = smoothing_autocorrelation_time(estimate(1e6))
    assert tau.shape == (1, 1)
    assert float(tau) == pytest.approx(math.sqrt(2 * math.pi) * ell / dt, rel=1e-3)
    # little noise: errors decorrelate faster, tau smaller but > 1
    small = float(smoothing_autocorrelation_time(estimate(1e-2)))
    assert 1.0 < small < float(tau)
    # from_data's noise_scale multiplies the derivative variances (default 1: unchanged)
    from phs_torch.data import PHSData

    x = torch.randn(20, 2, generator=torch.Generator().manual_seed(0), dtype=DT)
    var = torch.full((20, 2), 0.01, dtype=DT)
    data = PHSData(x=x, dx=x.flip(-1), dx_var=var, u=None, estimate=measured_derivatives(torch.arange(20.0), x, x, var))
    structure = PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0]))
    assert torch.equal(ExactPHSModel.from_data(data, structure).likelihood.noise_covar.noise, var.reshape(-1))
    assert torch.allclose(ExactPHSModel.from_data(data, structure, noise_scale=3.0).likelihood.noise_covar.noise, 3 * var.reshape(-1))
    with pytest.raises(ValueError, match="noise_scale"):
        ExactPHSModel.from_data(data, structure, noise_scale=0.0)
    with pytest.raises(ValueError, match="no time-GP hyperparameters"):
        smoothing_autocorrelation_time(measured_derivatives(t, z, z))
    with pytest.raises(TypeError, match="DerivativeEstimate"):
        smoothing_autocorrelation_time(z)


def test_band_quantiles_cover_a_new_draw_at_their_level_for_few_samples() -> None:
    """With S = 64 exchangeable draws the band between the (1 -+ level)/2 quantiles holds a further draw with
    probability ``level`` (Monte Carlo over 40,000 repetitions); torch.quantile's positions give less. With
    S = 16 the 95 % band is the sample range, which holds a new draw with probability 15 / 17."""
    gen = torch.Generator().manual_seed(1)
    draws = torch.randn(40_000, 64, generator=gen, dtype=DT)
    new = torch.randn(40_000, generator=gen, dtype=DT)
    for level in (0.5, 0.8, 0.9, 0.95):
        p = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=DT)
        lo, hi = quantiles(draws, p, dim=1)
        assert float(((new >= lo) & (new <= hi)).double().mean()) == pytest.approx(level, abs=0.008)
        lo7, hi7 = torch.quantile(draws, p, dim=1)
        assert float(((new >= lo7) & (new <= hi7)).double().mean()) < level - 0.01
    lo, hi = quantiles(draws[:, :16], torch.tensor([0.025, 0.975], dtype=DT), dim=1)
    assert torch.equal(lo, draws[:, :16].min(1).values) and torch.equal(hi, draws[:, :16].max(1).values)
    assert float(((new >= lo) & (new <= hi)).double().mean()) == pytest.approx(15 / 17, abs=0.008)
