"""``phs-torch identify``: :func:`phs_torch.training.identify` (the robust identification) from a YAML config.

Reads trajectories from a file (``.npz``/``.csv``, the layout of ``phs-torch fit``'s ``data.path``; measured
derivatives ``dx``, ``dx_var`` are used when the file has them, ``--data.derivatives``) or simulates a known
system's data set, identifies H and the learnable J/R/G entries of the config's structure,
prints the entries with their standard errors and every warning, and writes

* the checkpoint (``--out``, ``.ckpt``): the one file format of ``phs-torch fit``, so ``phs-torch rollout``,
  ``simulate`` and ``compose`` read it as any fit's checkpoint, and :func:`phs_torch.load_identification` reads
  the identification back exactly (:mod:`phs_torch.lightning.identification`);
* a JSON summary next to it (``--summary``): entries, standard errors, warnings, timings.

Example::

    phs-torch identify --config magnet_identify
    phs-torch identify --config magnet_identify --data.path my_data.npz --out my_system.ckpt
    phs-torch rollout --ckpt_path magnet_identify.ckpt --x0 "[-3, 0]" --t_end 100 --num_samples 64 --out rollout.npz
"""

from __future__ import annotations

import inspect
import json
import time
import warnings
from pathlib import Path
from typing import Any, Literal

from jsonargparse import ActionConfigFile, ArgumentParser

from ..errors import ConfigError
from ..lightning import save_identification
from ..settings import NUM_THREADS_ENV, apply_thread_policy
from ..structure import build_structure, named_entries
from ..systems import MEASURED, get_case
from ..training import Identification, identify
from ..trajectories import read_trajectory_file, trajectory_set
from .configs import resolve_config_arguments
from .outputs import claimed_outputs, write_atomically

__all__ = ["IDENTIFY_OPTIONS", "identify_from_config", "main", "read_trajectories"]

#: identify()'s keyword arguments a config may set (``options:``), with their defaults
IDENTIFY_OPTIONS: dict[str, Any] = {
    name: p.default for name, p in inspect.signature(identify).parameters.items()
    if p.kind is inspect.Parameter.KEYWORD_ONLY and name not in ("dx", "dx_var", "progress")  # (data; the command's)
}


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="phs-torch identify", description=(
        "Identify H and the learnable J/R/G entries of a port-Hamiltonian system from noisy trajectories "
        "(phs_torch.training.identify: Matern-5/2 time-GP derivatives with their joint error model, units "
        "standardised, polynomial pre-fit start, exact marginal likelihood); writes a checkpoint (.ckpt, "
        "the format of phs-torch fit) and a JSON summary."))
    parser.add_argument("--config", action=ActionConfigFile, help="a YAML file with these options (or a shipped config's name)")
    parser.add_argument("--structure", type=dict, required=True, help="the structure spec (n, J, R, G; see phs-torch fit --help)")
    parser.add_argument("--data.path", type=str | None, default=None, help="a trajectory file (.npz or .csv: t, x, [u, trajectory])")
    parser.add_argument("--data.source", type=str | None, default=None,
                        help="a known system whose data set is simulated when there is no data.path (e.g. magnet)")
    parser.add_argument("--data.source_options", type=dict, default={}, help="options of the simulated data set (e.g. seed)")
    parser.add_argument("--data.derivatives", type=Literal["auto", "estimate", "measured"], default="auto",
                        help="auto: the file's measured dx (and dx_var) when it has them, else estimated by the time-GP; "
                             "estimate; measured")
    parser.add_argument("--options", type=dict, default={},
                        help=f"identify()'s keyword arguments, e.g. {{time_kernel: matern72}}: {', '.join(IDENTIFY_OPTIONS)}")
    parser.add_argument("--out", type=str, default="identification.ckpt", help="the checkpoint (.ckpt)")
    parser.add_argument("--summary", type=str | None, default=None, help="the JSON summary (default: --out with .json)")
    parser.add_argument("--overwrite", type=bool, default=False, help="replace --out and --summary when they exist (default: refuse)")
    parser.add_argument("--num_threads", type=int | None, default=None,
                        help=f"torch CPU threads (default: ${NUM_THREADS_ENV}, else 1 on machines with <= 2 cores)")
    return parser


def read_trajectories(path: str | None, source: str | None, source_options: dict[str, Any]) -> tuple[Any, str]:
    """The :class:`~phs_torch.trajectories.TrajectorySet` of a trajectory file (``path``) or of a known or measured
    data set (``source`` with ``source_options``), and its short name."""
    if path is not None:
        return trajectory_set(read_trajectory_file(path), str(path)), Path(path).name
    if source is None:
        raise ConfigError("data.path: give a trajectory file (data.path) or a known system to simulate (data.source)")
    make = MEASURED[source] if source in MEASURED else get_case(source, "data.source").make_data
    try:
        arrays = make(**source_options)
    except TypeError as err:
        raise ConfigError(f"data.source_options: {err}") from None
    return trajectory_set(arrays, f"data.source={source}"), source


