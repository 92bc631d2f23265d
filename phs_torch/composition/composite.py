r"""The composite of port-Hamiltonian parts joined by power-preserving connections, and its joint samples.

Parts :math:`(x_i, H_i, J_i, R_i, G_i)` with the stacked input matrix :math:`G = \mathrm{blkdiag}(G_i)` joined by
:math:`u = K y + B v` (:mod:`~phs_torch.composition.connections`) give, with :math:`y = G^\top \nabla H`,

.. math::
    \dot x = \big(J + G K G^\top - R\big) \nabla H + G B\, v, \qquad w = (G B)^\top \nabla H,

    x = (x_1, \dots, x_k), \quad H = \textstyle\sum_i H_i, \quad J = \mathrm{blkdiag}(J_i), \quad
    R = \mathrm{blkdiag}(R_i):

again a port-Hamiltonian system, with :math:`J_c = J + G K G^\top` skew (K is), :math:`R_c = R` PSD and
:math:`G_c = G B`, so :math:`\dot H = -\nabla H^\top R \nabla H + w^\top v` (van der Schaft & Jeltsema 2014,
Sec. 6; Duindam et al. 2009, Ch. 2). For the feedback of two parts :math:`J_c = [[J_1, -G_1 G_2^\top],
[G_2 G_1^\top, J_2]]`.

The joint posterior sample s of the composite takes sample s of every learned part and composes them: S
composite systems, each a port-Hamiltonian system with its own :math:`H_s = \sum_i H_{i,s}` and exact power
balance, integrated together in one batched torchdiffeq call by :func:`~phs_torch.bands.sample_rollout`. Parts
learned from their own data have independent posteriors, so their draws are independent. Parts that wrap one
fitted model (two identical motors identified once) are one unknown system, :math:`H_1 = H_2`: under the
posterior their errors are the same error, so they share every draw (sample s of each is the same
:math:`H_s` and J/R draw); independent draws would let the two copies' errors average out and narrow the bands
of whatever the copies add up to.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ..dynamics import InputSignal, rollout
from ..sampling import DEFAULT_NUM_FEATURES, GradientMethod, HamiltonianSamples, SampledPHS
from ..validation import DEFAULT_DTYPE, as_tensor, check_finite, check_int, check_times
from .connections import Connection, Feedback, Junction
from .parts import KnownSamples, Part, check_parts

__all__ = ["Composite", "CompositeSamples", "energy_balance"]


def has_constant_structure(samples: SampledPHS) -> bool:
    """Whether the J_s, R_s and G_s of ``samples`` do not depend on the state (one per sample): a model's samples of
    a constant structure with a constant G, a known system's constant structure, or a composite of such parts."""
    if isinstance(samples, CompositeSamples):
        return samples.constant_structure
    if isinstance(samples, HamiltonianSamples):
        structure = getattr(samples.structure, "original", samples.structure)  # (a standardised one wraps the data's)
        constant = samples.skew is not None or structure.is_constant
    elif isinstance(samples, KnownSamples):
        structure = samples.system.structure
        constant = structure.is_constant
    else:
        return False
    return constant and (structure.G is None or structure.G.is_constant)


