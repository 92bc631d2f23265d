r"""The parts of a composite port-Hamiltonian system: learned GP-PHS models and known systems, with named ports.

A part has a state :math:`x_i \in \mathbb{R}^{n_i}`, a Hamiltonian :math:`H_i`, a structure :math:`(J_i, R_i, G_i)`
and input ports: named groups of the columns of :math:`G_i` (in order), each with the conjugate output
:math:`y_{i,p} = G_{i,p}^\top \nabla H_i`. A part gives S draws of itself as a
:class:`~phs_torch.sampling.SampledPHS` in the data's (its own) units: a learned part its posterior sample paths
(:func:`~phs_torch.sampling.sample_hamiltonians`, with one J/R draw per path from their Laplace approximation where
the structure is constant and learned), a known part the same system S times.

A grey-box part is a learned part whose model has the known energy as its GP prior mean (``identify(...,
hamiltonian_mean=H_known)``): the GP learns the residual energy, and every sample carries the known part.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from ..bands import band_structure_posterior
from ..models import ExactPHSModel, VariationalPHSModel
from ..sampling import DEFAULT_NUM_FEATURES, GradientMethod, SampledPHS, sample_hamiltonians
from ..structure import PHSStructure
from ..systems import KnownPHS
from ..training import Identification
from ..validation import DEFAULT_DTYPE, check_int

__all__ = ["KnownPart", "KnownSamples", "LearnedPart", "Part", "as_ports"]


def as_ports(ports: Any, m: int, part: str) -> dict[str, int]:
    """Port names -> widths from ``ports``: None (one port ``u<k>`` per input), a sequence of names (one input
    each) or a mapping name -> width; the widths must add up to the part's ``m`` inputs."""
    if ports is None:
        ports = [f"u{k}" for k in range(m)]
    if isinstance(ports, str):
        raise TypeError(f"part {part!r}: `ports` must be a list of names or a mapping name -> width; got the string {ports!r}")
    items = list(ports.items()) if isinstance(ports, Mapping) else [(p, 1) for p in ports]
    out: dict[str, int] = {}
    for name, width in items:
        if not isinstance(name, str) or not name or "." in name:
            raise ValueError(f"part {part!r}: port names must be non-empty strings without '.'; got {name!r}")
        if name in out:
            raise ValueError(f"part {part!r}: port {name!r} is named twice")
        out[name] = check_int(width, f"width of port {part}.{name}")
    total = sum(out.values())
    if total != m:
        raise ValueError(f"part {part!r}: its ports {out} have {total} input(s) in all, but its input matrix G has "
                         f"m = {m} column(s)")
    return out


def _check_name(name: Any) -> str:
    if not isinstance(name, str) or not name or "." in name:
        raise ValueError(f"a part's `name` must be a non-empty string without '.'; got {name!r}")
    return name


class Part:
    """A part of a composite: ``name``, state dimension ``n``, ``ports`` (name -> width, in the order of G's
    columns) and ``samples(S, seed)``, S draws of it as a :class:`~phs_torch.sampling.SampledPHS`."""

    name: str
    ports: dict[str, int]

    @property
    def n(self) -> int:
        raise NotImplementedError

    @property
    def m(self) -> int:
        return sum(self.ports.values())

    @property
    def posterior_key(self) -> tuple[int, Any] | None:
        """What identifies this part's posterior: parts with the same key are one unknown system and share their
        draws (:meth:`~phs_torch.composition.Composite.sample`); None for a part without uncertainty."""
        return None

    def samples(self, num_samples: int, seed: int | None = None, num_features: int = DEFAULT_NUM_FEATURES) -> SampledPHS:
        raise NotImplementedError


class KnownSamples(SampledPHS):
    """A known system repeated for S samples (the interface of :class:`~phs_torch.sampling.SampledPHS`)."""

    def __init__(self, system: KnownPHS, num_samples: int) -> None:
        super().__init__()
        self.transform = None  # in the data's units
        self.system = system
        self._num_samples = check_int(num_samples, "num_samples")
        self.register_buffer("_reference", torch.zeros(0, dtype=DEFAULT_DTYPE))

    @property
    def n(self) -> int:
        return self.system.n

    @property
    def m(self) -> int:
        return self.system.structure.m

    @property
    def num_samples(self) -> int:
        return self._num_samples

    @property
    def reference(self) -> Tensor:
        return self._reference

    def evaluate(self, x: Tensor) -> Tensor:
        return self.system.hamiltonian(x)

    def gradient(self, x: Tensor, method: GradientMethod = "closed_form") -> Tensor:
        # a known system has one gradient (its closed form when given, else autograd): `method` does not apply
        return self.system.gradient(x)

    def matrices(self, x: Tensor) -> tuple[Tensor, Tensor]:
        structure = self.system.structure
        z = None if structure.is_constant else x
        return structure.skew(z).to(x), structure.dissipation(z).to(x)

    def input_matrix(self, x: Tensor) -> Tensor:
        structure = self.system.structure
        return x.new_zeros(*x.shape, 0) if structure.G is None else structure.input_matrix(x).to(x)