def _check_options(options: dict[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(options) - set(IDENTIFY_OPTIONS))
    if unknown:
        raise ConfigError(f"options: unknown identify() option(s) {unknown}; known: {', '.join(IDENTIFY_OPTIONS)}")
    return dict(options)


def identify_from_config(structure: dict[str, Any], data: dict[str, Any], options: dict[str, Any] | None = None,
                         out: str | Path = "identification.ckpt", summary: str | Path | None = None,
                         overwrite: bool = False) -> Identification:
    """What ``phs-torch identify`` does (see the module doc); returns the identification. ``out`` and ``summary``
    are refused when they exist unless ``overwrite``, and locked while the command runs
    (:func:`~phs_torch.cli.outputs.claimed_outputs`)."""
    out = Path(out)
    if out.suffix != ".ckpt":
        raise ConfigError(f"out: must end in .ckpt (a checkpoint, the format of phs-torch fit); got {out}")
    summary = out.with_suffix(".json") if summary is None else Path(summary)
    if summary.suffix != ".json":
        raise ConfigError(f"summary: must end in .json; got {summary}")
    with claimed_outputs({"out": out, "summary": summary}, overwrite=overwrite):
        return _identify(structure, data, _check_options(options or {}), out, summary)


def _identify(structure: dict[str, Any], data: dict[str, Any], kwargs: dict[str, Any], out: Path,
              summary: Path) -> Identification:
    built = build_structure(structure)  # spec errors name their field
    trajs, source = read_trajectories(data.get("path"), data.get("source"), dict(data.get("source_options") or {}))
    if trajs.n != built.n:
        hint = ("; positions without velocities (second-order data) go through phs-torch fit with data.order: 2"
                if 2 * trajs.n == built.n else "")
        raise ConfigError(f"structure.n: {built.n}, but the states of {trajs.source} have {trajs.n} components{hint}")
    if trajs.m != built.m:
        raise ConfigError(f"structure.G: the structure has m = {built.m} input(s); {trajs.source} has {trajs.m} input column(s) u")
    mode = data.get("derivatives") or "auto"
    if mode not in ("auto", "estimate", "measured"):
        raise ConfigError(f"data.derivatives: must be 'auto', 'estimate' or 'measured'; got {mode!r}")
    if mode == "measured" and trajs.dx is None:
        raise ConfigError(f"data.derivatives: 'measured' but {trajs.source} has no `dx`")
    if trajs.dx is not None and mode != "estimate":
        kwargs.update(dx=list(trajs.dx), dx_var=None if trajs.dx_var is None else list(trajs.dx_var))
        print("[phs_torch] using the measured derivatives dx" + (" and their variances dx_var" if trajs.dx_var else
                                                                  " (exact: no dx_var)"), flush=True)
    count = f"{len(trajs.t)} trajector{'y' if len(trajs.t) == 1 else 'ies'}"
    print(f"[phs_torch] identifying from {trajs.source}: {count}, "
          f"{trajs.num_points} points, n = {built.n}, m = {built.m}", flush=True)
    began = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # identify's warnings are kept in ident.warnings and printed below
        try:
            ident = identify(list(trajs.t), list(trajs.x), built, None if trajs.u is None else list(trajs.u), **kwargs,
                             progress=lambda line: print(f"[phs_torch] {line}", flush=True))
        except (TypeError, ValueError) as err:  # identify() checks its options before any work
            if isinstance(err, ConfigError) or not any(name in str(err) for name in kwargs):
                raise
            raise ConfigError(f"options: {err}") from None
    origin = {key: data.get(key) for key in ("path", "source", "source_options")}
    write_atomically(out, lambda tmp: save_identification(ident, tmp, structure_spec=structure, source=origin))
    report = _report(ident, source, time.perf_counter() - began)
    write_atomically(summary, lambda tmp: tmp.write_text(json.dumps(report, indent=2) + "\n"))
    for line in _lines(report):
        print(line)
    print(f"[phs_torch] checkpoint written to {out}, summary to {summary}", flush=True)
    return ident


def _report(ident: Identification, source: str, seconds: float) -> dict[str, Any]:
    warned = list(ident.warnings)
    try:
        entries = {name: {"value": v, "standard_error": se} for name, (v, se) in ident.entry_standard_errors().items()}
    except ValueError as err:  # a Hessian that is not positive definite: the fit stands, its standard errors do not
        entries = {name: {"value": float(v.detach()), "standard_error": None}
                   for name, v, _ in named_entries(ident.structure)[0]}
        warned.append(f"no standard errors: {err}")
    return {"source": source, "entries": entries, "warnings": warned, "seconds": seconds,
            "evaluations": ident.info.get("evaluations"), "loss": ident.info.get("loss")}


def _lines(report: dict[str, Any]) -> list[str]:
    lines = [f"learned entries ({report['seconds']:.1f} s, {report['evaluations']} marginal-likelihood evaluations):"]
    lines += [f"  {name} = {e['value']:.6g}" + ("" if e["standard_error"] is None else f" +- {e['standard_error']:.2g}")
              for name, e in report["entries"].items()] or ["  (none)"]
    lines += [f"warning: {w}" for w in report["warnings"]]
    return lines


def main(argv: list[str] | None = None) -> Identification:
    """Entry point of ``phs-torch identify``."""
    parser = build_parser()
    options = parser.parse_args(resolve_config_arguments(list(argv or []))).as_dict()
    try:
        apply_thread_policy(options["num_threads"])
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return identify_from_config(options["structure"], options["data"], options["options"], options["out"], options["summary"],
                                overwrite=options["overwrite"])