class CompositeSamples(SampledPHS):
    r"""S joint samples of a composite (a :class:`~phs_torch.sampling.SampledPHS`): the parts' samples
    ``parts`` (each S draws), the skew coupling ``K (M, M)`` and the free-input map ``B (M, m)`` of the stacked
    part inputs (see the module doc). States ``(S, ..., n)`` stack the parts' states in order.

    When every part's J, R and G are constant (:func:`has_constant_structure`), the composite's
    ``(S, n, n)`` J_s, R_s and ``(S, n, m)`` G_s B are assembled once (again after a change of dtype, device or
    of a buffer) and broadcast over the states: a rollout's vector field then costs the parts' gradients and one batched product."""

    def __init__(self, parts: Sequence[SampledPHS], coupling: Tensor, free_inputs: Tensor) -> None:
        super().__init__()
        self.transform = None  # in the data's units
        self.parts = nn.ModuleList(parts)
        sizes = {p.num_samples for p in parts}
        if len(sizes) != 1:
            raise ValueError(f"the parts' samples must have the same number of samples; got {sorted(sizes)}")
        self.sizes = [p.n for p in parts]
        self.widths = [p.m for p in parts]
        M = sum(self.widths)
        if coupling.shape != (M, M) or free_inputs.shape[0] != M:
            raise ValueError(f"`coupling` must be ({M}, {M}) and `free_inputs` ({M}, m); got {tuple(coupling.shape)}, "
                             f"{tuple(free_inputs.shape)}")
        self.register_buffer("coupling", coupling)
        self.register_buffer("free_inputs", free_inputs)
        self.constant_structure = all(has_constant_structure(p) for p in parts)
        self._assembled: dict[tuple[Any, ...], tuple[Tensor, Tensor, Tensor, Tensor]] = {}

    @property
    def n(self) -> int:
        return sum(self.sizes)

    @property
    def m(self) -> int:
        return self.free_inputs.shape[1]

    @property
    def num_samples(self) -> int:
        return self.parts[0].num_samples

    @property
    def reference(self) -> Tensor:
        return self.parts[0].reference

    def _check(self, x: Tensor) -> None:
        if not isinstance(x, Tensor):
            raise TypeError(f"`x` must be a tensor; got {type(x).__name__}")
        if x.dim() < 2 or x.shape[-1] != self.n or x.shape[0] != self.num_samples:
            raise ValueError(f"`x` must have shape (S, ..., n) = ({self.num_samples}, ..., {self.n}); got {tuple(x.shape)}")

    def split(self, x: Tensor) -> tuple[Tensor, ...]:
        """The parts' states ``(S, ..., n_i)`` of composite states ``(S, ..., n)``."""
        self._check(x)
        return torch.split(x, self.sizes, dim=-1)

    def evaluate(self, x: Tensor) -> Tensor:
        r""":math:`H_s = \sum_i H_{i,s}(x_i)` at per-sample states ``x (S, ..., n)``: ``(S, ...)``."""
        return sum(p.evaluate(xi) for p, xi in zip(self.parts, self.split(x)))  # type: ignore[return-value]

    def gradient(self, x: Tensor, method: GradientMethod = "closed_form") -> Tensor:
        r""":math:`\nabla H_s = (\nabla H_{1,s}, \dots)` at ``x (S, ..., n)``: ``(S, ..., n)``."""
        return torch.cat([p.gradient(xi, method) for p, xi in zip(self.parts, self.split(x))], -1)

    def _block_diagonal(self, blocks: Sequence[Tensor], batch: torch.Size, columns: Sequence[int]) -> Tensor:
        """``(*batch, n, sum(columns))`` with block i (broadcast to ``(*batch, n_i, columns_i)``) on the diagonal."""
        ref = self.reference
        out = torch.zeros(*batch, self.n, sum(columns), dtype=ref.dtype, device=ref.device)
        r = c = 0
        for block, rows, cols in zip(blocks, self.sizes, columns):
            out[..., r:r + rows, c:c + cols] = block
            r, c = r + rows, c + cols
        return out

    def stacked_input_matrix(self, x: Tensor) -> Tensor:
        """:math:`\\mathrm{blkdiag}(G_i)` of all part inputs at ``x (S, ..., n)``: ``(S, ..., n, M)``."""
        if self.constant_structure:
            return self._constant(x)[2].expand(*x.shape[:-1], self.n, sum(self.widths))
        return self._stacked_input_matrix(x)

    def _stacked_input_matrix(self, x: Tensor) -> Tensor:
        blocks = [p.input_matrix(xi) for p, xi in zip(self.parts, self.split(x))]
        return self._block_diagonal(blocks, x.shape[:-1], self.widths)

    def _assemble(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(J_s, R_s, blkdiag(G_i), G_s B)`` at ``x (S, ..., n)``, each ``(S, ..., n, .)``."""
        Js, Rs = zip(*(p.matrices(xi) for p, xi in zip(self.parts, self.split(x))))
        batch = x.shape[:-1]
        J, R = self._block_diagonal(Js, batch, self.sizes), self._block_diagonal(Rs, batch, self.sizes)
        G = self._stacked_input_matrix(x)
        if self.coupling.numel():
            J = J + G @ self.coupling.to(G) @ G.transpose(-1, -2)
        return J, R, G, G @ self.free_inputs.to(G)

    def _constant(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The constant structure's :meth:`_assemble` (assembled once at a state of ``x``'s dtype and device),
        each reshaped to broadcast over ``x (S, ..., n)``: ``(S, 1, ..., 1, n, .)``."""
        key = (x.dtype, x.device, tuple(b._version for b in self.buffers()))  # (an in-place change reassembles)
        if key not in self._assembled:
            self._assembled = {key: self._assemble(x.new_zeros(self.num_samples, 1, self.n))}
        ones = (1,) * (x.dim() - 2)
        return tuple(M.reshape(self.num_samples, *ones, *M.shape[-2:]) for M in self._assembled[key])  # type: ignore[return-value]

    def matrices(self, x: Tensor) -> tuple[Tensor, Tensor]:
        r""":math:`J_s = \mathrm{blkdiag}(J_{i,s}) + G K G^\top` and :math:`R_s = \mathrm{blkdiag}(R_{i,s})` at
        ``x (S, ..., n)``: each ``(S, ..., n, n)`` (for a constant structure views of one ``(S, n, n)`` each)."""
        self._check(x)
        if self.constant_structure:
            J, R = self._constant(x)[:2]
            return J.expand(*x.shape[:-1], self.n, self.n), R.expand(*x.shape[:-1], self.n, self.n)
        return self._assemble(x)[:2]

    def input_matrix(self, x: Tensor) -> Tensor:
        """:math:`G_c = \\mathrm{blkdiag}(G_i) B` at ``x (S, ..., n)``: ``(S, ..., n, m)``."""
        self._check(x)
        if self.constant_structure:
            return self._constant(x)[3].expand(*x.shape[:-1], self.n, self.m)
        G = self._stacked_input_matrix(x)
        return G @ self.free_inputs.to(G)


class Composite(nn.Module):
    r"""Parts joined by power-preserving connections: a port-Hamiltonian system of state dimension
    :math:`n = \sum_i n_i` (see the module doc).

    Args:
        parts: :class:`~phs_torch.composition.KnownPart` / :class:`~phs_torch.composition.LearnedPart` objects
            with distinct names; the composite's state stacks their states in this order.
        connections: :func:`~phs_torch.composition.feedback` / :func:`~phs_torch.composition.junction`
            connections naming ports as ``"part.port"``; every port is used at most once.

    The ports left free are the composite's inputs, ``ports`` (name -> width: ``"part.port"`` for a free part
    port, the junction's name for a junction without driver), in the order of the parts' ports, then of the
    junctions. ``sample(S)`` draws S joint samples (:class:`CompositeSamples`), which
    :func:`~phs_torch.bands.sample_rollout` rolls out with bands (inputs in the order of ``ports``).

    Example:
        >>> motor = LearnedPart("motor", ident_motor, ports=["voltage", "shaft"])
        >>> load = KnownPart("load", H_load, load_structure, ports=["drive"])
        >>> plant = Composite([motor, load], [feedback("motor.shaft", "load.drive")])
        >>> plant.ports                     # {'motor.voltage': 1}
        >>> bands = sample_rollout(plant.sample(64, seed=0), x0, t, voltage)
    """

    def __init__(self, parts: Sequence[Part], connections: Sequence[Connection] = ()) -> None:
        super().__init__()
        self.part_list = check_parts(parts)
        if isinstance(connections, Connection) or not isinstance(connections, Sequence):
            raise TypeError("`connections` must be a list of connections (feedback(...), junction(...))")
        index: dict[str, tuple[int, int]] = {}  # "part.port" -> (first column, width) in the stacked inputs
        column = 0
        for part in self.part_list:
            for port, width in part.ports.items():
                index[f"{part.name}.{port}"] = (column, width)
                column += width
        M = column
        K = torch.zeros(M, M, dtype=DEFAULT_DTYPE)
        used: dict[str, int] = {}
        free: list[tuple[str, list[tuple[int, int, float]], int]] = []  # name, [(column, width, sign)], width
        for k, conn in enumerate(connections):
            if not isinstance(conn, Connection):
                raise TypeError(f"`connections[{k}]` must be a connection (feedback(...), junction(...)); got "
                                f"{type(conn).__name__}")
            for port in conn.ports():
                if port not in index:
                    raise ValueError(f"`connections[{k}]` names the unknown port {port!r}; the parts' ports are "
                                     f"{sorted(index)}")
                if port in used:
                    raise ValueError(f"port {port!r} is used by connections[{used[port]}] and connections[{k}]: a port "
                                     "takes part in one connection")
                used[port] = k
            widths = {port: index[port][1] for port in conn.ports()}
            if len(set(widths.values())) != 1:
                raise ValueError(f"`connections[{k}]` joins ports of different widths {widths}: connected ports must "
                                 "have the same number of inputs")
            width = next(iter(widths.values()))
            eye = torch.eye(width, dtype=DEFAULT_DTYPE)

            def block(a: str, b: str, value: Tensor) -> None:
                (ca, _), (cb, _) = index[a], index[b]
                K[ca:ca + width, cb:cb + width] += value

            if isinstance(conn, Feedback):
                block(conn.a, conn.b, -conn.gain * eye)
                block(conn.b, conn.a, conn.gain * eye)
            elif isinstance(conn, Junction):
                if conn.driver is None:
                    free.append((str(conn.name), [(index[p][0], width, s) for p, s in zip(conn.members, conn.signs)], width))
                else:
                    for p, s in zip(conn.members, conn.signs):
                        block(p, conn.driver, s * eye)
                        block(conn.driver, p, -s * eye)
            else:
                raise TypeError(f"`connections[{k}]`: unknown connection type {type(conn).__name__}")
        ports: dict[str, int] = {}
        columns: list[list[tuple[int, int, float]]] = []
        for name, (col, width) in index.items():
            if name not in used:
                ports[name] = width
                columns.append([(col, width, 1.0)])
        for name, members, width in free:
            if name in ports:
                raise ValueError(f"the junction input {name!r} has the name of a free port: give the junction another `name`")
            ports[name] = width
            columns.append(members)
        B = torch.zeros(M, sum(ports.values()), dtype=DEFAULT_DTYPE)
        out_col = 0
        for entries, width in zip(columns, ports.values()):
            for col, w, sign in entries:
                B[col:col + w, out_col:out_col + width] += sign * torch.eye(w, dtype=DEFAULT_DTYPE)
            out_col += width
        self.ports = ports
        self.connections = list(connections)
        self.register_buffer("coupling", K)
        self.register_buffer("free_inputs", B)

    @property
    def parts(self) -> list[Part]:
        return list(self.part_list)

    @property
    def n(self) -> int:
        return sum(p.n for p in self.part_list)

    @property
    def m(self) -> int:
        return sum(self.ports.values())

    def state_slices(self) -> dict[str, slice]:
        """Part name -> its slice of the composite state."""
        out, start = {}, 0
        for p in self.part_list:
            out[p.name] = slice(start, start + p.n)
            start += p.n
        return out

    def state_names(self) -> list[str]:
        """``"part.x<k>"`` for every component of the composite state."""
        return [f"{p.name}.x{k}" for p in self.part_list for k in range(p.n)]

    def sample(self, num_samples: int = 64, seed: int | None = 0, num_features: int = DEFAULT_NUM_FEATURES) -> CompositeSamples:
        """``num_samples`` joint samples: sample s of every part (part i drawn with ``seed + i``: independent
        draws, reproducible; None: torch's global generator), composed (:class:`CompositeSamples`). Parts with the
        same :attr:`~phs_torch.composition.Part.posterior_key` (one fitted model) share one draw (module doc)."""
        S = check_int(num_samples, "num_samples")
        drawn: dict[Any, SampledPHS] = {}
        parts = []
        for i, part in enumerate(self.part_list):
            key = part.posterior_key
            if key is not None and key in drawn:
                parts.append(drawn[key])  # the same fitted model: the same draw
                continue
            parts.append(part.samples(S, None if seed is None else seed + i, num_features))
            if key is not None:
                drawn[key] = parts[-1]
        return CompositeSamples(parts, self.coupling.clone(), self.free_inputs.clone())

    def extra_repr(self) -> str:
        return f"n={self.n}, parts={[p.name for p in self.part_list]}, ports={self.ports}"


class _SupplyField(nn.Module):
    r"""The sample fields augmented by :math:`\dot W_s = -\nabla H_s^\top R_s \nabla H_s + w^\top v`: ``(S, B, n + 1)``."""

    def __init__(self, samples: SampledPHS, u: InputSignal) -> None:
        super().__init__()
        self.samples = samples
        self.field = samples.vector_field(u)

    @property
    def input_signal(self) -> Any:
        return self.field.input_signal

    def forward(self, t: Tensor, z: Tensor) -> Tensor:
        x = z[..., :-1]
        u = None if self.field.u is None else self.field.u(t)
        return torch.cat([self.field(t, x), self.samples.power_balance(x, u).unsqueeze(-1)], -1)


def energy_balance(samples: SampledPHS, x0: Any, t: Any, u: InputSignal = None, *, method: str = "dopri5",
                   rtol: float = 1e-9, atol: float = 1e-11) -> Tensor:
    r"""The energy balance of every sample along its own trajectory: :math:`H_s(x_s(t)) - H_s(x_0) - W_s(t)`
    ``(T, S, B)``, with :math:`W_s(t) = \int_0^t (-\nabla H_s^\top R_s \nabla H_s + y_s^\top u)\,d\tau` integrated
    with the states in one solve and :math:`H_s` evaluated at the states: zero up to the solver tolerance for a
    port-Hamiltonian system (J skew, R PSD, outputs conjugate to the inputs).

    Args:
        samples: S sampled systems (a composite's, or a model's :class:`~phs_torch.sampling.HamiltonianSamples`).
        x0: initial states ``(B, n)`` or ``(n,)``.
        t: output times ``(T,)``; u: the input signal (None: none).
    """
    if not isinstance(samples, SampledPHS):
        raise TypeError(f"`samples` must be a SampledPHS (e.g. Composite.sample(...)); got {type(samples).__name__}")
    ref = samples.reference
    n, S = samples.n, samples.num_samples
    x0 = check_finite(as_tensor(x0, "x0", dtype=ref.dtype, device=ref.device), "x0")
    x0 = x0.unsqueeze(0) if x0.dim() == 1 else x0
    if x0.dim() != 2 or x0.shape[-1] != n:
        raise ValueError(f"`x0` must have shape (B, {n}) or ({n},); got shape {tuple(x0.shape)}")
    t = check_times(t, "t", min_points=2, dtype=ref.dtype, device=ref.device)
    start = torch.cat([x0.expand(S, *x0.shape), x0.new_zeros(S, x0.shape[0], 1)], -1)
    with torch.no_grad():
        out = rollout(_SupplyField(samples, u), start, t, method=method, rtol=rtol, atol=atol)
        x, W = out[..., :n], out[..., n]
        H = samples.evaluate(x.movedim(1, 0)).movedim(0, 1)  # (T, S, B)
    return H - H[:1] - W
