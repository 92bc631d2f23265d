"""Power-preserving interconnection of port-Hamiltonian parts.

The composite of known systems against the hand-written coupled system (feedback and junctions), the skew J and
PSD R of composites of sampled parts, the energy balance of sampled composite trajectories, learned parts in the
data's units against their model's predictions, parts of one fitted model sharing their draws (Monte Carlo
coverage on Hamiltonians drawn from the GP prior), and the errors for bad ports.
"""

from __future__ import annotations

import copy

import pytest
import torch

from phs_torch import (
    Composite,
    ExactPHSModel,
    KnownPart,
    LearnedPart,
    PHSStructure,
    Standardisation,
    energy_balance,
    feedback,
    junction,
    sample_rollout,
)
from phs_torch.systems import KnownPHS

DT = torch.float64
L_IND, J_ROT, K_MOT, R_A, B_ROT = 0.2, 0.05, 0.3, 1.0, 0.02  # DC motor
K_S, K3_S, J_LOAD, D_LOAD = 2.0, 5.0, 0.1, 0.05  # load: hardening torsion spring + inertia


def motor_part(name: str = "motor") -> KnownPart:
    """x = (phi, p): H = phi^2/2L + p^2/2J, gyrator K, R = diag(R_a, b), ports voltage (phi) and shaft (torque on p)."""
    structure = PHSStructure(2, J=[[0.0, -K_MOT], [K_MOT, 0.0]], R=torch.diag(torch.tensor([R_A, B_ROT], dtype=DT)),
                             G=torch.eye(2, dtype=DT))
    return KnownPart(name, lambda x: 0.5 * x[..., 0] ** 2 / L_IND + 0.5 * x[..., 1] ** 2 / J_ROT, structure,
                     ports=["voltage", "shaft"])


