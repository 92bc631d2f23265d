"""Warm starts of L-BFGS from another run's curvature pairs (phs_torch.training.optimizers)."""

from __future__ import annotations

import warnings

import pytest
import torch

from phs_torch import DiagonalDissipation, ExactPHSModel, PHSStructure, fit_exact, prepare_data
from phs_torch.systems import magnet_training_data
from phs_torch.training import LBFGSMemory, lbfgs, lbfgs_memory, warm_start_lbfgs

torch.set_num_threads(1)
DT = torch.float64


def quadratic(n: int = 5):
    """f(x) = x^T A x / 2 - b^T x with A SPD, its minimiser A^-1 b and its eigenvectors (A-conjugate directions)."""
    gen = torch.Generator().manual_seed(0)
    Q, _ = torch.linalg.qr(torch.randn(n, n, generator=gen, dtype=DT))
    eigenvalues = torch.logspace(-1, 2, n, dtype=DT)
    A = Q @ torch.diag(eigenvalues) @ Q.T
    b = torch.randn(n, generator=gen, dtype=DT)
    return A, b, torch.linalg.solve(A, b), Q


def minimise(A, b, memory=None, max_iter=100):
    x = torch.zeros(A.shape[0], dtype=DT, requires_grad=True)
    opt = lbfgs([x], max_iter=max_iter, tolerance=0.0)
    if memory is not None:
        warm_start_lbfgs(opt, memory)
    evaluations = []

    def closure():
        opt.zero_grad()
        f = 0.5 * x @ A @ x - b @ x
        f.backward()
        evaluations.append(float(f.detach()))
        return f

    opt.step(closure)
    return x.detach(), len(evaluations), opt


def test_exact_conjugate_pairs_make_the_first_step_newtons():
    """Pairs s_i along A's eigenvectors with y_i = A s_i: the BFGS inverse Hessian of the two-loop recursion is
    A^-1 (the pairs are A-conjugate, Nocedal & Wright 2006, Thm. 6.4's hereditary property), so the unit step lands
    on the minimiser: one step, where the cold start needs several."""
    A, b, x_star, Q = quadratic()
    steps = tuple(0.3 * Q[:, i] for i in range(Q.shape[1]))
    memory = LBFGSMemory(steps, tuple(A @ s for s in steps), float(steps[-1] @ A @ steps[-1] / (A @ steps[-1]).square().sum()))
    x, evaluations, _ = minimise(A, b, memory)
    torch.testing.assert_close(x, x_star, rtol=0, atol=1e-10)
    assert evaluations == 2  # (the start and the accepted unit step, whose gradient is zero)
    x_cold, cold, _ = minimise(A, b)
    torch.testing.assert_close(x_cold, x_star, rtol=0, atol=1e-6)
    assert cold > 2


def test_the_memory_of_a_run_is_its_optimizers_pairs_and_restarts_it():
    A, b, x_star, _ = quadratic()
    _, _, opt = minimise(A, b, max_iter=3)
    memory = lbfgs_memory(opt)
    state = opt.state[opt.param_groups[0]["params"][0]]
    assert len(memory) == len(state["old_stps"]) > 0
    for s, y, s0, y0 in zip(memory.steps, memory.gradient_changes, state["old_stps"], state["old_dirs"]):
        assert torch.equal(s, s0) and torch.equal(y, y0)
        assert float(s @ A @ s) == pytest.approx(float(s @ y), rel=1e-12)  # (secant pairs of the quadratic)
    x, evaluations, _ = minimise(A, b, memory)  # (a fresh run from the pairs of the first, from the same start)
    torch.testing.assert_close(x, x_star, rtol=0, atol=1e-6)
    fresh = lbfgs([torch.zeros(5, dtype=DT, requires_grad=True)], max_iter=3, tolerance=0.0)
    assert lbfgs_memory(fresh) is None


def test_bad_warm_starts_are_refused():
    A, b, _, _ = quadratic()
    _, _, opt = minimise(A, b, max_iter=3)
    memory = lbfgs_memory(opt)
    other = lbfgs([torch.zeros(4, dtype=DT, requires_grad=True)], max_iter=3, tolerance=0.0)
    with pytest.raises(ValueError, match="`memory`: its pairs must have the optimizer's 4 parameters"):
        warm_start_lbfgs(other, memory)
    with pytest.raises(ValueError, match="has taken steps already"):
        warm_start_lbfgs(opt, memory)
    with pytest.raises(TypeError, match="must be a torch.optim.LBFGS"):
        warm_start_lbfgs(torch.optim.Adam([torch.zeros(5, requires_grad=True)]), memory)


def magnet_model() -> ExactPHSModel:
    d = magnet_training_data(seed=3, num_points=81, t_end=8.0)
    structure = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, 0.5], [False, True]),
                             G=[[0.0], [1.0]])
    return ExactPHSModel.from_data(prepare_data(d.t, d.x, u=d.u), structure)


def test_fit_exact_from_the_pairs_of_a_first_fit():
    """A fit from the pairs of a first fit of the same model (continued from its end) needs fewer evaluations than
    a cold restart from the same point and reaches the same optimum; pairs that predict no decrease (a tiny inverse
    Hessian) fall back to the cold fit, bit for bit."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = magnet_model()
        first = fit_exact(model, max_iter=6, start="given")
        start = {k: v.clone() for k, v in model.state_dict().items()}
        warm = fit_exact(model, start="given", memory=first.memory)
        warm_r = float(model.structure.dissipation()[1, 1])
        model.load_state_dict(start)
        cold = fit_exact(model, start="given")
        cold_params = [p.detach().clone() for p in model.parameters()]
        # (the same likelihood and damping; the signal variance and lengthscale lie in a flat valley)
        assert warm.loss == pytest.approx(cold.loss, abs=1e-7) and warm.evaluations < cold.evaluations
        assert warm_r == pytest.approx(float(model.structure.dissipation()[1, 1]), rel=1e-3)
        flat = LBFGSMemory(first.memory.steps, tuple(1e12 * y for y in first.memory.gradient_changes), 1e-12)
        model.load_state_dict(start)
        fallback = fit_exact(model, start="given", memory=flat)
        assert fallback.evaluations == cold.evaluations + 1 and fallback.losses[1:] == cold.losses
        for p, c in zip(model.parameters(), cold_params):
            assert torch.equal(p.detach(), c)
    with pytest.raises(ValueError, match="`memory` must be an LBFGSMemory"):
        fit_exact(model, optimizer="adam", memory=first.memory)
