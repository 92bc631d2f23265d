r"""Power-preserving connections between the ports of port-Hamiltonian parts, in input-output form.

With the inputs and outputs of all parts stacked, :math:`u = (u_1, \dots, u_k)`, :math:`y = (y_1, \dots, y_k)`
(M entries), every connection here is of the explicit form

.. math::
    u = K y + B v, \qquad w = B^\top y, \qquad K = -K^\top,

with v the composite's free inputs and w their conjugate outputs. It is power-preserving:
:math:`y^\top u = y^\top K y + y^\top B v = w^\top v` (van der Schaft & Jeltsema, "Port-Hamiltonian Systems
Theory: An Introductory Overview", 2014, Sec. 6.1: interconnection by a Dirac structure in input-output form).

* :func:`feedback` (gyrator interconnection of ratio g): :math:`u_a = -g\,y_b`, :math:`u_b = g\,y_a`, i.e.
  :math:`K_{ab} = -g I`, :math:`K_{ba} = g I` (g = 1: the feedback interconnection of two PHS).
* :func:`junction`: ports that share one input variable c, with orientations :math:`s_i = \pm 1`:
  :math:`u_i = s_i c`. When the shared variable is an effort (a voltage, a force) this is a parallel
  connection, a 0-junction (shared effort, flows add); when it is a flow (a current, a velocity) a series
  connection, a 1-junction (shared flow, efforts add). Without a ``driver`` c is a new free input of the
  composite (a source), whose conjugate output is :math:`\sum_i s_i y_i`. With a ``driver`` port d, whose output
  sets the shared variable, :math:`c = y_d` and the balance of the conjugate variables gives
  :math:`u_d = -\sum_i s_i y_i`: :math:`K_{id} = s_i I`, :math:`K_{di} = -s_i I`.

Every port takes part in at most one connection; the ports left free become the composite's inputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import math

__all__ = ["Connection", "Feedback", "Junction", "feedback", "junction"]


def _check_port(value: object, argument: str) -> str:
    if not isinstance(value, str) or value.count(".") != 1 or not all(value.split(".")):
        raise ValueError(f"`{argument}` must name a port as 'part.port'; got {value!r}")
    return value


@dataclass(frozen=True)
class Connection:
    """A power-preserving connection (see the module doc)."""

    def ports(self) -> tuple[str, ...]:
        """The ports this connection uses."""
        raise NotImplementedError


@dataclass(frozen=True)
class Feedback(Connection):
    """``u_a = -gain * y_b``, ``u_b = gain * y_a`` (build it with :func:`feedback`)."""

    a: str
    b: str
    gain: float = 1.0

    def ports(self) -> tuple[str, ...]:
        return (self.a, self.b)


@dataclass(frozen=True)
class Junction(Connection):
    """Ports ``members`` sharing the input c (``u_i = signs[i] * c``); c is the output of ``driver``, or a free input
    ``name`` of the composite when there is no driver (build it with :func:`junction`)."""

    members: tuple[str, ...]
    signs: tuple[float, ...]
    driver: str | None = None
    name: str | None = None

    def ports(self) -> tuple[str, ...]:
        return self.members + (() if self.driver is None else (self.driver,))


def feedback(a: str, b: str, gain: float = 1.0) -> Feedback:
    r"""The feedback (gyrator) interconnection of ports ``a`` and ``b`` (``"part.port"``):
    :math:`u_a = -g\,y_b`, :math:`u_b = g\,y_a` with ``gain`` g (the gyrator ratio; 1 for plain feedback)."""
    gain = float(gain)
    if not math.isfinite(gain) or gain == 0.0:
        raise ValueError(f"`gain` must be a finite non-zero number; got {gain}")
    a, b = _check_port(a, "a"), _check_port(b, "b")
    if a == b:
        raise ValueError(f"`feedback` needs two different ports; got {a!r} twice")
    return Feedback(a, b, gain)


def junction(*members: str, driver: str | None = None, name: str | None = None,
             signs: Sequence[float] | None = None) -> Junction:
    r"""A junction of ports ``members`` sharing one input variable c, :math:`u_i = s_i c` (``signs`` :math:`s_i = \pm 1`,
    default all +1): a 0-junction (shared effort, parallel) or a 1-junction (shared flow, series), see the module
    doc. With a ``driver`` port, c is its output and its input is :math:`-\sum_i s_i y_i`; without one, c is a
    free input of the composite named ``name`` (default: ``"junction:" + members joined by '+'``), with conjugate
    output :math:`\sum_i s_i y_i`."""
    if not members:
        raise ValueError("`junction` needs at least one member port")
    members = tuple(_check_port(p, "members") for p in members)
    if driver is not None:
        driver = _check_port(driver, "driver")
        if name is not None:
            raise ValueError("a junction with a `driver` has no free input: `name` does not apply")
    if len(set(members + (() if driver is None else (driver,)))) != len(members) + (driver is not None):
        raise ValueError(f"a junction's ports must be distinct; got members {list(members)} and driver {driver!r}")
    if signs is None:
        signs = (1.0,) * len(members)
    signs = tuple(float(s) for s in signs)
    if len(signs) != len(members) or any(s not in (1.0, -1.0) for s in signs):
        raise ValueError(f"`signs` must be one +1 or -1 per member ({len(members)}); got {list(signs)}")
    if driver is None and name is None:
        name = "junction:" + "+".join(members)
    if name is not None and (not isinstance(name, str) or not name):
        raise ValueError(f"`name` must be a non-empty string; got {name!r}")
    return Junction(members, signs, driver, name)
