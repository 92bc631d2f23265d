r"""Known systems that the configs can simulate and evaluate against ("cases").

A case bundles a known port-Hamiltonian system, a generator of its training data (the arrays of a
trajectory file, see :mod:`phs_torch.lightning.datamodule`) and the evaluation protocol used by
:class:`~phs_torch.lightning.callbacks.KnownSystemMetrics`:

``magnet``
    the GP-PHS paper's magnet oscillator (DESIGN.md s. 9): one trajectory from x0 = [5, 0],
    u = 0.1 sin t, 0..50 s every 0.1 s (501 points), i.i.d. N(0, 0.15^2) noise. Evaluation: H on
    the grid [-4, 4]^2 step 0.1 (both centred on their grid mean), trajectory from [-3, 0] with
    u = 0 over 0..100 s step 0.01 (MSE over all steps and components), learned r vs 0.1.
``coupled_msd``
    two masses on a line, wall - spring(k1, hardening k3) - mass 1 - spring(k2) - mass 2, a
    damper on each mass and a force on each (n = 4, m = 2); state x = (q1, q2, p1, p2),

    .. math::
        H = \frac{p_1^2}{2 m_1} + \frac{p_2^2}{2 m_2} + \frac{k_1}{2} q_1^2 + \frac{k_3}{4} q_1^4
            + \frac{k_2}{2} (q_2 - q_1)^2,\quad
        J = \begin{pmatrix} 0 & I \\ -I & 0 \end{pmatrix},\quad R = \mathrm{diag}(0, 0, d_1, d_2),
        \quad G = \begin{pmatrix} 0 \\ I \end{pmatrix}.

    Training data: several trajectories from random initial states (a ``trajectory`` id column).
    Evaluation: H on random states in [-1.5, 1.5]^4 (centred), trajectory from
    [1, -0.5, 0, 0.5] with u = 0 over 0..30 s step 0.01, learned d1, d2 vs 0.1, 0.2.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .._validation import DEFAULT_DTYPE
from ..config import ConfigError
from ..structure import PHSStructure
from ..systems import KnownPHS, magnet_oscillator, magnet_training_data, simulate

__all__ = ["KnownCase", "CASES", "get_case", "coupled_msd", "coupled_msd_data", "magnet_data"]

# ---------------------------------------------------------------- magnet oscillator


def magnet_data(num_points: int = 501, noise_std: float = 0.15, seed: int = 0, t_end: float = 50.0) -> dict[str, np.ndarray]:
    """The paper's magnet training set as trajectory-file arrays ``t, x, u, x_true``."""
    d = magnet_training_data(num_points=num_points, noise_std=noise_std, seed=seed, t_end=t_end)
    return {"t": d.t.numpy(), "x": d.x.numpy(), "u": d.u.numpy(), "x_true": d.x_true.numpy()}


def _magnet_eval_points() -> Tensor:
    g = torch.linspace(-4.0, 4.0, 81, dtype=DEFAULT_DTYPE)
    X1, X2 = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([X1.reshape(-1), X2.reshape(-1)], -1)


def time_grid(t_end: float, dt: float, t_start: float = 0.0) -> Tensor:
    """``t_start, t_start + dt, ..., t_end`` (float64; t_end included when it is on the grid)."""
    if not dt > 0:
        raise ConfigError(f"dt: must be positive; got {dt}")
    if not t_end > t_start:
        raise ConfigError(f"t_end: must be larger than t_start = {t_start}; got {t_end}")
    steps = int(math.floor((t_end - t_start) / dt + 1e-9))
    return t_start + torch.arange(steps + 1, dtype=torch.float64) * dt


# ---------------------------------------------------------------- two coupled mass-spring-dampers

MSD_PARAMETERS = {"m1": 1.0, "m2": 1.5, "k1": 1.0, "k2": 0.5, "k3": 0.2, "d1": 0.1, "d2": 0.2}


def coupled_msd(d1: float = MSD_PARAMETERS["d1"], d2: float = MSD_PARAMETERS["d2"]) -> KnownPHS:
    """Two coupled mass-spring-dampers (n = 4, m = 2), state (q1, q2, p1, p2)."""
    P = MSD_PARAMETERS
    m1, m2, k1, k2, k3 = P["m1"], P["m2"], P["k1"], P["k2"], P["k3"]

    def hamiltonian(x: Tensor) -> Tensor:
        q1, q2, p1, p2 = x.unbind(-1)
        return p1**2 / (2 * m1) + p2**2 / (2 * m2) + 0.5 * k1 * q1**2 + 0.25 * k3 * q1**4 + 0.5 * k2 * (q2 - q1) ** 2

    def gradient(x: Tensor) -> Tensor:
        q1, q2, p1, p2 = x.unbind(-1)
        return torch.stack([k1 * q1 + k3 * q1**3 - k2 * (q2 - q1), k2 * (q2 - q1), p1 / m1, p2 / m2], -1)

    eye = torch.eye(2, dtype=DEFAULT_DTYPE)
    zero = torch.zeros(2, 2, dtype=DEFAULT_DTYPE)
    J = torch.cat([torch.cat([zero, eye], 1), torch.cat([-eye, zero], 1)], 0)
    R = torch.diag(torch.tensor([0.0, 0.0, d1, d2], dtype=DEFAULT_DTYPE))
    G = torch.cat([zero, eye], 0)
    return KnownPHS(hamiltonian, PHSStructure(4, J=J, R=R, G=G), gradient)


