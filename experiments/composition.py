"""Learn the parts, predict the whole: a DC motor and a torsional load learned separately from their own data,
coupled by feedback (the motor's rotor torque port to the load's shaft-speed port) and driven by a voltage never
seen together; against a model learned directly on coupled data and against the true coupled system.

Each part is identified (:func:`phs_torch.identify`, structure known, H learned, the recipe's defaults) from one
noisy trajectory of its own bench experiment, multisines in the drive's band (0.5-5 rad/s) that keep the part in its range of operation: the
motor under a voltage and a dynamometer torque, the load under a prescribed shaft speed whose components lie below
the load's bench resonance (the load against a speed-controlled drive, sqrt(k / J_L) = 4.5 rad/s with a quality
factor of 9, where a component would swing the twist to three times its range in operation; coupled to the motor,
whose inertia moves with the load's, the shaft's resonance lies at 7.7 rad/s, above the band). The direct model is
identified from one coupled trajectory of the same length under another voltage, with the same recipe. The test:
three initial states under a third voltage, 64 posterior samples each; the bands' coverage of the true coupled
trajectories at 50/80/90/95 %, over all points and over the points inside the region the model's data cover
(every part's true state within ``DEFAULT_WARN_DISTANCE`` training-state stds of its nearest training state).
A grey-box variant of the load (known linear spring and inertia as the GP's prior mean, the GP learns the
hardening residual) is composed as well, and, for the causes of the load's error: the load from a bench with a
component at 4.9 rad/s (at its resonance), and every model identified with a polynomial basis of degree 4 in H
(``basis_degree=4``: the energies of an inductor, inertias and a hardening spring are polynomials). Where the composite's band width comes from: the composite with one
learned part at a time (the other known), each learned part alone on held-out trajectories of its own experiment,
and each part's time-GP noise std against the noise its data were given. The rollout cost (CPU seconds, one
thread) of the composite's samples against the direct model's (n = 4 both), adaptive and with a fixed step (the same
vector-field evaluations).

    python experiments/composition.py --json composition.json      # ~10 min on 1 thread
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import torch

from phs_torch import Composite, KnownPart, LearnedPart, TrajectoryBands, energy_balance, feedback, identify, sample_rollout
from phs_torch.bands import DEFAULT_LEVELS, DEFAULT_WARN_DISTANCE, sample_identified
from phs_torch.systems import simulate
from phs_torch.systems.motor_load import MOTOR_LOAD_PARAMETERS, load_structure, motor, motor_load, motor_structure, torsion_load
from phs_torch.systems.suite.base import multisine

D64 = torch.float64
DT, T_TRAIN, T_TEST, NOISE = 0.04, 20.0, 10.0, 0.01  # sampling step, lengths, noise (fraction of each state's std)
NUM_SAMPLES = 64
BASIS = {"basis_degree": 4}  # identify() options of the variant with a polynomial basis in H (parts and direct)


def stacked(*signals):
    """Several one-channel signals as one ``t -> (m,)`` signal."""
    return lambda t: torch.cat([s(t) for s in signals])


def noisy(system, x0, t, u, seed):
    """A trajectory of ``system`` with i.i.d. noise of NOISE times each component's std: (x, x_true, u)."""
    traj = simulate(system, x0, t, u)
    gen = torch.Generator().manual_seed(seed)
    x = traj.x_true + NOISE * traj.x_true.std(0) * torch.randn(traj.x_true.shape, generator=gen, dtype=D64)
    return x, traj.x_true, traj.u