def load_hamiltonian(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * K_S * x[..., 0] ** 2 + 0.25 * K3_S * x[..., 0] ** 4 + 0.5 * x[..., 1] ** 2 / J_LOAD


def load_structure() -> PHSStructure:
    """x = (q, p_L): q the shaft twist driven by the velocity port (y = spring torque), p_L the load momentum."""
    return PHSStructure(2, J=[[0.0, -1.0], [1.0, 0.0]], R=torch.diag(torch.tensor([0.0, D_LOAD], dtype=DT)),
                        G=[[1.0], [0.0]])


def coupled_by_hand(x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """The motor driving the load through the shaft, written out: (phi, p, q, p_L) and the voltage v."""
    phi, p, q, pL = x.unbind(-1)
    i, w, tau, wL = phi / L_IND, p / J_ROT, K_S * q + K3_S * q**3, pL / J_LOAD
    return torch.stack([-K_MOT * w - R_A * i + v, K_MOT * i - B_ROT * w - tau, w - wL, tau - D_LOAD * wL], -1)


def random_states(shape: tuple[int, ...], seed: int = 0) -> torch.Tensor:
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=DT)


def test_feedback_of_known_parts_is_the_hand_written_system():
    plant = Composite([motor_part(), KnownPart("load", load_hamiltonian, load_structure(), ports=["drive"])],
                      [feedback("motor.shaft", "load.drive")])
    assert plant.ports == {"motor.voltage": 1} and plant.n == 4
    samples = plant.sample(3)
    x = random_states((3, 7, 4))
    v = random_states((3, 7, 1), 1)
    f = samples.drift(x) + samples.input_term(x, v)
    assert torch.allclose(f, coupled_by_hand(x, v[..., 0]), rtol=0, atol=1e-12)
    field = samples.vector_field(lambda t: torch.sin(t).reshape(1))
    t = torch.tensor(0.7, dtype=DT)
    assert torch.allclose(field(t, x), coupled_by_hand(x, torch.sin(t).expand(3, 7)), rtol=0, atol=1e-12)
    H = motor_part().system.hamiltonian(x[..., :2]) + load_hamiltonian(x[..., 2:])
    assert torch.allclose(samples.evaluate(x), H, rtol=0, atol=1e-12)
    # the composite's output is the motor current, conjugate to the voltage
    assert torch.allclose(samples.outputs(x)[..., 0], x[..., 0] / L_IND, rtol=0, atol=1e-12)


def test_junctions_are_the_hand_written_series_and_parallel_connections():
    # two motors in parallel on one voltage source: both see v, the source delivers the sum of their currents
    parallel = Composite([motor_part("a"), motor_part("b")], [junction("a.voltage", "b.voltage", name="v")])
    assert list(parallel.ports) == ["a.shaft", "b.shaft", "v"]
    samples = parallel.sample(1)
    x = random_states((1, 5, 4))
    u = torch.cat([torch.zeros(1, 5, 2, dtype=DT), random_states((1, 5, 1), 2)], -1)
    f = samples.drift(x) + samples.input_term(x, u)
    one = motor_part().system
    by_hand = torch.cat([one.derivative(x[..., :2], torch.cat([u[..., 2:], u[..., :1]], -1)),
                         one.derivative(x[..., 2:], torch.cat([u[..., 2:], u[..., 1:2]], -1))], -1)
    assert torch.allclose(f, by_hand, rtol=0, atol=1e-12)
    assert torch.allclose(samples.outputs(x)[..., 2], (x[..., 0] + x[..., 2]) / L_IND, rtol=0, atol=1e-12)
    # a driven junction: the load's spring torque drives both shafts (u = tau), the twist rate is minus the sum
    # of the (signed) shaft speeds
    driven = Composite([motor_part("a"), motor_part("b"), KnownPart("load", load_hamiltonian, load_structure(),
                                                                    ports=["drive"])],
                       [junction("a.shaft", "b.shaft", driver="load.drive", signs=[1, -1])])
    s = driven.sample(1)
    x = random_states((1, 4, 6), 3)
    f = s.drift(x)
    tau = K_S * x[..., 4] + K3_S * x[..., 4] ** 3
    wa, wb = x[..., 1] / J_ROT, x[..., 3] / J_ROT
    zero = torch.zeros_like(tau)
    assert torch.allclose(f[..., :2], one.derivative(x[..., :2], torch.stack([zero, tau], -1)), atol=1e-12, rtol=0)
    assert torch.allclose(f[..., 2:4], one.derivative(x[..., 2:4], torch.stack([zero, -tau], -1)), atol=1e-12, rtol=0)
    load = KnownPHS(load_hamiltonian, load_structure())
    assert torch.allclose(f[..., 4:], load.derivative(x[..., 4:], (-(wa - wb)).unsqueeze(-1)), atol=1e-12, rtol=0)


def learned_load(seed: int = 0, N: int = 40) -> ExactPHSModel:
    """An exact GP-PHS of the load on exact derivatives at random states, in standardised units (a transform with
    non-trivial scales), hyperparameters set (no fit)."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(N, 2, generator=gen, dtype=DT) * torch.tensor([0.3, 0.2], dtype=DT)
    u = 0.5 * torch.randn(N, 1, generator=gen, dtype=DT)
    system = KnownPHS(load_hamiltonian, load_structure())
    dx = system.derivative(x, u)
    tf = Standardisation(x.mean(0), x.std(0), 0.3, 0.05)
    from phs_torch.structure.standardised import StandardisedStructure

    structure = StandardisedStructure(load_structure(), tf)
    model = ExactPHSModel(tf.states(x), tf.derivatives(dx), structure, u, noise=torch.full((N, 2), 1e-4, dtype=DT))
    model.transform = tf
    base = model.covar_module.base_kernel
    base.outputscale = torch.tensor(2.0, dtype=DT)
    base.base_kernel.lengthscale = torch.tensor([1.5, 1.5], dtype=DT)
    return model.eval()


def composite_with_learned_load() -> Composite:
    return Composite([motor_part(), LearnedPart("load", learned_load(), ports=["drive"], structure_posterior=None)],
                     [feedback("motor.shaft", "load.drive")])


def test_learned_part_in_data_units_and_structure_of_the_composite():
    plant = composite_with_learned_load()
    samples = plant.sample(8, seed=0, num_features=256)
    x = random_states((8, 6, 4), 4) * 0.3
    J, R = samples.matrices(x)
    assert J.shape == (8, 6, 4, 4) and R.shape == (8, 6, 4, 4)
    assert float((J + J.transpose(-1, -2)).abs().max()) < 1e-12
    assert float(torch.linalg.eigvalsh(0.5 * (R + R.transpose(-1, -2))).min()) > -1e-12
    # the learned part's sample gradients, G and J in the data's units: its sample drift with the motor's shaft speed
    # as the drive equals the model's own sample vector field
    load_samples = samples.parts[1]
    xl = x[..., 2:]
    w = (x[..., 1] / J_ROT).unsqueeze(-1)
    want = load_samples.vector_field(lambda t: w)(torch.tensor(0.0, dtype=DT), xl)
    got = (samples.drift(x) + samples.input_term(x, torch.zeros(8, 6, 1, dtype=DT)))[..., 2:]
    assert torch.allclose(got, want, rtol=1e-10, atol=1e-10)
    # the mean over many samples of the learned gradient approaches the model's posterior mean
    many = plant.sample(256, seed=1, num_features=512).parts[1]
    xs = random_states((5, 2), 5) * 0.2
    mean = many.gradient(xs.expand(256, 5, 2)).mean(0)
    model = plant.parts[1].model
    assert torch.allclose(mean, model.predict_gradient(xs), rtol=0.1, atol=0.1 * float(model.predict_gradient(xs).abs().max()))


def test_constant_structure_is_assembled_once_like_the_per_state_assembly():
    # every part constant (a learned load of a constant structure, a known motor): J_s, R_s, G_s B assembled once and
    # broadcast equal the per-state assembly of the parts' matrices, and an in-place change of a buffer reassembles
    samples = composite_with_learned_load().sample(4, seed=0, num_features=64)
    assert samples.constant_structure
    per_state = copy.deepcopy(samples)
    per_state.constant_structure = False
    x = random_states((4, 5, 4), 7) * 0.3
    for got, want in zip((*samples.matrices(x), samples.input_matrix(x)), (*per_state.matrices(x), per_state.input_matrix(x))):
        assert got.shape == want.shape and torch.allclose(got, want, rtol=0, atol=1e-14)
    assert samples.input_matrix(x).shape == (4, 5, 4, 1) and samples.matrices(x[:, 0])[0].shape == (4, 4, 4)
    samples.coupling.mul_(2.0)
    per_state.coupling.mul_(2.0)
    assert torch.allclose(samples.matrices(x)[0], per_state.matrices(x)[0], rtol=0, atol=1e-14)


def test_parts_of_one_fitted_model_share_their_draws():
    # two loads identified once are one unknown system (H_a = H_b): sample s of both is the same H_s, so the variance
    # of their summed energy is 4 (not 2) times one copy's; another fitted model (a copy) is drawn independently
    model = learned_load()
    parts = [LearnedPart(name, m, structure_posterior=None) for name, m in (("a", model), ("b", model), ("c", copy.deepcopy(model)))]
    samples = Composite(parts).sample(256, seed=0, num_features=256)
    x = (random_states((4, 2), 6) * 0.3).expand(256, 4, 2)
    ga, gb, gc = (samples.parts[k].gradient(x) for k in range(3))
    assert torch.equal(ga, gb) and not torch.allclose(ga, gc)
    H = [samples.parts[k].evaluate(x) - samples.parts[k].evaluate(torch.zeros_like(x)) for k in range(3)]
    assert torch.allclose((H[0] + H[1]).var(0), 4 * H[0].var(0), rtol=1e-10, atol=0)
    ratio = (H[0] + H[2]).var(0) / (H[0].var(0) + H[2].var(0))  # independent: variances add (256 samples: +-0.2)
    assert bool(((ratio > 0.6) & (ratio < 1.4)).all())
    assert torch.allclose(samples.evaluate(torch.cat([x, x, x], -1)), H[0].new_zeros(()) + sum(
        samples.parts[k].evaluate(x) for k in range(3)), rtol=1e-12, atol=1e-12)


def test_bands_of_twin_parts_are_calibrated_on_prior_truths():
    # Monte Carlo against an independent truth: H drawn from the GP prior, derivative data with the model's noise,
    # the exact posterior; two copies of that one unknown system, coupled by feedback. The composite's band of the
    # total energy H(x_a) + H(x_b) - 2 H(0) at x_a = x_b covers the truth at the nominal level with shared draws,
    # and under-covers with independent ones (their errors would average out: a band sqrt 2 too narrow)
    from phs_torch.bands import quantiles
    from phs_torch.sampling.fourier import FourierPrior

    structure = PHSStructure(2, J=[[0.0, 1.0], [-1.0, 0.0]], R=torch.diag(torch.tensor([0.0, 0.2], dtype=DT)),
                             G=[[0.0], [1.0]])
    A = structure.skew() - structure.dissipation()
    sf2, ell, sigma = torch.tensor(1.0, dtype=DT), 1.0, 0.3
    gen = torch.Generator().manual_seed(0)
    levels = torch.tensor([0.5, 0.8, 0.95], dtype=DT)
    hits = {"shared": [], "independent": []}
    for r in range(30):
        truth = FourierPrior.draw(1, 4096, "random", sf2, torch.full((2,), 1 / ell**2, dtype=DT), gen)
        X = 3 * torch.rand(12, 2, generator=gen, dtype=DT) - 1.5
        dx = (A @ truth.gradients_at(X)[0].unsqueeze(-1)).squeeze(-1) + sigma * torch.randn(12, 2, generator=gen, dtype=DT)
        model = ExactPHSModel(X, dx, copy.deepcopy(structure), noise=torch.full((12, 2), sigma**2, dtype=DT), learn_additional_noise=False)
        model.covar_module.base_kernel.outputscale = sf2
        model.covar_module.base_kernel.base_kernel.lengthscale = torch.tensor([ell, ell], dtype=DT)
        x = 3 * torch.rand(8, 2, generator=gen, dtype=DT) - 1.5
        origin = torch.zeros(1, 2, dtype=DT)
        want = 2 * (truth.shared(x)[:, 0] - truth.shared(origin)[:, 0])  # (8,)
        for rule, other in (("shared", model), ("independent", copy.deepcopy(model))):
            plant = Composite([LearnedPart("a", model, structure_posterior=None), LearnedPart("b", other, structure_posterior=None)],
                              [feedback("a.u0", "b.u0")])
            samples = plant.sample(64, seed=r, num_features=1024)
            both = torch.cat([x, x], -1).expand(64, 8, 4)
            got = samples.evaluate(both) - samples.evaluate(torch.zeros_like(both))  # (64, 8)
            q = quantiles(got, torch.cat([(1 - levels) / 2, (1 + levels) / 2]), dim=0)
            hits[rule].append((want >= q[:3]) & (want <= q[3:]))  # (3, 8)
    shared = torch.stack(hits["shared"]).to(DT).mean((0, 2))
    independent = torch.stack(hits["independent"]).to(DT).mean((0, 2))
    assert torch.allclose(shared, levels, atol=0.07), (shared, independent)  # 240 correlated points: MC error ~0.03
    assert bool((independent < shared - 0.05).all()), (shared, independent)  # (Gaussian: 0.37 / 0.64 / 0.83)


def test_energy_balance_along_sampled_composite_trajectories():
    plant = composite_with_learned_load()
    samples = plant.sample(4, seed=0, num_features=256)
    x0 = torch.tensor([[0.0, 0.0, 0.1, 0.0], [0.1, -0.05, 0.0, 0.02]], dtype=DT)
    t = torch.linspace(0, 1, 11, dtype=DT)
    voltage = lambda t: (0.5 * torch.sin(3 * t)).reshape(1)  # noqa: E731
    residual = energy_balance(samples, x0, t, voltage)
    assert residual.shape == (11, 4, 2)
    bands = sample_rollout(samples, x0, t, voltage, energy="evaluate")
    scale = float(bands.energy.abs().max())
    assert scale > 0 and float(residual.abs().max()) < 1e-6 * scale
    # a wrong J (not skew) breaks the balance: the check can fail
    samples.coupling.mul_(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.5], [0.0, 1.0, 1.0]], dtype=DT))
    assert float(energy_balance(samples, x0, t, voltage, rtol=1e-6, atol=1e-8).abs().max()) > 1e-3 * scale


def test_sampled_composite_bands_cover_a_known_composite():
    # a composite of known parts only: every sample is the truth, the bands collapse onto the true trajectory
    plant = Composite([motor_part(), KnownPart("load", load_hamiltonian, load_structure(), ports=["drive"])],
                      [feedback("motor.shaft", "load.drive")])
    t = torch.linspace(0, 1, 11, dtype=DT)
    x0 = torch.tensor([0.0, 0.0, 0.05, 0.0], dtype=DT)
    bands = sample_rollout(plant.sample(4), x0, t, lambda t: torch.ones(1, dtype=DT), rtol=1e-10, atol=1e-12)
    from phs_torch.dynamics import rollout

    truth = rollout(lambda t, x: coupled_by_hand(x, torch.ones((), dtype=DT)), x0, t, rtol=1e-10, atol=1e-12)
    assert torch.allclose(bands.mean[:, 0], truth, atol=1e-8, rtol=0)


def test_bad_ports_are_named():
    motor = motor_part()
    load = KnownPart("load", load_hamiltonian, load_structure(), ports=["drive"])
    with pytest.raises(ValueError, match=r"unknown port 'motor\.torque'.*motor\.shaft"):
        Composite([motor, load], [feedback("motor.torque", "load.drive")])
    with pytest.raises(ValueError, match=r"part 'motor'.*3 input\(s\).*m = 2"):
        KnownPart("motor", motor.system.hamiltonian, motor.system.structure, ports=["voltage", "shaft", "extra"])
    wide = KnownPart("pair", lambda x: 0.5 * (x**2).sum(-1), PHSStructure(2, G=torch.eye(2, dtype=DT)), ports={"force": 2})
    with pytest.raises(ValueError, match=r"different widths.*'motor\.shaft': 1.*'pair\.force': 2"):
        Composite([motor, wide], [feedback("motor.shaft", "pair.force")])
    with pytest.raises(ValueError, match=r"port 'load\.drive' is used by connections\[0\] and connections\[1\]"):
        Composite([motor, load], [feedback("motor.shaft", "load.drive"), feedback("motor.voltage", "load.drive")])
    with pytest.raises(ValueError, match="two parts are named 'motor'"):
        Composite([motor, motor_part()])
    with pytest.raises(ValueError, match=r"'part\.port'"):
        feedback("shaft", "load.drive")
    with pytest.raises(ValueError, match=r"`x0` must have shape \(B, 4\)"):
        energy_balance(Composite([motor, load], [feedback("motor.shaft", "load.drive")]).sample(2), [0.0, 1.0],
                       torch.linspace(0, 1, 3, dtype=DT))


def test_compose_command_simulates_the_config(tmp_path):
    import numpy as np
    import yaml

    from phs_torch.cli.compose import main as compose
    from phs_torch.errors import ConfigError
    from phs_torch.systems.motor_load import motor_load

    spec = {"parts": [{"name": "motor", "known": "phs_torch.systems.motor_load:motor", "ports": ["voltage", "shaft"]},
                      {"name": "load", "known": "phs_torch.systems.motor_load:torsion_load", "ports": ["drive"]}],
            "connections": [{"feedback": ["motor.shaft", "load.drive"]}],
            "input": {"multisine": [{"amplitudes": [1.0], "frequencies": [2.0]}]},
            "times": {"end": 1.0, "step": 0.1}, "x0": [0.0, 0.1, 0.0, 0.0], "num_samples": 2}
    config = tmp_path / "c.yaml"
    config.write_text(yaml.safe_dump(spec))
    out = compose(["--config", str(config), "--out", str(tmp_path / "o.npz")])
    with np.load(out) as data:
        t, mean = torch.as_tensor(data["t"]), torch.as_tensor(data["mean"])
        assert list(data["ports"]) == ["motor.voltage"] and float(data["energy_residual"]) < 1e-5
    truth = motor_load().simulate(torch.tensor(spec["x0"], dtype=DT), t, lambda s: torch.sin(2 * s).reshape(1))
    assert torch.allclose(mean, truth, atol=1e-5, rtol=0)
    spec["connections"] = [{"feedback": ["motor.shaft", "load.speed"]}]
    config.write_text(yaml.safe_dump(spec))
    with pytest.raises(ValueError, match=r"unknown port 'load\.speed'"):
        compose(["--config", str(config)])
    spec["x0"] = [0.0]
    spec["connections"] = [{"feedback": ["motor.shaft", "load.drive"]}]
    config.write_text(yaml.safe_dump(spec))
    with pytest.raises(ConfigError, match=r"`x0` must hold n = 4 numbers"):
        compose(["--config", str(config)])
