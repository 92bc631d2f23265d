r"""A DC motor driving a torsional load: two port-Hamiltonian parts and their feedback interconnection.

* Motor, x = (phi, p) (armature flux, rotor momentum): :math:`H_m = \phi^2/(2L) + p^2/(2J_r)`,
  J = [[0, -K], [K, 0]] (gyrator, motor constant K), R = diag(R_a, b), G = I: the ports are the armature
  voltage (output: the current :math:`\phi/L`) and a torque on the rotor (output: the rotor speed
  :math:`\omega = p/J_r`).
* Load, x = (q, p_L) (shaft twist, load momentum): :math:`H_l = k q^2/2 + k_3 q^4/4 + p_L^2/(2J_L)` (a hardening
  torsion spring and an inertia), J = [[0, -1], [1, 0]], R = diag(0, d), G = [1, 0]^T: the port is the speed of
  the shaft's driven end, :math:`\dot q = u - \omega_L` (output: the spring torque :math:`\tau = \partial H_l/\partial q`).
* Coupled (feedback of the motor's torque port and the load's speed port: :math:`u_{torque} = -\tau`,
  :math:`u_{speed} = \omega`): x = (phi, p, q, p_L), the voltage the one input.

Reference: van der Schaft & Jeltsema, "Port-Hamiltonian Systems Theory: An Introductory Overview", 2014,
Ch. 2 (the DC motor) and Sec. 6 (interconnection).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..structure import PHSStructure
from ..validation import DEFAULT_DTYPE
from .known import KnownPHS

__all__ = ["MOTOR_LOAD_PARAMETERS", "load_structure", "motor", "motor_load", "motor_structure", "torsion_load"]

MOTOR_LOAD_PARAMETERS = {"L": 0.2, "Jr": 0.05, "K": 0.3, "Ra": 1.0, "b": 0.02, "k": 2.0, "k3": 5.0, "JL": 0.1, "d": 0.05}


def _motor_energy(x: Tensor) -> Tensor:
    P = MOTOR_LOAD_PARAMETERS
    return 0.5 * x[..., 0] ** 2 / P["L"] + 0.5 * x[..., 1] ** 2 / P["Jr"]


def _motor_gradient(x: Tensor) -> Tensor:
    P = MOTOR_LOAD_PARAMETERS
    return torch.stack([x[..., 0] / P["L"], x[..., 1] / P["Jr"]], -1)


def _load_energy(x: Tensor) -> Tensor:
    P = MOTOR_LOAD_PARAMETERS
    return 0.5 * P["k"] * x[..., 0] ** 2 + 0.25 * P["k3"] * x[..., 0] ** 4 + 0.5 * x[..., 1] ** 2 / P["JL"]


def _load_gradient(x: Tensor) -> Tensor:
    P = MOTOR_LOAD_PARAMETERS
    q = x[..., 0]
    return torch.stack([P["k"] * q + P["k3"] * q**3, x[..., 1] / P["JL"]], -1)


def motor_structure() -> PHSStructure:
    P = MOTOR_LOAD_PARAMETERS
    return PHSStructure(2, J=[[0.0, -P["K"]], [P["K"], 0.0]], R=torch.diag(torch.tensor([P["Ra"], P["b"]], dtype=DEFAULT_DTYPE)),
                        G=torch.eye(2, dtype=DEFAULT_DTYPE))


def load_structure() -> PHSStructure:
    P = MOTOR_LOAD_PARAMETERS
    return PHSStructure(2, J=[[0.0, -1.0], [1.0, 0.0]], R=torch.diag(torch.tensor([0.0, P["d"]], dtype=DEFAULT_DTYPE)),
                        G=[[1.0], [0.0]])


def motor() -> KnownPHS:
    """The DC motor (n = 2, m = 2: voltage, rotor torque)."""
    return KnownPHS(_motor_energy, motor_structure(), _motor_gradient)


def torsion_load() -> KnownPHS:
    """The torsional load (n = 2, m = 1: the shaft end's speed)."""
    return KnownPHS(_load_energy, load_structure(), _load_gradient)


def motor_load() -> KnownPHS:
    """The motor driving the load, written out (n = 4, m = 1: the voltage)."""
    P = MOTOR_LOAD_PARAMETERS
    J = torch.zeros(4, 4, dtype=DEFAULT_DTYPE)
    J[0, 1], J[1, 0] = -P["K"], P["K"]
    J[2, 3], J[3, 2] = -1.0, 1.0
    J[1, 2], J[2, 1] = -1.0, 1.0  # the shaft: the rotor feels -tau, the twist grows with omega
    R = torch.diag(torch.tensor([P["Ra"], P["b"], 0.0, P["d"]], dtype=DEFAULT_DTYPE))
    G = torch.tensor([[1.0], [0.0], [0.0], [0.0]], dtype=DEFAULT_DTYPE)

    def energy(x: Tensor) -> Tensor:
        return _motor_energy(x[..., :2]) + _load_energy(x[..., 2:])

    def gradient(x: Tensor) -> Tensor:
        return torch.cat([_motor_gradient(x[..., :2]), _load_gradient(x[..., 2:])], -1)

    return KnownPHS(energy, PHSStructure(4, J=J, R=R, G=G), gradient)
