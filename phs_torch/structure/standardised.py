r"""Unit-invariant fits: the port-Hamiltonian structure in standardised units, and the map back.

With states :math:`\tilde x = D^{-1}(x - \mu)` (D the diagonal of state scales), time :math:`\tilde t = t/T`
and energy :math:`\tilde H = H / c`, a port-Hamiltonian system keeps its form:

.. math::
    \frac{d\tilde x}{d\tilde t} = \tilde A(\tilde x)\,\nabla_{\tilde x}\tilde H + \tilde G(\tilde x)\,u,
    \qquad \tilde A(\tilde x) = c\,T\,D^{-1} A(\mu + D\tilde x)\,D^{-1}, \quad \tilde G = T D^{-1} G,

and J stays skew, R stays PSD (a congruence). :func:`standardisation_from_data` takes the scales from
the data so that they move with the units: :math:`\mu, D` the mean and std of the smoothed states,
:math:`T = \exp\,\mathrm{mean}_j \log(\mathrm{std}\,x_j / \mathrm{std}\,\dot x_j)` and
:math:`c = \sqrt n / \|T D^{-1} A_0 D^{-1}\|_F` (A_0 the structure at its start, at the mean state), so
that :math:`\tilde A` has entries of order one. Scaling x by a and t by s maps
:math:`(\mu, D, T, c) \to (a\mu, aD, sT, a^2 c / s)`: the standardised problem is the same to rounding,
and so is the fit, read in the scaled units.

:class:`Standardisation` is the transform a model keeps (as botorch keeps its input and outcome
transforms on the model): an ``nn.Module`` of buffers, so it moves with ``.to()`` and travels in the
model's ``state_dict``, and every prediction, sample and rollout of a model that holds one is in the data's
units. The inverse maps, for the pieces a model predicts, are

.. math::
    H = c\,\tilde H, \qquad \nabla_x H = c\,D^{-1}\nabla_{\tilde x}\tilde H, \qquad
    \dot x = \frac{D}{T}\,\frac{d\tilde x}{d\tilde t}, \qquad A = \frac{D \tilde A D}{c\,T}, \qquad
    G = \frac{D \tilde G}{T}, \qquad y = \frac{c}{T}\,\tilde y .

:class:`StandardisedStructure` wraps the user's structure (its modules and parameters stay inside, and its
matrices read the scales of the one shared :class:`Standardisation`), so learned entries read as usual on
the user's structure.
"""

from __future__ import annotations

import math
from typing import Any

import gpytorch
import torch
from torch import Tensor, nn

from .inputs import InputMatrix
from .phs import PHSStructure

__all__ = ["Standardisation", "StandardisedStructure", "standardisation_from_data"]


class Standardisation(nn.Module):
    r"""The scales of the standardised problem (see the module doc): ``mu``, ``D`` ``(n,)``, the time unit
    ``T`` and the energy unit ``c`` (0-d), all buffers.

    The maps ``states`` / ``derivatives`` / ``time`` go from data units to the model's; ``data_*`` back.
    """

    mu: Tensor
    D: Tensor
    T: Tensor
    c: Tensor

    def __init__(self, mu: Any, D: Any, T: Any, c: Any) -> None:
        super().__init__()
        mu = torch.as_tensor(mu, dtype=torch.float64) if not isinstance(mu, Tensor) else mu.detach().clone()
        D = torch.as_tensor(D, dtype=mu.dtype, device=mu.device) if not isinstance(D, Tensor) else D.detach().clone()
        if mu.dim() != 1 or D.shape != mu.shape:
            raise ValueError(f"`mu` and `D` must be two (n,) tensors; got shapes {tuple(mu.shape)}, {tuple(D.shape)}")
        self.register_buffer("mu", mu)
        self.register_buffer("D", D.to(mu))
        self.register_buffer("T", torch.as_tensor(T, dtype=mu.dtype).detach().clone().reshape(()).to(mu.device))
        self.register_buffer("c", torch.as_tensor(c, dtype=mu.dtype).detach().clone().reshape(()).to(mu.device))
        bad = [name for name in ("D", "T", "c") if not bool((getattr(self, name) > 0).all() & getattr(self, name).isfinite().all())]
        if bad or not bool(mu.isfinite().all()):
            raise ValueError(f"the standardisation's {', '.join(bad) or 'mu'} must be finite (and D, T, c positive)")

    @classmethod
    def identity(cls, n: int, dtype: torch.dtype = torch.float64) -> "Standardisation":
        """The identity map on ``n`` states (a skeleton whose buffers a ``state_dict`` then fills)."""
        return cls(torch.zeros(n, dtype=dtype), torch.ones(n, dtype=dtype), 1.0, 1.0)

    @property
    def n(self) -> int:
        return self.mu.shape[0]

    def values(self) -> dict[str, Any]:
        """``{mu, D (lists), T, c (floats)}``: plain values (configs, summaries)."""
        return {"mu": self.mu.tolist(), "D": self.D.tolist(), "T": float(self.T), "c": float(self.c)}

    # ------------------------------------------------------------------ data -> model
    def states(self, x: Tensor) -> Tensor:
        """Data-unit states ``(..., n)`` -> standardised."""
        return (x - self.mu.to(x)) / self.D.to(x)

    def derivatives(self, dx: Tensor) -> Tensor:
        """Data-unit time derivatives ``(..., n)`` -> standardised (``dx T / D``)."""
        return dx * self.derivative_scale().to(dx)

    def derivative_scale(self) -> Tensor:
        """``(n,)`` factors from data-unit derivatives to standardised ones (variances: squares)."""
        return self.T / self.D

    def time(self, t: Tensor) -> Tensor:
        """Data time -> model time ``t / T``."""
        return t / self.T.to(t)

    # ------------------------------------------------------------------ model -> data
    def data_states(self, xs: Tensor) -> Tensor:
        """Standardised states ``(..., n)`` -> data units."""
        return self.mu.to(xs) + self.D.to(xs) * xs

    def data_derivatives(self, dxs: Tensor) -> Tensor:
        """Standardised time derivatives ``(..., n)`` -> data units (``D dx~ / T``)."""
        return dxs / self.derivative_scale().to(dxs)

    def data_energy(self, Hs: Tensor) -> Tensor:
        """Standardised energies -> data units (``c H~``)."""
        return self.c.to(Hs) * Hs

    def data_gradient(self, gs: Tensor) -> Tensor:
        r""":math:`\nabla_{\tilde x}\tilde H` ``(..., n)`` -> :math:`\nabla_x H = c D^{-1} \nabla_{\tilde x}\tilde H`."""
        return gs * (self.c / self.D).to(gs)

    def data_matrix(self, Ms: Tensor) -> Tensor:
        r"""A standardised J, R or A ``(..., n, n)`` -> data units, :math:`D \tilde M D / (c T)`."""
        D = self.D.to(Ms)
        return D.unsqueeze(-1) * Ms * D / (self.c * self.T).to(Ms)

    def data_outputs(self, ys: Tensor) -> Tensor:
        """Standardised port outputs ``(..., m)`` -> data units (``c y~ / T``)."""
        return ys * (self.c / self.T).to(ys)

    def extra_repr(self) -> str:
        return f"n={self.n}, T={float(self.T):.4g}, c={float(self.c):.4g}"


