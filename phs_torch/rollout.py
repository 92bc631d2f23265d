r"""Vector fields of port-Hamiltonian models and their rollouts with torchdiffeq.

A rollout integrates :math:`\dot x = f(x) + G(x) u(t)` from a batch of initial states with
``torchdiffeq.odeint``; the state may carry any leading batch shape, e.g. ``(B, n)`` initial
states or ``(S, B, n)`` for S sampled Hamiltonians, and the result is ``(T, *x0.shape)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from torch import Tensor, nn
from torchdiffeq import odeint

from ._validation import as_tensor, check_finite, check_times
from .structure import PHSStructure

__all__ = ["InputSignal", "as_input_signal", "PHSVectorField", "rollout"]

#: u(t): a callable of the (scalar tensor) time returning ``(m,)`` (or ``(..., m)`` matching the
#: state batch, or a scalar when m = 1), a constant ``(m,)`` input, or None for no input.
InputSignal = Callable[[Tensor], Any] | Tensor | None


def as_input_signal(u: InputSignal, m: int) -> Callable[[Tensor], Tensor] | None:
    """Normalise an input specification to ``t -> (..., m)`` tensors (None: no input)."""
    if u is None:
        return None
    if m == 0:
        raise ValueError("an input `u` was given but the structure has no input matrix G")
    if callable(u) and not isinstance(u, Tensor):
        return u  # type: ignore[return-value]
    value = as_tensor(u, "u").reshape(-1)
    check_finite(value, "u")
    if value.numel() != m:
        raise ValueError(f"a constant input `u` must have {m} entries (m); got {value.numel()}")
    return lambda t: value


class PHSVectorField(nn.Module):
    r"""The vector field :math:`f(t, x) = \mathrm{drift}(x) + G(x) u(t)` in torchdiffeq's ``forward(t, x)`` form.

    Args:
        drift: maps states ``(..., n)`` to :math:`(J - R)\nabla H` ``(..., n)`` (an ``nn.Module`` so
            that it moves with ``.to()``).
        structure: gives G(x) for the input term.
        u: the input signal (see :data:`InputSignal`); None means no input.
    """

    def __init__(self, drift: nn.Module, structure: PHSStructure, u: InputSignal = None) -> None:
        super().__init__()
        self.drift = drift
        self.structure = structure
        self.u = as_input_signal(u, structure.m)

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        dx = self.drift(x)
        if self.u is not None:
            dx = dx + self.structure.input_term(x, self.u(t))
        return dx


def rollout(
    vector_field: Callable[[Tensor, Tensor], Tensor],
    x0: Any,
    t: Any,
    *,
    method: str = "dopri5",
    rtol: float = 1e-7,
    atol: float = 1e-9,
    options: dict[str, Any] | None = None,
    n: int | None = None,
) -> Tensor:
    """Integrate ``vector_field`` from ``x0 (..., n)`` on the time grid ``t (T,)``: ``(T, ..., n)``.

    One torchdiffeq call for the whole batch (the adaptive step is shared). ``t`` must be strictly
    increasing and finite; ``x0`` finite. With ``n`` given, the last axis of ``x0`` is checked.
    """
    x0 = as_tensor(x0, "x0")
    if x0.dim() == 0:
        raise ValueError("`x0` must have shape (..., n); got a scalar")
    if n is not None and x0.shape[-1] != n:
        raise ValueError(f"`x0` must have shape (..., {n}); got shape {tuple(x0.shape)}")
    check_finite(x0, "x0")
    t = check_times(t, "t", min_points=1, dtype=x0.dtype, device=x0.device)
    if t.numel() == 1:
        return x0.unsqueeze(0).clone()
    return odeint(vector_field, x0, t, method=method, rtol=rtol, atol=atol, options=options)