def quiet_identify(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return identify(*args, **kwargs)


def metrics(bands: TrajectoryBands, truth: torch.Tensor, inside: torch.Tensor) -> dict:
    """RMSE of the band mean, coverage at every level over all points and over the (time, initial state) points
    ``inside (T, B)`` the data's region, and the mean width of the 95 % band in stds of the true trajectories."""
    err = bands.mean - truth
    low95, up95 = bands.band(0.95)
    lower, upper = bands.lower, bands.upper  # (L, T, B, n)
    hit = (truth >= lower) & (truth <= upper)
    cov = {str(level): float(hit[i].to(D64).mean()) for i, level in enumerate(bands.levels)}
    cov_in = {str(level): float(hit[i][inside].to(D64).mean()) for i, level in enumerate(bands.levels)}
    return {"traj_rmse": float(err.pow(2).mean().sqrt()),
            "traj_nrmse": float((err.pow(2).mean((0, 1)).sqrt() / truth.std((0, 1))).mean()),
            "cov": cov_in, "cov_all": cov, "fraction_inside": float(inside.to(D64).mean()),
            "width_95": float(((up95 - low95).mean((0, 1)) / truth.std((0, 1))).mean())}


def inside_region(truth: torch.Tensor, models_slices) -> torch.Tensor:
    """``(T, B)``: every part's true state within ``DEFAULT_WARN_DISTANCE`` training-state stds of its model's nearest
    training state (``models_slices``: (model, the part's slice of the state))."""
    ok = torch.ones(truth.shape[:2], dtype=torch.bool)
    for model, sl in models_slices:
        ok &= model.training_distance(truth[..., sl].reshape(-1, sl.stop - sl.start)).reshape(truth.shape[:2]) \
            <= DEFAULT_WARN_DISTANCE
    return ok


def part_alone(ident, system, x0, t, u) -> dict:
    """A learned part's bands on its own held-out trajectories (its own experiment under another input), and its
    time-GP's noise std (the error model's scale) against the noise the data were given."""
    truth = system.simulate(x0, t, u)
    bands = sample_rollout(LearnedPart("part", ident).samples(NUM_SAMPLES, seed=0), x0, t, u, energy=None,
                           rtol=1e-6, atol=1e-8)
    noise = ident.estimate.hyperparameters[0]["noise"].sqrt()
    given = NOISE * ident.estimate.x_smooth.std(0)
    return metrics(bands, truth, inside_region(truth, [(ident.model, slice(0, truth.shape[-1]))])) | {
        "time_gp_noise_std": noise.tolist(), "time_gp_noise_over_given": (noise / given).tolist()}


def data_region(ident, part_truth: torch.Tensor) -> dict:
    """Where a part's data lie against the states the coupled test visits ``part_truth (T, B, n_i)``: the largest
    |state| of each (per component) and the fraction of the part's training states inside the box of the test's."""
    train = ident.estimate.x_smooth
    box = part_truth.reshape(-1, train.shape[-1]).abs().amax(0)
    return {"train_max_abs": train.abs().amax(0).tolist(), "coupled_test_max_abs": box.tolist(),
            "train_fraction_in_test_box": float((train.abs() <= box).all(-1).to(D64).mean())}


def timed_rollout(samples, x0, t, u, repeats: int = 3, **solver) -> tuple[TrajectoryBands, float]:
    """The bands of ``samples`` and the best of ``repeats`` CPU times of their rollout (the process's CPU time on one
    thread: on a shared machine the wall time measures the other processes too; ``solver``: the ``sample_rollout``
    solver arguments; default dopri5 at rtol 1e-5, atol 1e-7)."""
    solver = solver or {"rtol": 1e-5, "atol": 1e-7}
    best = float("inf")
    for _ in range(repeats):
        began = time.process_time()
        bands = sample_rollout(samples, x0, t, u, energy=None, **solver)
        best = min(best, time.process_time() - began)
    return bands, best


def print_table(out: dict) -> None:
    """The case study's table (docs/composition.md) and the diagnostics, from the figures ``out``."""
    sources = out["composed_one_learned_part"]
    rows = [("(a) parts learned separately, composed", out["composed"]),
            ("(a') same, grey-box load (known linear spring and inertia, the GP learns the hardening)",
             out["composed_grey_box"]),
            ("(b) learned on coupled data", out["direct"]),
            ("(c) the truth (true parts composed)", out["truth"]),
            ("(a) with the load's bench at its resonance (a 4.9 rad/s component instead of 3.6)",
             out["composed_resonant_load_bench"]),
            ("(a) with a polynomial basis in H (`basis_degree=4`)", out["composed_basis"]),
            ("(b) with a polynomial basis in H (`basis_degree=4`)", out["direct_basis"]),
            ("(a) with the motor learned, the load known", sources["motor"]),
            ("(a) with the load learned, the motor known", sources["load"])]
    rows += [(f"the {p['name']} alone, its own experiment under another input", p) for p in out["parts"] if "cov" in p]
    print("\n| model | traj RMSE | nRMSE | " + " | ".join(f"cov {float(k):.0%}" for k in out["composed"]["cov"])
          + " | 95 % width | inside |")
    print("|---|---|---|" + "---|" * len(out["composed"]["cov"]) + "---|---|")
    for name, r in rows:
        if "cov" not in r:  # the truth: its error alone
            print(f"| {name} | {r['traj_rmse']:.1e} | |" + " |" * len(out["composed"]["cov"]) + " | |")
            continue
        print(f"| {name} | {r['traj_rmse']:.4f} | {r['traj_nrmse']:.3f} | "
              + " | ".join(f"{v:.3f}" for v in r["cov"].values()) + f" | {r['width_95']:.3f} | {r['fraction_inside']:.2f} |")
    for p in out["parts"]:
        if "time_gp_noise_std" in p:
            print(f"{p['name']}: time-GP noise std / the data's noise std = "
                  + ", ".join(f"{v:.1f}" for v in p["time_gp_noise_over_given"]))
    for p in out["parts"]:
        if "train_fraction_in_test_box" in p:
            print(f"{p['name']}: largest |state| in its data " + ", ".join(f"{v:.2f}" for v in p["train_max_abs"])
                  + ", in the coupled test " + ", ".join(f"{v:.2f}" for v in p["coupled_test_max_abs"])
                  + f"; its data inside the test's box: {p['train_fraction_in_test_box']:.2f}")
    seconds = out["rollout_seconds"]
    print(f"composed / direct traj RMSE: {out['composed']['traj_rmse'] / out['direct']['traj_rmse']:.2f}")
    print(f"rollout of {seconds['num_samples']} samples, composite / direct: {seconds['ratio']:.2f} (dopri5), "
          f"{seconds['fixed_step']['ratio']:.2f} (rk4, the same evaluations)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures to this JSON file")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    t_train = torch.arange(0, T_TRAIN + 1e-9, DT, dtype=D64)
    t_test = torch.arange(0, T_TEST + 1e-9, DT, dtype=D64)
    zero2, zero4 = torch.zeros(2, dtype=D64), torch.zeros(4, dtype=D64)

    # the parts' own experiments
    motor_u = stacked(multisine([2.0, 1.5, 1.0], [0.6, 2.1, 4.7], [0.0, 1.0, 2.0]),
                      multisine([0.5, 0.3, 0.2], [0.9, 2.9, 5.3], [0.5, 0.0, 1.5]))
    load_u = stacked(multisine([2.5, 1.8, 1.2], [0.8, 2.5, 3.6], [0.0, 2.0, 1.0]))  # below the bench resonance
    resonant_load_u = stacked(multisine([2.5, 1.8, 1.2], [0.8, 2.5, 4.9], [0.0, 2.0, 1.0]))  # a component at it
    xm, _, um = noisy(motor(), zero2, t_train, motor_u, args.seed)
    xl, _, ul = noisy(torsion_load(), zero2, t_train, load_u, args.seed + 1)
    xr, _, ur = noisy(torsion_load(), zero2, t_train, resonant_load_u, args.seed + 1)
    parts = {}
    began = time.perf_counter()
    ident_motor = quiet_identify(t_train, xm, motor_structure(), um)
    parts["motor"] = {"n": 2, "ports": ["voltage", "shaft"], "points": len(t_train), "seconds": time.perf_counter() - began}
    began = time.perf_counter()
    ident_load = quiet_identify(t_train, xl, load_structure(), ul)
    parts["load"] = {"n": 2, "ports": ["drive"], "points": len(t_train), "seconds": time.perf_counter() - began}
    # the causes: the load's bench at its resonance, and the H prior (a polynomial basis) on the same data
    resonant_load = quiet_identify(t_train, xr, load_structure(), ur)
    basis_motor = quiet_identify(t_train, xm, motor_structure(), um, **BASIS)
    basis_load = quiet_identify(t_train, xl, load_structure(), ul, **BASIS)
    P = MOTOR_LOAD_PARAMETERS  # grey-box load: the linear spring and the inertia known, the hardening learned

    def known_load_energy(x):
        return 0.5 * P["k"] * x[..., 0] ** 2 + 0.5 * x[..., 1] ** 2 / P["JL"]

    began = time.perf_counter()
    ident_grey = quiet_identify(t_train, xl, load_structure(), ul, hamiltonian_mean=known_load_energy)
    parts["load (grey-box)"] = {"n": 2, "ports": ["drive"], "points": len(t_train), "seconds": time.perf_counter() - began}

    # the direct model: one coupled trajectory of the same length under another voltage
    coupled_train_u = multisine([2.0, 1.5, 1.0], [0.5, 1.9, 4.3], [1.0, 0.0, 2.5])
    xc, _, uc = noisy(motor_load(), zero4, t_train, coupled_train_u, args.seed + 2)
    began = time.perf_counter()
    ident_direct = quiet_identify(t_train, xc, motor_load().structure, uc)
    direct_seconds = time.perf_counter() - began
    ident_direct_basis = quiet_identify(t_train, xc, motor_load().structure, uc, **BASIS)

    # the test: three initial states under a third voltage (the parts alone: their own experiments under other inputs)
    test_u = multisine([1.8, 1.2, 0.8], [0.7, 2.3, 3.9], [0.3, 1.2, 0.0])
    motor_test_u = stacked(test_u, multisine([0.4, 0.3, 0.2], [1.1, 2.6, 4.4], [0.0, 0.7, 1.1]))
    load_test_u = stacked(multisine([2.2, 1.5, 1.0], [0.6, 2.2, 3.3], [0.4, 1.0, 2.0]))  # (its bench's kind)
    x0 = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.2, 0.05, 0.1, -0.1], [-0.2, 0.1, -0.1, 0.1]], dtype=D64)
    truth = motor_load().simulate(x0, t_test, test_u)  # (T, B, 4)

    shaft = [feedback("motor.shaft", "load.drive")]
    Lmotor, Lload = LearnedPart("motor", ident_motor, ports=["voltage", "shaft"]), LearnedPart("load", ident_load, ports=["drive"])
    Kmotor = KnownPart("motor", system=motor(), ports=["voltage", "shaft"])
    Kload = KnownPart("load", system=torsion_load(), ports=["drive"])
    plant = Composite([Lmotor, Lload], shaft)
    grey = Composite([Lmotor, LearnedPart("load", ident_grey, ports=["drive"])], shaft)
    true_plant = Composite([Kmotor, Kload], shaft)

    composed_samples = plant.sample(NUM_SAMPLES, seed=args.seed)
    composed, t_composed = timed_rollout(composed_samples, x0, t_test, test_u)
    grey_bands, _ = timed_rollout(grey.sample(NUM_SAMPLES, seed=args.seed), x0, t_test, test_u)
    true_bands = sample_rollout(true_plant.sample(1), x0, t_test, test_u, energy=None, rtol=1e-10, atol=1e-12)
    began = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        direct_traj = sample_identified(ident_direct, x0, t_test, test_u, num_samples=NUM_SAMPLES, seed=args.seed)
        direct_basis_traj = sample_identified(ident_direct_basis, x0, t_test, test_u, num_samples=NUM_SAMPLES,
                                              seed=args.seed)
    direct = TrajectoryBands.from_trajectories(t_test, direct_traj, None, DEFAULT_LEVELS)
    direct_basis = TrajectoryBands.from_trajectories(t_test, direct_basis_traj, None, DEFAULT_LEVELS)
    # the cost of the direct model's rollout alone (its samples drawn once, as the composite's)
    from phs_torch.bands import band_structure_posterior
    from phs_torch.sampling import sample_hamiltonians

    direct_samples = sample_hamiltonians(ident_direct.model, NUM_SAMPLES, seed=args.seed,
                                         structure_posterior=band_structure_posterior(ident_direct.model, "auto",
                                                                                      ident_direct.structure_posterior))
    _, t_direct = timed_rollout(direct_samples, x0, t_test, test_u)
    # the same with a fixed step (the same vector-field evaluations for both): the cost of one evaluation
    fixed = {"method": "rk4", "options": {"step_size": DT / 2}}
    _, t_composed_fixed = timed_rollout(composed_samples, x0, t_test, test_u, **fixed)
    _, t_direct_fixed = timed_rollout(direct_samples, x0, t_test, test_u, **fixed)

    inside_composed = inside_region(truth, [(ident_motor.model, slice(0, 2)), (ident_load.model, slice(2, 4))])
    inside_direct = inside_region(truth, [(ident_direct.model, slice(0, 4))])
    causes, cause_samples = {}, {}
    for name, (im, il) in (("basis", (basis_motor, basis_load)), ("resonant_load_bench", (ident_motor, resonant_load))):
        cause_samples[name] = Composite([LearnedPart("motor", im, ports=["voltage", "shaft"]),
                                         LearnedPart("load", il, ports=["drive"])], shaft).sample(NUM_SAMPLES, seed=args.seed)
        bands_of, _ = timed_rollout(cause_samples[name], x0, t_test, test_u, repeats=1)
        causes[name] = metrics(bands_of, truth, inside_region(truth, [(im.model, slice(0, 2)), (il.model, slice(2, 4))]))

    # where the composite's band width comes from: one learned part at a time (the other known), and each learned
    # part alone on held-out trajectories of its own experiment
    sources = {}
    for name, parts_of in (("motor", [Lmotor, Kload]), ("load", [Kmotor, Lload])):
        bands_of, _ = timed_rollout(Composite(parts_of, shaft).sample(NUM_SAMPLES, seed=args.seed), x0, t_test, test_u,
                                    repeats=1)
        sources[name] = metrics(bands_of, truth, inside_composed)
    x0_part = torch.tensor([[0.0, 0.0], [0.1, 0.02], [-0.1, -0.02]], dtype=D64)
    parts["motor"] |= part_alone(ident_motor, motor(), x0_part, t_test, motor_test_u)
    parts["load"] |= part_alone(ident_load, torsion_load(), x0_part, t_test, load_test_u)
    parts["motor"] |= data_region(ident_motor, truth[..., :2])
    parts["load"] |= data_region(ident_load, truth[..., 2:])
    parts["load (bench at its resonance)"] = {"n": 2, "ports": ["drive"], "points": len(t_train)} | data_region(
        resonant_load, truth[..., 2:])
    balance = energy_balance(plant.sample(8, seed=args.seed), x0, t_test[:51], test_u)
    energy_scale = float(sample_rollout(plant.sample(8, seed=args.seed), x0, t_test[:51], test_u,
                                        energy="evaluate").energy.abs().max())
    out = {
        "composed": metrics(composed, truth, inside_composed),
        "composed_grey_box": metrics(grey_bands, truth, inside_composed),
        "composed_one_learned_part": sources,
        "composed_resonant_load_bench": causes["resonant_load_bench"],
        "composed_basis": causes["basis"],
        "direct": metrics(direct, truth, inside_direct) | {"seconds": direct_seconds, "points": len(t_train)},
        "direct_basis": metrics(direct_basis, truth, inside_region(truth, [(ident_direct_basis.model, slice(0, 4))])),
        "basis_options": BASIS,
        "truth": {"traj_rmse": float((true_bands.mean - truth).pow(2).mean().sqrt())},
        "parts": [{"name": name} | info for name, info in parts.items()],
        "rollout_seconds": {"composed": t_composed, "direct": t_direct, "ratio": t_composed / t_direct,
                            "fixed_step": {"composed": t_composed_fixed, "direct": t_direct_fixed,
                                           "ratio": t_composed_fixed / t_direct_fixed, "method": "rk4", "step": DT / 2},
                            "num_samples": NUM_SAMPLES, "initial_states": x0.shape[0], "times": len(t_test)},
        "energy_balance": {"max_abs_residual": float(balance.abs().max()), "energy_scale": energy_scale},
    }
    text = json.dumps(out, indent=2)
    print(text)
    print_table(out)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
