"""The units transform on the model: a GP-PHS fitted in standardised units predicts, samples and rolls out in
the data's units.

Independent reference: the same GP written directly in data units. With x = mu + D z, t = T s and H = c H~,
the standardised SE prior (lengthscales l~, outputscale sf~^2, homoscedastic noise s~^2) is the data-unit SE
prior with lengthscales D l~, outputscale c^2 sf~^2 and per-component noise (D / T)^2 s~^2 on the derivatives,
and the data-unit structure is the user's own: both models must agree to the rounding of the (worse conditioned)
data-unit solve.
"""

from __future__ import annotations

import copy

import pytest
import torch

from phs_torch.bands import sample_rollout
from phs_torch.models import ExactPHSModel
from phs_torch.sampling import sample_hamiltonians
from phs_torch.structure import DiagonalDissipation, PHSStructure, Standardisation, StandardisedStructure

D64 = torch.float64
J2 = [[0.0, 1.0], [-1.0, 0.0]]


def _pair():
    gen = torch.Generator().manual_seed(3)
    N = 30
    x = torch.randn(N, 2, generator=gen, dtype=D64) * torch.tensor([3.0, 0.02], dtype=D64) + torch.tensor([10.0, -1.0], dtype=D64)
    dx = torch.randn(N, 2, generator=gen, dtype=D64) * torch.tensor([0.5, 1e-3], dtype=D64)
    u = torch.randn(N, 1, generator=gen, dtype=D64)
    structure = PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 0.3], [False, True]), G=[[0.0], [2e-3]])
    st = Standardisation(x.mean(0), x.std(0), 0.7, 1.9)
    ell, sf2, s2 = torch.tensor([0.8, 1.3], dtype=D64), 2.5, 1e-2
    standardised = ExactPHSModel(st.states(x), st.derivatives(dx), StandardisedStructure(structure, st), u, initialize=False)
    standardised.covar_module.base_kernel.base_kernel.lengthscale = ell
    standardised.covar_module.base_kernel.outputscale = sf2
    standardised.likelihood.noise = s2
    noise = ((st.D / st.T) ** 2 * s2).expand(N, 2).clone()
    data = ExactPHSModel(x, dx, copy.deepcopy(structure), u, noise=noise, learn_additional_noise=False, initialize=False)
    data.likelihood.noise_covar.noise = noise.reshape(-1)  # exactly (the constructor clamps)
    data.covar_module.base_kernel.base_kernel.lengthscale = st.D * ell
    data.covar_module.base_kernel.outputscale = float(st.c) ** 2 * sf2
    return standardised.eval(), data.eval(), x, st


def test_the_transform_is_on_the_model_and_in_its_state_dict():
    model, _, _, st = _pair()
    assert model.transform is st and model.data_structure is model.structure.original
    keys = model.state_dict().keys()
    assert {"transform.mu", "transform.D", "transform.T", "transform.c"} <= set(keys)


def test_predictions_are_those_of_the_data_unit_gp():
    model, reference, x, _ = _pair()
    gen = torch.Generator().manual_seed(5)
    xt = x[:7] + torch.randn(7, 2, generator=gen, dtype=D64) * x.std(0)
    u = torch.randn(7, 1, generator=gen, dtype=D64)
    for mine, theirs in [(model.predict_hamiltonian(xt, return_var=True), reference.predict_hamiltonian(xt, return_var=True)),
                         (model.predict_derivative(xt, u, return_var=True), reference.predict_derivative(xt, u, return_var=True)),
                         (model.predict_output(xt, return_var=True), reference.predict_output(xt, return_var=True))]:
        for a, b in zip(mine, theirs):
            assert torch.allclose(a, b, rtol=1e-6, atol=1e-9 * float(b.abs().max())), (a, b)
    assert torch.allclose(model.predict_gradient(xt), reference.predict_gradient(xt), rtol=1e-6)
    assert torch.allclose(model.drift(xt), reference.drift(xt), rtol=1e-6)


def test_rollouts_and_vector_fields_are_in_the_data_units_and_time():
    model, reference, x, _ = _pair()
    x0 = x[:3]
    t = torch.linspace(0.0, 1.0, 5, dtype=D64)
    u = lambda s: torch.sin(3 * s).reshape(1)  # noqa: E731  (a signal of the data's time)
    mine = model.rollout(x0, t, u, rtol=1e-9, atol=1e-11)
    theirs = reference.rollout(x0, t, u, rtol=1e-9, atol=1e-11)
    assert torch.allclose(mine, theirs, rtol=1e-7, atol=1e-9 * float(x.abs().max()))
    field = model.vector_field(u)
    assert torch.allclose(field(torch.tensor(0.3, dtype=D64), x0), reference.vector_field(u)(torch.tensor(0.3, dtype=D64), x0),
                          rtol=1e-6)
    with pytest.raises(ValueError, match="x0"):
        model.rollout(torch.zeros(3, dtype=D64), t)


