"""The generalisation suite (phs_torch.systems.suite): every case is a valid port-Hamiltonian system
whose closed-form gradient is the gradient of its H, whose simulated training data obey the energy
balance, whose learnable structure reads its learnable values, and whose noise, inside and outside
tests behave as documented. Each check is an independent computation (autograd, finite differences,
eigenvalues, empirical noise statistics), not a call of the code it checks."""

from __future__ import annotations

import pytest
import torch

from phs_torch.systems import (
    CASES,
    SUITE,
    SUITE_CASES,
    get_case,
    get_suite_case,
    simulate,
)
from phs_torch.systems.suite import HELDOUT_CASES, identifiability_variants

D64 = torch.float64

#: the learnable entries' start values, as documented in each case's docstring
STARTS = {
    "pendulum": {"b": 1.0},
    "duffing": {"c": 1.0},
    "rlc": {"R": 0.1},
    "dc_motor": {"K": 1.0},
    "rigid_body": {"r": 1.0},
    "loudspeaker": {"c0": 1.0, "c1": 0.1},
    "lc_tanks": {"R1": 1.0, "R2": 1.0},
    "toda_chain": {"c1": 1.0, "c2": 1.0, "c3": 1.0},
    "morse_chain": {"c1": 1.0, "c2": 1.0},
    "double_pendulum": {"b1": 1.0, "b2": 1.0},
    "lc_ladder": {"Rs": 1.0, "Rl": 1.0},
}
#: the cases checked in the default run: a mechanical one with input (also the banded-noise tests'), a 3-state one
#: without input and a held-out electrical ladder (n = 5); every case's clean training trajectories take seconds to
#: tens of seconds to simulate, so the other cases run with ``pytest -m slow``
DEFAULT_CASES = ("pendulum", "rigid_body", "lc_ladder")
ALL_CASES = [name if name in DEFAULT_CASES else pytest.param(name, marks=pytest.mark.slow)
             for name in SUITE_CASES + HELDOUT_CASES]


@pytest.fixture(scope="module")
def cases(suite_case):
    """The cases by name (the suite and the held-out ones), each with its clean training trajectories simulated
    once per session, when a test first asks for it (the slow part)."""

    class Cases:
        def __getitem__(self, name: str):
            case = suite_case(name)
            case.clean_training()
            return case

    return Cases()