class KnownPart(Part):
    r"""A known port-Hamiltonian system as a part: ``hamiltonian`` :math:`H: (..., n) \to (...)` (a torch function)
    with its ``structure`` (J, R, G), or a :class:`~phs_torch.systems.KnownPHS` as ``system``.

    Args:
        name: the part's name (ports are addressed as ``"name.port"``).
        hamiltonian: H (ignored when ``system`` is given).
        structure: the structure (J, R, G).
        gradient: the closed-form grad H ``(..., n) -> (..., n)`` (None: autograd).
        ports: None (one port ``u<k>`` per column of G), names (one column each) or name -> width.
        system: a ready :class:`~phs_torch.systems.KnownPHS` instead of ``hamiltonian``/``structure``.
    """

    def __init__(self, name: str, hamiltonian: Callable[[Tensor], Tensor] | None = None,
                 structure: PHSStructure | None = None, *, gradient: Callable[[Tensor], Tensor] | None = None,
                 ports: Any = None, system: KnownPHS | None = None) -> None:
        self.name = _check_name(name)
        if system is None:
            if hamiltonian is None or not callable(hamiltonian):
                raise TypeError(f"part {name!r}: `hamiltonian` must be a torch function of the states (or give `system`)")
            if not isinstance(structure, PHSStructure):
                raise TypeError(f"part {name!r}: `structure` must be a PHSStructure; got {type(structure).__name__}")
            system = KnownPHS(hamiltonian, structure, gradient)
        elif not isinstance(system, KnownPHS):
            raise TypeError(f"part {name!r}: `system` must be a KnownPHS; got {type(system).__name__}")
        self.system = system
        self.ports = as_ports(ports, system.structure.m, name)

    @property
    def n(self) -> int:
        return self.system.n

    def samples(self, num_samples: int, seed: int | None = None, num_features: int = DEFAULT_NUM_FEATURES) -> KnownSamples:
        return KnownSamples(self.system, num_samples)

    def __repr__(self) -> str:
        return f"KnownPart({self.name!r}, n={self.n}, ports={self.ports})"


class LearnedPart(Part):
    """A learned GP-PHS as a part: an :class:`~phs_torch.training.Identification` (from
    :func:`~phs_torch.identify`), an :class:`~phs_torch.models.ExactPHSModel` or a
    :class:`~phs_torch.models.VariationalPHSModel`, in its data's units.

    Args:
        name: the part's name.
        model: the identification or the fitted model.
        ports: None (one port ``u<k>`` per column of G), names or name -> width.
        structure_posterior: ``"auto"`` (J/R drawn from their Laplace approximation for an exact model with a
            constant structure, else the point estimate), None (the point estimate) or ``"laplace"``
            (:func:`~phs_torch.bands.band_structure_posterior`).
    """

    def __init__(self, name: str, model: Identification | ExactPHSModel | VariationalPHSModel, *, ports: Any = None,
                 structure_posterior: str | None = "auto") -> None:
        self.name = _check_name(name)
        self.identification = model if isinstance(model, Identification) else None
        model = model.model if isinstance(model, Identification) else model
        if not isinstance(model, (ExactPHSModel, VariationalPHSModel)):
            raise TypeError(f"part {name!r}: `model` must be an Identification, an ExactPHSModel or a VariationalPHSModel; "
                            f"got {type(model).__name__}")
        if structure_posterior not in ("auto", None, "laplace"):
            raise ValueError(f"part {name!r}: `structure_posterior` must be 'auto', None or 'laplace'; got {structure_posterior!r}")
        self.model = model
        self.structure_posterior = structure_posterior
        self.ports = as_ports(ports, model.structure.m, name)

    @property
    def n(self) -> int:
        return self.model.n

    @property
    def posterior_key(self) -> tuple[int, Any]:
        """The fitted model (by identity) and the J/R posterior choice: two parts wrapping the same model with the
        same choice are the same unknown system."""
        return id(self.model), self.structure_posterior

    def samples(self, num_samples: int, seed: int | None = None, num_features: int = DEFAULT_NUM_FEATURES) -> SampledPHS:
        ident = self.identification
        posterior = band_structure_posterior(self.model, self.structure_posterior,
                                             None if ident is None else ident.structure_posterior)
        return sample_hamiltonians(self.model, num_samples, seed=seed, num_features=num_features,
                                   structure_posterior=posterior)

    def __repr__(self) -> str:
        return f"LearnedPart({self.name!r}, n={self.n}, ports={self.ports}, model={type(self.model).__name__})"


def check_parts(parts: Sequence[Any]) -> list[Part]:
    """The parts as a list, each a :class:`Part`, with distinct names."""
    if isinstance(parts, Part) or not isinstance(parts, Sequence) or not parts:
        raise TypeError("`parts` must be a non-empty list of parts (KnownPart, LearnedPart)")
    seen: set[str] = set()
    for part in parts:
        if not isinstance(part, Part):
            raise TypeError(f"`parts` must hold KnownPart or LearnedPart objects; got {type(part).__name__}")
        if part.name in seen:
            raise ValueError(f"two parts are named {part.name!r}: part names must be distinct")
        seen.add(part.name)
    return list(parts)
