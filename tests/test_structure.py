"""PHS structure: J skew and R PSD by construction, fixed/learnable entries, G, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from phs_torch.structure import (
    DiagonalDissipation,
    FactorDissipation,
    InputMatrix,
    PHSStructure,
    SkewSymmetricMatrix,
)

DT = torch.float64


def test_skew_matrix_from_upper_triangle_and_learnable_entries():
    J = SkewSymmetricMatrix(3, [1.0, 2.0, 3.0], learnable=[True, False, True])
    expected = torch.tensor([[0.0, 1, 2], [-1, 0, 3], [-2, -3, 0]], dtype=DT)
    torch.testing.assert_close(J().detach(), expected)
    assert sum(p.numel() for p in J.parameters()) == 2
    (J() * torch.arange(9, dtype=DT).reshape(3, 3)).sum().backward()
    # d/dJ01 of sum(W * J) = W01 - W10 = 1 - 3; d/dJ12 = W12 - W21 = 5 - 7
    torch.testing.assert_close(J.entries.raw_learned.grad, torch.tensor([-2.0, -2.0], dtype=DT))


def test_skew_matrix_from_full_matrix():
    M = torch.tensor([[0.0, 0.5], [-0.5, 0.0]], dtype=DT)
    torch.testing.assert_close(SkewSymmetricMatrix(2, M)(), M)


def test_diagonal_dissipation_stays_psd_under_any_raw_value():
    R = DiagonalDissipation(2, [0.0, 0.1], learnable=[False, True])
    torch.testing.assert_close(R().detach(), torch.diag(torch.tensor([0.0, 0.1], dtype=DT)))
    with torch.no_grad():
        R.entries.raw_learned.fill_(-50.0)
    assert torch.linalg.eigvalsh(R()).min() >= 0
    R.entries.learned = 0.25
    torch.testing.assert_close(R()[1, 1].detach(), torch.tensor(0.25, dtype=DT))


def test_factor_dissipation_is_psd_and_reproduces_its_initial_value():
    M = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=DT)
    R = FactorDissipation(2, M)
    torch.testing.assert_close(R().detach(), M, atol=1e-9, rtol=0)
    with torch.no_grad():
        R.factor_entries.normal_()
    assert torch.linalg.eigvalsh(R()).min() > -1e-12


def test_structure_interconnection_and_input_term():
    G = torch.tensor([[0.0], [1.0]], dtype=DT)
    s = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=DiagonalDissipation(2, [0.0, 0.1], [False, True]), G=G)
    assert s.is_constant and s.m == 1
    torch.testing.assert_close(s.interconnection().detach(), torch.tensor([[0.0, 1.0], [-1.0, -0.1]], dtype=DT))
    x = torch.randn(5, 2, dtype=DT)
    u = torch.randn(5, 1, dtype=DT)
    torch.testing.assert_close(s.input_term(x, u), u * torch.tensor([0.0, 1.0], dtype=DT))
    torch.testing.assert_close(s.input_term(x, None), torch.zeros_like(x))


def test_callable_input_matrix_shapes():
    G = InputMatrix(lambda x: torch.stack([torch.zeros_like(x[..., 0]), torch.cos(x[..., 0])], -1), n=2)
    assert G.m == 1
    x = torch.randn(4, 3, 2, dtype=DT)
    assert G(x).shape == (4, 3, 2, 1)
    G2 = InputMatrix(lambda x: torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2), n=2)
    assert G2.m == 2


class ScaledSkew(nn.Module):
    def forward(self, x):
        a = x[..., 0]
        z = torch.zeros_like(a)
        return torch.stack([torch.stack([z, a], -1), torch.stack([-a, z], -1)], -2)


def test_state_dependent_structure_is_checked_on_probe_states():
    s = PHSStructure(2, J=ScaledSkew(), R=None)
    assert not s.is_constant
    x = torch.randn(7, 2, dtype=DT)
    assert s.interconnection(x).shape == (7, 2, 2)
    with pytest.raises(ValueError, match="needs the states"):
        s.interconnection()


class NotSkew(nn.Module):
    def forward(self, x):
        return torch.ones(*x.shape[:-1], 2, 2, dtype=x.dtype)


class NegativeR(nn.Module):
    def forward(self, x):
        return -torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(J=[[0.0, 1.0], [1.0, 0.0]]), "skew-symmetric"),
        (dict(R=[[1.0, 0.0], [0.0, -0.5]]), "positive semi-definite"),
        (dict(R=[[1.0, 2.0], [0.0, 1.0]]), "symmetric"),
        (dict(J=torch.zeros(3, 3)), r"shape \(2, 2\)"),
        (dict(J=NotSkew()), "skew-symmetric"),
        (dict(R=NegativeR()), "positive semi-definite"),
        (dict(G=torch.zeros(3, 1)), r"`G` must have shape \(n, m\)"),
        (dict(G=lambda x: torch.zeros(*x.shape[:-1], 3, 1)), r"`G\(x\)` must map"),
        (dict(J=[[0.0, float("nan")], [float("nan"), 0.0]]), "NaN"),
    ],
)
def test_bad_structure_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PHSStructure(2, **kwargs)


def test_bad_entries_are_refused():
    with pytest.raises(ValueError, match=">= 0"):
        DiagonalDissipation(2, [0.0, -0.1])
    with pytest.raises(ValueError, match="upper-triangle"):
        SkewSymmetricMatrix(3, [1.0, 2.0])
    with pytest.raises(ValueError, match="learnable"):
        DiagonalDissipation(2, [0.0, 0.1], learnable=[True, False, True])
    with pytest.raises(ValueError, match="n"):
        PHSStructure(0)
    with pytest.raises(ValueError, match="`n` must be a positive int"):  # e.g. the diagonal given where n goes
        DiagonalDissipation(torch.tensor([0.0, 0.1]))
    with pytest.raises(ValueError, match="`n` must be a positive int"):
        SkewSymmetricMatrix(2.0)
    assert SkewSymmetricMatrix(np.int64(2), [1.0]).n == 2  # integer scalars are fine
    s = PHSStructure(2, G=[[0.0], [1.0]])
    with pytest.raises(ValueError, match="input `u`"):
        s.input_term(torch.zeros(3, 2, dtype=DT), torch.zeros(3, 2, dtype=DT))
    with pytest.raises(ValueError, match="no input matrix G"):  # refused, not silently ignored
        PHSStructure(2).input_term(torch.zeros(3, 2, dtype=DT), torch.ones(3, 1, dtype=DT))


def test_structure_moves_with_to():
    s = PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0]), R=DiagonalDissipation(2, [0.0, 0.1], [False, True]),
                     G=[[0.0], [1.0]])
    s32 = s.to(torch.float32)
    assert s32.interconnection().dtype == torch.float32
    assert s32.G.value.dtype == torch.float32


def test_a_constant_input_term_equals_g_of_x_times_u_for_every_broadcast():
    """G u for a constant G (formed once, u G^T) against G(x) @ u, for u per state, one u for all states, and a
    learnable G (its gradient reaches the entries)."""
    G = InputMatrix([[0.0, 1.0], [1.0, 0.0], [0.5, -2.0]], 3, learnable=True)
    s = PHSStructure(3, J=SkewSymmetricMatrix(3, [1.0, 0.0, 0.5]), G=G)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, 3, generator=gen, dtype=DT)
    for u in (torch.randn(4, 2, generator=gen, dtype=DT), torch.randn(2, generator=gen, dtype=DT)):
        expected = (G(x) @ u.expand(4, 2).unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(s.input_term(x, u), expected, rtol=1e-15, atol=1e-15)
        assert s.input_term(x, u).shape == x.shape
    s.input_term(x, torch.ones(4, 2, dtype=DT)).sum().backward()
    assert G.entries.raw_learned.grad is not None and bool(G.entries.raw_learned.grad.abs().sum() > 0)
