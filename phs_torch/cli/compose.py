"""``phs-torch compose``: simulate a composite port-Hamiltonian system from a YAML config, with bands.

Example::

    phs-torch compose --config configs/composite_motor_load.yaml --out motor_load.npz

The config names the parts, the connections, the input and the output times (``configs/composite_motor_load.yaml``,
docs/composition.md)::

    parts:
      - {name: motor, known: phs_torch.systems.motor_load:motor, ports: [voltage, shaft]}
      - {name: load, checkpoint: load.ckpt, ports: [drive]}         # from phs-torch fit or save_identification
    connections:
      - {feedback: [motor.shaft, load.drive]}                       # gain: 1.0 (a gyrator's ratio)
      - {junction: [a.voltage, b.voltage], name: v}                 # or driver: part.port; signs: [1, -1]
    input:                                                          # one entry per composite input, or file: u.npz
      multisine: [{amplitudes: [1.8, 1.2], frequencies: [0.7, 2.3], phases: [0.3, 1.2]}]
    times: {end: 10.0, step: 0.04}                                  # (an input file's t otherwise)
    x0: [0, 0, 0, 0]
    num_samples: 64
    seed: 0

``known`` names a function ``module:function`` returning a :class:`~phs_torch.systems.KnownPHS`; ``checkpoint``
a checkpoint of ``phs-torch fit`` or :func:`~phs_torch.save_identification` (one format, :func:`~phs_torch.lightning.load_phs_checkpoint`). The output ``.npz`` holds ``t (T,)``, ``mean``, ``lower``, ``upper`` (the 95 % band) ``(T, n)``,
``samples (T, S, n)``, ``state_names``, ``ports`` and ``energy_residual`` (the largest energy-balance residual of
the samples, :func:`~phs_torch.composition.energy_balance`).
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from ..bands import sample_rollout
from ..composition import Composite, KnownPart, LearnedPart, energy_balance, feedback, junction
from ..dynamics import RecordedInput, time_grid
from ..errors import ConfigError
from ..lightning import load_phs_checkpoint
from ..systems import KnownPHS
from .configs import resolve_config

__all__ = ["build_composite", "main", "read_composite_config"]

_KEYS = {"parts", "connections", "input", "times", "x0", "num_samples", "seed", "out", "level"}


def read_composite_config(path: str) -> dict[str, Any]:
    """The config's mapping, its top-level keys checked."""
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"config: file not found: {path}")
    spec = yaml.safe_load(file.read_text())
    if not isinstance(spec, dict):
        raise ConfigError(f"config: {path} must hold a mapping with parts, connections, input, times, x0")
    unknown = set(spec) - _KEYS
    if unknown:
        raise ConfigError(f"config: unknown key(s) {sorted(unknown)}; known: {sorted(_KEYS)}")
    for key in ("parts", "x0"):
        if key not in spec:
            raise ConfigError(f"config: `{key}` is missing")
    return spec


def _known_system(name: str, target: Any) -> KnownPHS:
    if not isinstance(target, str) or target.count(":") != 1:
        raise ConfigError(f"parts.{name}.known must be 'module:function' (a function returning a KnownPHS); got {target!r}")
    module, function = target.split(":")
    try:
        factory = getattr(importlib.import_module(module), function)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"parts.{name}.known: cannot import {target!r} ({err})") from None
    system = factory()
    if not isinstance(system, KnownPHS):
        raise ConfigError(f"parts.{name}.known: {target} returned a {type(system).__name__}, not a KnownPHS")
    return system


def _part(spec: Any, k: int) -> KnownPart | LearnedPart:
    if not isinstance(spec, dict) or "name" not in spec:
        raise ConfigError(f"parts[{k}] must be a mapping with a name and one of known, checkpoint")
    name = spec["name"]
    kinds = [key for key in ("known", "checkpoint") if key in spec]
    if len(kinds) != 1:
        raise ConfigError(f"parts.{name}: give exactly one of known, checkpoint; got {kinds or 'none'}")
    unknown = set(spec) - {"name", "ports", "structure_posterior", kinds[0]}
    if unknown:
        raise ConfigError(f"parts.{name}: unknown key(s) {sorted(unknown)}")
    ports = spec.get("ports")
    if kinds[0] == "known":
        return KnownPart(name, system=_known_system(name, spec["known"]), ports=ports)
    path = spec[kinds[0]]
    if not Path(str(path)).is_file():
        raise ConfigError(f"parts.{name}.{kinds[0]}: file not found: {path}")
    model = load_phs_checkpoint(path).model
    return LearnedPart(name, model, ports=ports, structure_posterior=spec.get("structure_posterior", "auto"))


