r"""Held-out systems: cases added after every default of the library was chosen on the eight of the suite,
to check that the defaults carry over to systems they were not measured on (the kinds of H, structure and
dimension differ from the suite's).

References:

* P. M. Morse, "Diatomic molecules according to the wave mechanics. II. Vibrational levels", Phys. Rev.
  34:57-64, 1929 (the Morse potential).
* H. Goldstein, C. Poole and J. Safko, "Classical Mechanics", 3rd ed., Addison-Wesley, 2002, Ch. 1 and 8
  (the double pendulum and its canonical Hamiltonian).
* A. J. van der Schaft and D. Jeltsema, "Port-Hamiltonian Systems Theory: An Introductory Overview",
  Foundations and Trends in Systems and Control 1(2-3), 2014, Ch. 2 (mechanical chains and LC circuits as PHS).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from ...structure import DiagonalDissipation, PHSStructure, SkewSymmetricMatrix
from ..known import KnownPHS
from .base import D64, Case, TrainingSpec, as_f64, diagonal_entries, multisine

__all__ = ["HELDOUT", "double_pendulum", "lc_ladder", "morse_chain"]


def _canonical_j(k: int) -> Tensor:
    """[[0, I_k], [-I_k, 0]] for states (q, p)."""
    eye, zero = torch.eye(k, dtype=D64), torch.zeros(k, k, dtype=D64)
    return torch.cat([torch.cat([zero, eye], 1), torch.cat([-eye, zero], 1)])


def _damped_two_body(damping: list[float]) -> tuple[PHSStructure, Callable[[], PHSStructure]]:
    """The true structure of a canonical 4-state mechanical system with momentum damping ``damping`` and a
    force on the first momentum, and the builder of its learnable twin (both dampings unknown, start 1)."""
    J = _canonical_j(2)
    G = torch.zeros(4, 1, dtype=D64)
    G[2, 0] = 1.0

    def make() -> PHSStructure:
        return PHSStructure(4, J=SkewSymmetricMatrix(4, J), R=DiagonalDissipation(4, [0, 0, 1.0, 1.0], [False, False, True, True]), G=G)

    return PHSStructure(4, J=J, R=torch.diag(as_f64([0, 0] + damping)), G=G), make


def morse_chain() -> Case:
    r"""Two masses on Morse springs, wall - s1 - m1 - s2 - m2, a damper on each mass and a force on the first
    (n = 4, m = 1): x = (q1, q2, p1, p2), :math:`H = p_1^2/2 + p_2^2/(2 \cdot 0.5) + V(q_1) + V(q_2 - q_1)`,
    :math:`V(d) = D (1 - e^{-a d})^2` (D = 1, a = 1: soft in extension, stiff in compression, non-polynomial
    and asymmetric); J canonical, R = diag(0, 0, c1, c2) = diag(.., 0.08, 0.12), G = e3. Learnt: c1, c2
    (start 1). Two lightly forced trajectories, ~17-30 samples per period, 3 % noise. Outside: about 2x the
    training amplitudes (energies 1.8-2.9x the training range, below the dissociation level D). Reference:
    Morse 1929; van der Schaft & Jeltsema 2014, Ch. 2."""
    D, a, m2 = 1.0, 1.0, 0.5
    c = [0.08, 0.12]

    def V(d):
        return D * (1 - torch.exp(-a * d)) ** 2

    def dV(d):
        e = torch.exp(-a * d)
        return 2 * D * a * (1 - e) * e

    def H(x):
        q1, q2 = x[..., 0], x[..., 1]
        return 0.5 * x[..., 2] ** 2 + 0.5 * x[..., 3] ** 2 / m2 + V(q1) + V(q2 - q1)

    def dH(x):
        q1, q2 = x[..., 0], x[..., 1]
        s1, s2 = dV(q1), dV(q2 - q1)
        return torch.stack([s1 - s2, s2, x[..., 2], x[..., 3] / m2], -1)

    true, make = _damped_two_body(c)
    system = KnownPHS(H, true, dH)

    u = multisine([0.1, 0.06], [0.9, 2.1])
    return Case(
        "morse_chain", "2-mass chain with Morse springs, n=4, force on mass 1; learn c1, c2", "Morse 1929; van der Schaft & Jeltsema 2014 ch.2",
        system, make, lambda s: diagonal_entries(s, ["c1", "c2"], [2, 3]), dict(zip(["c1", "c2"], c)),
        [TrainingSpec((0.3, 0.5, 0.0, 0.0), 30.0, 0.15, u), TrainingSpec((-0.2, 0.1, 0.2, -0.2), 30.0, 0.15, u)],
        0.03, [(0, 3.0), (1, 5.0)], as_f64([[0.6, 1.0, 0.0, 0.0], [-0.45, -0.2, 0.3, -0.3]]), 15.0, 0.05,
        samples_per_period="17-30",
    )


def double_pendulum() -> Case:
    r"""A damped double pendulum with a torque on the first joint (n = 4, m = 1): x = (theta1, theta2, p1, p2)
    (canonical momenta), unit masses and lengths, g = 1,

    .. math::
        H = \frac{p_1^2 + 2 p_2^2 - 2 p_1 p_2 \cos\Delta}{2 (1 + \sin^2\Delta)} - 2\cos\theta_1 - \cos\theta_2,
        \quad \Delta = \theta_1 - \theta_2

    (a state-dependent mass matrix: H is not separable, non-polynomial); J canonical, R = diag(0, 0, b1, b2)
    = diag(.., 0.05, 0.03), G = e3. Learnt: b1, b2 (start 1). Two trajectories at moderate swings (no chaos
    over the horizon), ~25 samples per period, 2 % noise. Outside: swings 1.5x the training ones. Reference:
    Goldstein et al. 2002, Ch. 1; PHS form as in van der Schaft & Jeltsema 2014, Ch. 2."""
    b = [0.05, 0.03]

    def H(x):
        t1, t2, p1, p2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        d = t1 - t2
        return (p1**2 + 2 * p2**2 - 2 * p1 * p2 * torch.cos(d)) / (2 * (1 + torch.sin(d) ** 2)) - 2 * torch.cos(t1) - torch.cos(t2)

    def dH(x):
        t1, t2, p1, p2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        d = t1 - t2
        s, c = torch.sin(d), torch.cos(d)
        den = 2 * (1 + s**2)
        num = p1**2 + 2 * p2**2 - 2 * p1 * p2 * c
        dT_dd = 2 * p1 * p2 * s / den - num * 4 * s * c / den**2
        return torch.stack([dT_dd + 2 * torch.sin(t1), -dT_dd + torch.sin(t2), (2 * p1 - 2 * p2 * c) / den, (4 * p2 - 2 * p1 * c) / den], -1)

    true, make = _damped_two_body(b)
    system = KnownPHS(H, true, dH)

    u = multisine([0.1, 0.06], [0.6, 1.7])
    return Case(
        "double_pendulum", "damped double pendulum, n=4, torque on joint 1, non-separable H; learn b1, b2",
        "Goldstein et al. 2002 ch.1; van der Schaft & Jeltsema 2014 ch.2",
        system, make, lambda s: diagonal_entries(s, ["b1", "b2"], [2, 3]), dict(zip(["b1", "b2"], b)),
        [TrainingSpec((0.5, -0.3, 0.0, 0.0), 40.0, 0.2, u), TrainingSpec((-0.2, 0.6, 0.3, 0.0), 40.0, 0.2, u)],
        0.02, [(0, 4.0), (1, 8.0)], as_f64([[0.75, -0.45, 0.0, 0.0], [-0.3, 0.9, 0.45, 0.0]]), 15.0, 0.05,
        samples_per_period="25",
    )


def lc_ladder() -> Case:
    r"""A voltage-driven LC ladder with a nonlinear (hardening) capacitor, source and load resistors (n = 5,
    m = 1): x = (phi1, q1, phi2, q2, phi3) (inductor fluxes, capacitor charges),
    :math:`H = \sum_k \phi_k^2 / 2 + q_1^2/2 + q_1^4/4 + q_2^2/2` (L = C = 1, a varactor-like quartic in
    q1); J from the circuit's Kirchhoff laws (d phi1 = -v1, d q1 = i1 - i2, d phi2 = v1 - v2,
    d q2 = i2 - i3, d phi3 = v2), R = diag(Rs, 0, 0, 0, Rl) = diag(0.2, .., 0.6), G = e1 (the source
    voltage). Learnt: Rs, Rl (start 1). One trajectory, ~20 samples per period of the fastest mode,
    2 % noise. Outside: 2x the source voltage. Reference: van der Schaft & Jeltsema 2014, Ch. 2."""
    Rs, Rl = 0.2, 0.6

    def H(x):
        return 0.5 * (x[..., 0] ** 2 + x[..., 2] ** 2 + x[..., 4] ** 2 + x[..., 1] ** 2 + x[..., 3] ** 2) + 0.25 * x[..., 1] ** 4

    def dH(x):
        return torch.stack([x[..., 0], x[..., 1] + x[..., 1] ** 3, x[..., 2], x[..., 3], x[..., 4]], -1)

    J = torch.zeros(5, 5, dtype=D64)
    for i, j in ((1, 0), (2, 1), (3, 2), (4, 3)):  # dx_i gets +dH_j, dx_j gets -dH_i
        J[i, j], J[j, i] = 1.0, -1.0
    G = torch.zeros(5, 1, dtype=D64)
    G[0, 0] = 1.0
    system = KnownPHS(H, PHSStructure(5, J=J, R=torch.diag(as_f64([Rs, 0, 0, 0, Rl])), G=G), dH)

    def make():
        return PHSStructure(5, J=SkewSymmetricMatrix(5, J), R=DiagonalDissipation(5, [1.0, 0, 0, 0, 1.0], [True, False, False, False, True]), G=G)

    u = multisine([0.6, 0.4, 0.3], [0.5, 1.1, 1.7])
    u_out = multisine([1.2, 0.8, 0.6], [0.5, 1.1, 1.7], [0.3, 1.0, 2.0])
    return Case(
        "lc_ladder", "LC ladder with a hardening capacitor, n=5, voltage source; learn Rs, Rl", "van der Schaft & Jeltsema 2014 ch.2",
        system, make, lambda s: diagonal_entries(s, ["Rs", "Rl"], [0, 4]), {"Rs": Rs, "Rl": Rl},
        [TrainingSpec((0.0, 0.0, 0.0, 0.0, 0.0), 60.0, 0.2, u)],
        0.02, [(0, 20.0), (0, 40.0)], as_f64([[0.0, 0.0, 0.0, 0.0, 0.0]]), 20.0, 0.05, test_u=u_out,
        samples_per_period="20",
    )


#: name -> builder of the held-out cases (not in :data:`~phs_torch.systems.suite.SUITE`: no default was chosen on them)
HELDOUT = {f.__name__: f for f in (morse_chain, double_pendulum, lc_ladder)}
