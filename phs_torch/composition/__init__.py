r"""Power-preserving interconnection of port-Hamiltonian systems: learn the parts, predict the whole.

Parts (:mod:`~phs_torch.composition.parts`: learned models, known systems, grey-box models whose GP learns the
residual of a known energy) are joined by power-preserving connections (:mod:`~phs_torch.composition.connections`:
feedback/gyrator interconnections and shared-input junctions) into a :class:`Composite`
(:mod:`~phs_torch.composition.composite`), whose joint posterior samples are again port-Hamiltonian systems
(:class:`~phs_torch.sampling.SampledPHS`) that :func:`~phs_torch.bands.sample_rollout` integrates in one
batched solve.
"""

from .composite import Composite, CompositeSamples, energy_balance
from .connections import Connection, Feedback, Junction, feedback, junction
from .parts import KnownPart, KnownSamples, LearnedPart, Part

__all__ = [
    "Composite",
    "CompositeSamples",
    "Connection",
    "Feedback",
    "Junction",
    "KnownPart",
    "KnownSamples",
    "LearnedPart",
    "Part",
    "energy_balance",
    "feedback",
    "junction",
]