def test_samples_speak_the_data_units():
    """Sampled H, its gradient and the sampled fields in data units: the closed-form gradient equals autograd of the
    data-unit values, and the energy integrated along a band equals the sample evaluated on its trajectory."""
    model, _, x, st = _pair()
    samples = sample_hamiltonians(model, 8, seed=0, num_features=256)
    assert samples.transform is not None
    xs = x[:5].expand(8, 5, 2).clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(samples.evaluate(xs).sum(), xs)
    assert torch.allclose(samples.gradient(xs.detach()), auto, rtol=1e-8, atol=1e-12)
    inner = samples.in_model_units()
    assert torch.allclose(samples.evaluate(xs.detach()), st.c * inner.evaluate(st.states(xs.detach())), rtol=1e-12)
    t = torch.linspace(0.0, 1.0, 5, dtype=D64)
    u = lambda s: torch.cos(s).reshape(1)  # noqa: E731
    bands = sample_rollout(samples, x[0], t, u, energy="integrate", rtol=1e-10, atol=1e-12)
    evaluated = samples.evaluate(bands.trajectories.movedim(1, 0)).movedim(0, 1)
    assert torch.allclose(bands.energy, evaluated, rtol=1e-6, atol=1e-8 * float(evaluated.abs().max()))
    # the data-unit power balance: dH_s/dt = grad H_s . f_s = -grad^T R grad + grad . G u
    xs0 = xs.detach()
    f = samples.vector_field(u)(torch.tensor(0.2, dtype=D64), xs0)
    balance = samples.power_balance(xs0, u(torch.tensor(0.2, dtype=D64)))
    assert torch.allclose((samples.gradient(xs0) * f).sum(-1), balance, rtol=1e-9, atol=1e-12 * float(balance.abs().max()))


def test_the_transform_moves_and_round_trips_through_the_payload():
    model, _, x, _ = _pair()
    payload = model.training_payload()
    assert payload["transform"] is not None
    rebuilt = ExactPHSModel.from_payload(payload, copy.deepcopy(model.data_structure))
    rebuilt.load_state_dict(model.state_dict())
    rebuilt.eval()
    assert torch.equal(rebuilt.predict_hamiltonian(x[:4]), model.predict_hamiltonian(x[:4]))
    assert torch.equal(rebuilt.predict_derivative(x[:4], torch.ones(4, 1, dtype=D64)),
                       model.predict_derivative(x[:4], torch.ones(4, 1, dtype=D64)))


def test_a_variational_model_with_the_transform_is_the_data_unit_one():
    """The sparse model in standardised units (inducing values of H~ at Z~, whitened q(v)) against the data-unit
    model with inducing points mu + D Z~ and the mapped hyperparameters: K_uu scales by c^2, so the whitened q(v)
    is the same and so are the predictions (to the jitter's rounding)."""
    from phs_torch.models import VariationalPHSModel

    _, _, x, st = _pair()
    gen = torch.Generator().manual_seed(7)
    Zs = torch.randn(6, 2, generator=gen, dtype=D64)
    structure = PHSStructure(2, J=J2, R=DiagonalDissipation(2, [0.0, 0.3], [False, True]), G=[[0.0], [2e-3]])
    ell, sf2 = torch.tensor([0.9, 1.4], dtype=D64), 1.7
    sparse = VariationalPHSModel(Zs, StandardisedStructure(structure, st), variational_distribution="cholesky")
    dense = VariationalPHSModel(st.data_states(Zs), copy.deepcopy(structure), variational_distribution="cholesky")
    mean = torch.randn(6, generator=gen, dtype=D64)
    chol = torch.tril(0.3 * torch.randn(6, 6, generator=gen, dtype=D64)) + torch.eye(6, dtype=D64)
    for model, lengthscale, outputscale in ((sparse, ell, sf2), (dense, st.D * ell, float(st.c) ** 2 * sf2)):
        model.covar_module.base_kernel.base_kernel.lengthscale = lengthscale
        model.covar_module.base_kernel.outputscale = outputscale
        q = model.variational_strategy._variational_distribution
        with torch.no_grad():
            q.variational_mean.copy_(mean)
            q.chol_variational_covar.copy_(chol)
        model.eval()
    dense.variational_strategy.jitter_val = sparse.variational_strategy.jitter_val * float(st.c) ** 2  # (K_uu's scale)
    assert sparse.transform is st and dense.transform is None
    xt = x[:5]
    for a, b in zip(sparse.predict_hamiltonian(xt, return_var=True), dense.predict_hamiltonian(xt, return_var=True)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-8 * float(b.abs().max()))
    u = torch.ones(5, 1, dtype=D64)
    for a, b in zip(sparse.predict_derivative(xt, u, return_var=True), dense.predict_derivative(xt, u, return_var=True)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-8 * float(b.abs().max()))
    samples = sample_hamiltonians(sparse, 4, seed=0, num_features=64)
    assert samples.transform is not None and samples(xt).shape == (4, 5)