def _connection(spec: Any, k: int) -> Any:
    if not isinstance(spec, dict) or len({"feedback", "junction"} & set(spec)) != 1:
        raise ConfigError(f"connections[{k}] must be a mapping with feedback: [a, b] or junction: [ports...]")
    if "feedback" in spec:
        ports = spec["feedback"]
        if not isinstance(ports, list) or len(ports) != 2 or set(spec) - {"feedback", "gain"}:
            raise ConfigError(f"connections[{k}]: feedback takes two ports [a, b] (and an optional gain); got {spec}")
        return feedback(ports[0], ports[1], spec.get("gain", 1.0))
    if not isinstance(spec["junction"], list) or set(spec) - {"junction", "driver", "name", "signs"}:
        raise ConfigError(f"connections[{k}]: junction takes a list of ports (and driver, name, signs); got {spec}")
    return junction(*spec["junction"], driver=spec.get("driver"), name=spec.get("name"), signs=spec.get("signs"))


def build_composite(spec: dict[str, Any]) -> Composite:
    """The composite of a config's ``parts`` and ``connections``."""
    parts = spec["parts"]
    if not isinstance(parts, list) or not parts:
        raise ConfigError("config: `parts` must be a non-empty list")
    connections = spec.get("connections") or []
    if not isinstance(connections, list):
        raise ConfigError("config: `connections` must be a list")
    return Composite([_part(p, k) for k, p in enumerate(parts)], [_connection(c, k) for k, c in enumerate(connections)])


def _input_and_times(spec: dict[str, Any], m: int) -> tuple[Any, torch.Tensor]:
    given = spec.get("input")
    times = spec.get("times")
    if given is None:
        if m:
            raise ConfigError(f"config: the composite has {m} free input(s); give `input`")
        signal = None
    elif not isinstance(given, dict) or len(given) != 1 or next(iter(given)) not in ("multisine", "file"):
        raise ConfigError("config: `input` must be {multisine: [...one per input...]} or {file: path.npz}")
    elif "file" in given:
        with np.load(given["file"]) as data:
            t_file, u = torch.as_tensor(data["t"], dtype=torch.float64), torch.as_tensor(data["u"], dtype=torch.float64)
        signal = RecordedInput(t_file, u.reshape(len(t_file), -1))
        if times is None:
            return signal, t_file
    else:
        tones = given["multisine"]
        if not isinstance(tones, list) or len(tones) != m:
            raise ConfigError(f"config: input.multisine must hold one entry per composite input ({m}); got {tones!r}")
        waves = [(torch.as_tensor(c["amplitudes"], dtype=torch.float64), torch.as_tensor(c["frequencies"], dtype=torch.float64),
                  torch.as_tensor(c.get("phases", [0.0] * len(c["amplitudes"])), dtype=torch.float64)) for c in tones]

        def signal(t: torch.Tensor) -> torch.Tensor:
            return torch.stack([(a * torch.sin(w * t + p)).sum() for a, w, p in waves])
    if not isinstance(times, dict) or set(times) != {"end", "step"}:
        raise ConfigError("config: `times` must be {end: .., step: ..}")
    return signal, time_grid(float(times["end"]), float(times["step"]))


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="phs-torch compose", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="the composite's YAML config (a file, or a shipped config's name)")
    parser.add_argument("--out", help="the output .npz (default: the config's out, else composite.npz)")
    args = parser.parse_args(argv)
    spec = read_composite_config(resolve_config(args.config))
    plant = build_composite(spec)
    signal, t = _input_and_times(spec, plant.m)
    x0 = torch.as_tensor(spec["x0"], dtype=torch.float64)
    if x0.shape != (plant.n,):
        raise ConfigError(f"config: `x0` must hold n = {plant.n} numbers ({', '.join(plant.state_names())}); got {spec['x0']}")
    level = float(spec.get("level", 0.95))
    samples = plant.sample(int(spec.get("num_samples", 64)), seed=spec.get("seed", 0))
    bands = sample_rollout(samples, x0, t, signal, levels=(level,), energy=None)
    residual = energy_balance(samples, x0, t, signal, rtol=1e-7, atol=1e-9)
    out = Path(args.out or spec.get("out") or "composite.npz")
    lower, upper = bands.band(level)
    np.savez(out, t=t.numpy(), mean=bands.mean[:, 0].numpy(), lower=lower[:, 0].numpy(), upper=upper[:, 0].numpy(),
             samples=bands.trajectories[:, :, 0].numpy(), state_names=np.array(plant.state_names()),
             ports=np.array(list(plant.ports)), level=level, energy_residual=float(residual.abs().max()))
    print(f"wrote {out}: {len(t)} times, {samples.num_samples} samples, states {plant.state_names()}, inputs "
          f"{list(plant.ports)}; largest energy-balance residual {float(residual.abs().max()):.2e}")
    return out
