r"""A generalisation suite of port-Hamiltonian systems from the literature.

Each :class:`Case` is a known system (closed-form H and gradient, true J, R, G), the structure a user
would fit (which J/R entries are unknown, with a plausible start that is not the truth), a
training-data generator (one or several trajectories, inputs, a noise level relative to the state
spread, a sampling rate), test initial states inside and outside the region the training data cover,
a test horizon and input, and the true values of the learnable entries. The systems vary the kind of
Hamiltonian, the structure, the damping, the noise and the sampling density:

=================  ===  ===  ================  ==================  ==========  ========  =====================
case               n    m    H                 J / R               damping     noise     samples per period
=================  ===  ===  ================  ==================  ==========  ========  =====================
pendulum           2    0    cos (non-poly)    const / const       zeta 0.02   3 %       ~20
duffing            2    1    quartic           const / const       zeta 0.15   10 %      ~25
rlc                2    1    quadratic         const / const       zeta 0.5    1 %       ~40
dc_motor           2    1    quadratic         gyrator (learnt K)  strong      2 %       ~50 (electrical tau)
rigid_body         3    3    quadratic         J(x) = skew(x)      light       3 %       ~25-50
loudspeaker        3    1    quadratic+quartic const / R(x)        c0 + c1 p^2 2 %       ~30
lc_tanks           4    2    quadratic         const / const       zeta 0.02   5 %       ~10-15
toda_chain         6    1    exp (non-poly)    const / const       light       2 %       ~17-30
=================  ===  ===  ================  ==================  ==========  ========  =====================

Three held-out cases (:data:`HELDOUT_CASES`: a Morse-spring chain, n = 4; a double pendulum with a
non-separable H, n = 4; an LC ladder with a hardening capacitor, n = 5; :mod:`.heldout`) were added after
the defaults were chosen, to check that they carry over.

The cases live in :mod:`.mechanical`, :mod:`.electrical` and :mod:`.chains` (each builder's docstring
gives the equations, parameters and references); the state-dependent structure modules in
:mod:`.modules`. :data:`SUITE` maps every name of :data:`SUITE_CASES` to its builder;
:func:`identifiability_variants` builds two variants whose learnable entries the data do not identify.

Example:
    >>> case = get_suite_case("pendulum")
    >>> trajs = case.training_data(seed=0)           # list of phs_torch.systems.Trajectory
    >>> structure = case.make_structure()            # the learnable structure, not-true start
    >>> case.entries(structure)                      # {'b': tensor(1.)}
"""

from __future__ import annotations

from collections.abc import Callable

from ...structure import DiagonalDissipation, PHSStructure, SkewSymmetricMatrix
from .base import (
    Case,
    TestSpec,
    TrainingSpec,
    diagonal_entries,
    multisine,
    shifted,
    vector_input,
)
from .chains import toda_chain
from .electrical import dc_motor, lc_tanks, loudspeaker, rlc
from .heldout import HELDOUT, double_pendulum, lc_ladder, morse_chain
from .mechanical import duffing, pendulum, rigid_body
from .modules import ScalarDissipation, SkewOfState, StateDamping

__all__ = [
    "HELDOUT",
    "HELDOUT_CASES",
    "SUITE",
    "SUITE_CASES",
    "Case",
    "ScalarDissipation",
    "SkewOfState",
    "StateDamping",
    "TestSpec",
    "TrainingSpec",
    "dc_motor",
    "diagonal_entries",
    "double_pendulum",
    "duffing",
    "get_suite_case",
    "identifiability_variants",
    "lc_ladder",
    "lc_tanks",
    "loudspeaker",
    "morse_chain",
    "multisine",
    "pendulum",
    "rigid_body",
    "rlc",
    "shifted",
    "toda_chain",
    "vector_input",
]

#: name -> builder of a fresh :class:`Case`
SUITE: dict[str, Callable[[], Case]] = {
    f.__name__: f for f in (pendulum, duffing, rlc, dc_motor, rigid_body, loudspeaker, lc_tanks, toda_chain)
}

#: the names of the suite's cases, in table order
SUITE_CASES: tuple[str, ...] = tuple(SUITE)

#: the held-out cases (:mod:`.heldout`), measured only after the defaults were chosen on the suite
HELDOUT_CASES: tuple[str, ...] = tuple(HELDOUT)


def get_suite_case(name: str) -> Case:
    """A fresh :class:`Case` by name (one of :data:`SUITE_CASES` or :data:`HELDOUT_CASES`)."""
    builders = {**SUITE, **HELDOUT}
    if name not in builders:
        raise ValueError(f"unknown suite case {name!r}; choose from {SUITE_CASES + HELDOUT_CASES}")
    return builders[name]()


def identifiability_variants() -> dict[str, Case]:
    r"""Variants whose learnable entries the data do *not* identify (to test identifiability warnings):

    * ``rigid_body_aniso``: the rigid body with an anisotropic :math:`R = \mathrm{diag}(r_1, r_2, r_3)`
      (the Casimir :math:`|p|^2` makes :math:`(H + \kappa |p|^2, r_i / (1 + 2 \kappa I_i))` give the same
      vector field for every kappa);
    * ``dc_motor_Kb``: the DC motor with both K and b unknown (a linear system with unknown quadratic H
      identifies only n(n-1)/2 = 1 combination of the entries of J - R).
    """
    motor = dc_motor()
    Ra = 1.0

    def make_motor() -> PHSStructure:
        return PHSStructure(2, J=SkewSymmetricMatrix(2, [-1.0], learnable=True),
                            R=DiagonalDissipation(2, [Ra, 0.5], [False, True]), G=[[1.0], [0.0]])

    motor.make_structure = make_motor
    motor.entries = lambda s: {"K": s.skew()[1, 0], "b": s.dissipation()[1, 1]}
    motor.true_entries = {"K": 0.3, "b": 0.02}
    motor.name = "dc_motor_Kb"
    return {"rigid_body_aniso": rigid_body(isotropic=False), "dc_motor_Kb": motor}