def _sample_states(case, count: int = 24) -> torch.Tensor:
    """Training states (every k-th clean row) and Gaussian states with the training spread: (M, n)."""
    X = torch.cat([tr.x_true for tr in case.clean_training()])
    gen = torch.Generator().manual_seed(1)
    rand = X.mean(0) + 1.5 * X.std(0) * torch.randn(count, case.n, generator=gen, dtype=D64)
    return torch.cat([X[:: max(1, X.shape[0] // count)], rand])


def test_registry_and_known_cases_unchanged():
    assert SUITE_CASES == ("pendulum", "duffing", "rlc", "dc_motor", "rigid_body", "loudspeaker", "lc_tanks", "toda_chain")
    assert set(SUITE) == set(SUITE_CASES)
    assert HELDOUT_CASES == ("morse_chain", "double_pendulum", "lc_ladder") and not set(HELDOUT_CASES) & set(SUITE_CASES)
    assert get_suite_case("lc_ladder").n == 5
    assert get_suite_case("rlc") is not get_suite_case("rlc")  # a fresh case each time
    with pytest.raises(ValueError, match="unknown suite case"):
        get_suite_case("magnet")
    assert {"magnet", "coupled_msd"} <= set(CASES)  # the Lightning known cases keep their names
    assert get_case("magnet").name == "magnet"


@pytest.mark.parametrize("name", ALL_CASES)
def test_true_structure_is_port_hamiltonian(cases, name):
    case = cases[name]
    x = _sample_states(case)
    for structure in (case.system.structure, case.make_structure()):
        J = structure.skew(x).detach().expand(x.shape[0], case.n, case.n)
        R = structure.dissipation(x).detach().expand(x.shape[0], case.n, case.n)
        assert torch.allclose(J, -J.transpose(-1, -2), atol=1e-14)
        assert torch.allclose(R, R.transpose(-1, -2), atol=1e-14)
        assert torch.linalg.eigvalsh(R).min() >= -1e-12
        assert structure.m == case.m
    assert case.n == x.shape[1] and case.test_outside.shape[1] == case.n


@pytest.mark.parametrize("name", ALL_CASES)
def test_closed_form_gradient_is_autograd_of_H(cases, name):
    case = cases[name]
    assert case.system._gradient is not None  # a closed form is given (else gradient() is autograd itself)
    x = _sample_states(case).requires_grad_(True)
    (auto,) = torch.autograd.grad(case.system.hamiltonian(x).sum(), x)
    closed = case.system.gradient(x.detach())
    assert torch.allclose(closed, auto, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ALL_CASES)
def test_training_trajectory_obeys_energy_balance(cases, name):
    r"""dH/dt along the simulated training trajectory (fourth-order central differences of H on a grid
    20x finer than the sampling, over the first 20 samples) equals -gradH^T R gradH + gradH^T G u."""
    case = cases[name]
    spec, clean = case.training[0], case.clean_training()[0]
    h = spec.dt / 20
    t = torch.arange(20 * 20 + 1, dtype=D64) * h
    fine = simulate(case.system, torch.as_tensor(spec.x0, dtype=D64), t, spec.u)
    # the fine run is the training trajectory: it passes through the training samples
    assert torch.allclose(fine.x_true[::20], clean.x_true[:21], rtol=1e-7, atol=1e-8)
    assert torch.equal(fine.x, fine.x_true)  # no noise asked
    x = fine.x_true
    H = case.system.hamiltonian(x)
    dH_fd = (-H[4:] + 8 * H[3:-1] - 8 * H[1:-3] + H[:-4]) / (12 * h)  # at rows 2 .. T-3
    xs = x[2:-2]
    g = case.system.gradient(xs)
    R = case.system.structure.dissipation(xs).expand(xs.shape[0], case.n, case.n)
    power = -torch.einsum("bi,bij,bj->b", g, R, g)
    if case.m:
        u = torch.stack([spec.u(tk) for tk in t[2:-2]])  # (T, m)
        G = case.system.structure.input_matrix(xs)  # (T, n, m)
        power = power + torch.einsum("bi,bij,bj->b", g, G, u)
    scale = power.abs().max()
    assert scale > 0
    assert (dH_fd - power).abs().max() <= 1e-3 * scale


@pytest.mark.parametrize("name", ALL_CASES)
def test_learnable_entries_read_the_learnable_values(cases, name):
    case = cases[name]
    structure = case.make_structure()
    start = {k: float(v.detach()) for k, v in case.entries(structure).items()}
    assert set(start) == set(case.true_entries)
    assert start == pytest.approx(STARTS[name], rel=1e-9)
    for k, v in case.true_entries.items():  # the start is not the truth
        assert abs(start[k] - v) > 0.1 * abs(v)
    # every entry depends on the learnable parameters, and no two entries on the same combination
    params = [p for p in structure.parameters() if p.requires_grad]
    assert params
    rows = []
    for value in case.entries(structure).values():
        grads = torch.autograd.grad(value, params, allow_unused=True, retain_graph=True)
        rows.append(torch.cat([torch.zeros(p.numel(), dtype=D64) if gr is None else gr.reshape(-1) for p, gr in zip(params, grads)]))
    assert torch.linalg.matrix_rank(torch.stack(rows)) == len(rows)
    # moving the parameters moves the entries
    with torch.no_grad():
        for p in params:
            p.add_(0.3)
    moved = {k: float(v.detach()) for k, v in case.entries(structure).items()}
    assert all(abs(moved[k] - start[k]) > 1e-6 for k in start)
    # the documented true values are those of the true system's matrices
    if name == "rigid_body":
        r = case.true_entries["r"]
        assert torch.allclose(case.system.structure.dissipation(_sample_states(case)), r * torch.eye(3, dtype=D64))
    else:
        truth = {k: float(v.detach()) for k, v in case.entries(case.system.structure).items()}
        assert truth == pytest.approx(case.true_entries, rel=1e-12)


@pytest.mark.parametrize("name", ALL_CASES)
def test_noise_seeds(cases, name):
    case = cases[name]
    a, b, c = case.training_data(0), case.training_data(0), case.training_data(1)
    clean = case.clean_training()
    assert len(a) == len(clean) == len(case.training)
    for ta, tb, tc, tr, spec in zip(a, b, c, clean, case.training):
        assert torch.equal(ta.x, tb.x)  # reproducible
        assert not torch.allclose(ta.x, tc.x)  # another seed, other noise
        assert torch.equal(ta.x_true, tr.x_true) and torch.equal(ta.t, spec.times())
        assert (ta.u is None) == (case.m == 0)
    X = torch.cat([tr.x_true for tr in clean])
    noise = torch.cat([tr.x - tr.x_true for tr in a])
    ratio = noise.std(0) / (case.noise_rel * X.std(0))
    assert torch.all((ratio > 0.75) & (ratio < 1.33)), ratio
    assert noise.mean(0).abs().max() < 0.25 * noise.std(0).min()


@pytest.mark.parametrize("name", ALL_CASES)
def test_inside_and_outside_tests(cases, name):
    case = cases[name]
    inside, outside = case.tests("inside"), case.tests("outside")
    assert len(inside) >= 1 and len(outside) >= 1
    t_test = case.test_times()
    assert float(t_test[-1]) == pytest.approx(case.test_t_end) and float(t_test[1] - t_test[0]) == pytest.approx(case.test_dt)
    # an inside test continues a training trajectory from one of its states under its shifted input
    for (k, t0), test in zip(case.inside_starts, inside):
        tr = case.clean_training()[k]
        i = int((tr.t - t0).abs().argmin())
        assert torch.equal(test.x0, tr.x_true[i])
        ahead = tr.t[i : i + 6] - tr.t[i]
        cont = case.system.simulate(test.x0, ahead, test.u)
        assert torch.allclose(cont, tr.x_true[i : i + 6], rtol=1e-6, atol=1e-7)
    # an outside test starts at a higher energy than any training state, or is driven harder
    X = torch.cat([tr.x_true for tr in case.clean_training()])
    H_out = case.system.hamiltonian(torch.stack([test.x0 for test in outside]))
    higher_energy = bool(H_out.max() > case.system.hamiltonian(X).max())
    harder_input = False
    if case.test_u is not None:
        u_test = torch.stack([case.test_u(tk) for tk in t_test]).abs().max()
        u_train = max(torch.stack([s.u(tk) for tk in s.times()]).abs().max() for s in case.training)
        harder_input = bool(u_test > 1.2 * u_train)
    assert higher_energy or harder_input
    with pytest.raises(ValueError, match="inside"):
        case.tests("middle")


def test_identifiability_variants():
    variants = identifiability_variants()
    assert set(variants) == {"rigid_body_aniso", "dc_motor_Kb"}
    aniso = variants["rigid_body_aniso"]
    assert set(aniso.entries(aniso.make_structure())) == set(aniso.true_entries) == {"r1", "r2", "r3"}
    motor = variants["dc_motor_Kb"]
    read = {k: float(v.detach()) for k, v in motor.entries(motor.make_structure()).items()}
    assert read == pytest.approx({"K": 1.0, "b": 0.5})
    truth = {k: float(v.detach()) for k, v in motor.entries(motor.system.structure).items()}
    assert truth == pytest.approx(motor.true_entries)