def _msd_input(t: Tensor) -> Tensor:
    t = torch.as_tensor(t, dtype=DEFAULT_DTYPE)
    return torch.stack([0.2 * torch.sin(0.7 * t), 0.2 * torch.cos(1.3 * t)]).reshape(2)


def coupled_msd_data(
    num_trajectories: int = 4,
    num_points: int = 101,
    t_end: float = 20.0,
    noise_std: float = 0.05,
    seed: int = 0,
    spread: float = 1.5,
) -> dict[str, np.ndarray]:
    """Noisy trajectories of :func:`coupled_msd` from uniform random initial states in
    ``[-spread, spread]^4`` under u = (0.2 sin 0.7t, 0.2 cos 1.3t): arrays
    ``t, x, u, x_true, trajectory`` (trajectories stacked)."""
    gen = torch.Generator().manual_seed(seed)
    system = coupled_msd()
    t = torch.linspace(0.0, t_end, num_points, dtype=DEFAULT_DTYPE)
    parts: dict[str, list[np.ndarray]] = {"t": [], "x": [], "u": [], "x_true": [], "trajectory": []}
    for k in range(num_trajectories):
        x0 = (2 * torch.rand(4, generator=gen, dtype=DEFAULT_DTYPE) - 1) * spread
        traj = simulate(system, x0, t, _msd_input, noise_std=0.0)
        noisy = traj.x_true + noise_std * torch.randn(traj.x_true.shape, generator=gen, dtype=DEFAULT_DTYPE)
        parts["t"].append(t.numpy())
        parts["x"].append(noisy.numpy())
        parts["u"].append(traj.u.numpy())
        parts["x_true"].append(traj.x_true.numpy())
        parts["trajectory"].append(np.full(num_points, k, dtype=np.int64))
    return {key: np.concatenate(value) for key, value in parts.items()}


def _msd_eval_points() -> Tensor:
    gen = torch.Generator().manual_seed(1234)
    return (2 * torch.rand(4000, 4, generator=gen, dtype=DEFAULT_DTYPE) - 1) * 1.5


# ---------------------------------------------------------------- registry


@dataclass(frozen=True)
class KnownCase:
    """A known system with its data generator and evaluation protocol.

    Attributes:
        name: the key used in configs (``data.source``, ``KnownSystemMetrics.system``).
        system: builds the true :class:`~phs_torch.systems.KnownPHS`.
        make_data: ``(**options) -> dict`` of trajectory-file arrays (``t, x, u, ...``).
        eval_points: states ``(P, n)`` where the centred H RMSE is measured.
        x0: initial state of the test trajectory (input u = 0).
        t_end, dt: its time grid ``0, dt, ..., t_end``.
        true_dissipation: the true diagonal of R, for reporting the learned one.
    """

    name: str
    system: Callable[[], KnownPHS]
    make_data: Callable[..., dict[str, np.ndarray]]
    eval_points: Callable[[], Tensor]
    x0: tuple[float, ...]
    t_end: float
    dt: float
    true_dissipation: tuple[float, ...]
    description: str = ""

    def test_times(self) -> Tensor:
        """The test trajectory's times ``0, dt, ..., t_end``."""
        return time_grid(self.t_end, self.dt)


CASES: dict[str, KnownCase] = {
    "magnet": KnownCase(
        name="magnet",
        system=magnet_oscillator,
        make_data=magnet_data,
        eval_points=_magnet_eval_points,
        x0=(-3.0, 0.0),
        t_end=100.0,
        dt=0.01,
        true_dissipation=(0.0, 0.1),
        description="magnet oscillator of the GP-PHS paper (n = 2, m = 1)",
    ),
    "coupled_msd": KnownCase(
        name="coupled_msd",
        system=coupled_msd,
        make_data=coupled_msd_data,
        eval_points=_msd_eval_points,
        x0=(1.0, -0.5, 0.0, 0.5),
        t_end=30.0,
        dt=0.01,
        true_dissipation=(0.0, 0.0, MSD_PARAMETERS["d1"], MSD_PARAMETERS["d2"]),
        description="two coupled mass-spring-dampers (n = 4, m = 2)",
    ),
}


def get_case(name: str, field_name: str = "source") -> KnownCase:
    """The registered case ``name``; a ``ValueError`` naming ``field_name`` otherwise."""
    if name not in CASES:
        raise ConfigError(f"{field_name}: unknown known system {name!r}; choose one of {sorted(CASES)}")
    return CASES[name]