class _StandardisedMatrix(gpytorch.Module):
    """``c T D^-1 M(mu + D x~) D^-1`` for the J or R of the user's structure (the scales: the shared
    :class:`Standardisation`'s buffers, read at every call)."""

    def __init__(self, structure: PHSStructure, which: str, st: Standardisation) -> None:
        super().__init__()
        self.inner = structure
        self.which = which
        self.standardisation = st

    def forward(self, xs: Tensor | None = None) -> Tensor:
        st = self.standardisation
        matrix = self.inner.skew if self.which == "J" else self.inner.dissipation
        M = matrix(None) if self.inner.is_constant else matrix(st.data_states(xs))
        Dinv = 1.0 / st.D
        return (st.c * st.T) * Dinv.unsqueeze(-1) * M * Dinv


class _StandardisedInput(nn.Module):
    """``T D^-1 G(mu + D x~)`` for the user's input matrix."""

    def __init__(self, G: InputMatrix, st: Standardisation) -> None:
        super().__init__()
        self.inner = G
        self.standardisation = st

    def forward(self, xs: Tensor) -> Tensor:
        st = self.standardisation
        return self.inner(st.data_states(xs)) * st.derivative_scale().unsqueeze(-1)


class StandardisedStructure(PHSStructure):
    """The structure of the standardised problem (see the module doc), wrapping ``structure``
    (``original``; its parameters are this structure's parameters) with the scales of ``st``
    (``standardisation``, shared: a ``state_dict`` that sets its buffers sets this structure's scales)."""

    def __init__(self, structure: PHSStructure, st: Standardisation) -> None:
        if not isinstance(st, Standardisation):
            raise TypeError(f"`st` must be a Standardisation; got {type(st).__name__}")
        if st.n != structure.n:
            raise ValueError(f"the standardisation has n = {st.n}; the structure has n = {structure.n}")
        n, dtype = structure.n, st.D.dtype
        G = None if structure.G is None else InputMatrix(_StandardisedInput(structure.G, st), n, dtype=dtype)
        probe = torch.randn(8, n, dtype=dtype, generator=torch.Generator().manual_seed(0)).to(st.D.device)
        super().__init__(n, J=_StandardisedMatrix(structure, "J", st), R=_StandardisedMatrix(structure, "R", st), G=G,
                         constant=structure.is_constant, probe=probe, dtype=dtype)
        self.original = structure
        self.standardisation = st


def standardisation_from_data(x: Tensor, dx: Tensor, structure: PHSStructure) -> Standardisation:
    """The scales ``(mu, D, T, c)`` of the module doc from smoothed states ``x (N, n)`` and derivatives
    ``dx (N, n)`` (constant components get D = 1; T = 1 when no component moves)."""
    mu = x.mean(0)
    D = x.std(0)
    D = torch.where(D > 0, D, torch.ones_like(D))
    sdx = dx.std(0)
    moving = sdx > 0
    T = float(torch.exp(torch.log(D[moving] / sdx[moving]).mean())) if bool(moving.any()) else 1.0
    with torch.no_grad():
        A0 = structure.interconnection(None if structure.is_constant else mu.unsqueeze(0)).reshape(structure.n, structure.n)
        norm = float((T * A0 / D.unsqueeze(-1) / D).norm())
    c = math.sqrt(structure.n) / norm if norm > 0 and math.isfinite(norm) else 1.0
    return Standardisation(mu.detach().clone(), D.detach().clone(), T, c)
