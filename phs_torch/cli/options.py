"""The options ``rollout`` and ``simulate`` share (one definition, one help text each)."""

from __future__ import annotations

from typing import Any, Literal

from jsonargparse import ActionConfigFile, ArgumentParser

from ..errors import ConfigError
from ..settings import NUM_THREADS_ENV, apply_thread_policy
from .integration import check_output_paths
from .outputs import claimed_outputs

__all__ = ["SHARED_OPTIONS", "build_parser", "claimed", "parse_command", "take_shared"]

#: (name, type, default, help) of the shared options, in the order the help lists them
SHARED_OPTIONS: list[tuple[str, Any, Any, str]] = [
    ("num_samples", int, 0, "posterior Hamiltonian samples for the bands (0: the posterior-mean model only)"),
    ("seed", int, 0, "seed of the samples"),
    ("level", float, 0.95, "central probability of the band: 0.95 is the 2.5 % to 97.5 % quantiles"),
    ("structure_posterior", Literal["auto", "none", "laplace"], "auto",
     "none: every sample keeps the learned J/R; laplace: J/R drawn per sample from a Laplace approximation "
     "(exact models only; wider bands); auto: laplace for a model of the one recipe (an identification file, or a "
     "checkpoint of model.recipe: robust) with a constant structure (as sample_identified), none otherwise"),
    ("num_features", int | None, None, "random Fourier features per sample, even (default: phs_torch.sampling's, 2048)"),
    ("process_noise", bool, True,
     "with samples, draw the model's learned equation error (process noise) with each H sample, when it has one "
     "(a checkpoint with model.regression_noise); false: the band of the H samples alone"),
    ("method", str, "dopri5", "torchdiffeq ODE solver, e.g. dopri5, dopri8, rk4, euler"),
    ("rtol", float | None, None,
     "relative tolerance of the adaptive solver, > 0 (default: 1e-7 for the mean model, 1e-6 for the samples)"),
    ("atol", float | None, None,
     "absolute tolerance of the adaptive solver, > 0 (default: 1e-9 for the mean model, 1e-8 for the samples)"),
    ("steps_per_sample", int, 1,
     "a fixed-step solver's (rk4, euler, midpoint, ...) steps between two output times (1: one step a sample); a "
     "lightly damped model needs several where a sample is a large part of its period (the Silverbox: 4)"),
    ("device", str, "cpu", "where to integrate: cpu, cuda, cuda:1"),
    ("out", str, None, "the output .npz file"),
    ("png", str | None, None, "the PNG (default: the output's name with .png)"),
    ("plot", bool, True, "write the PNG"),
    ("overlay", str | None, None,
     "a measured trajectory drawn over the plot: a trajectory file (t, x[, trajectory], .npz or .csv), or 'training' "
     "(the checkpoint's training data)"),
    ("overlay_trajectory", int, 0, "which trajectory of --overlay is drawn (0: the first)"),
    ("overwrite", bool, False, "replace the output files when they exist (default: refuse)"),
    ("progress", bool, True, "progress bars over simulated time"),
    ("num_threads", int | None, None, f"torch CPU threads (default: ${NUM_THREADS_ENV}, else 1 on machines with <= 2 cores)"),
]


def build_parser(prog: str, description: str, own: list[tuple[str, Any, Any, str]], out_default: str) -> ArgumentParser:
    """A jsonargparse parser with ``--config``, the command's ``own`` options, then the shared ones."""
    parser = ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", action=ActionConfigFile, help="a YAML file with these options")
    for name, kind, default, text in [*own, *SHARED_OPTIONS]:
        if name == "out":
            default = out_default
        required = default is ...
        kwargs: dict[str, Any] = {"type": kind, "help": text}
        if required:
            kwargs["required"] = True
        else:
            kwargs["default"] = default
        parser.add_argument(f"--{name}", **kwargs)
    return parser


def take_shared(options: dict[str, Any]) -> dict[str, Any]:
    """Remove the shared options from ``options`` (a parsed namespace as a dict) and return them."""
    return {name: options.pop(name) for name, *_ in SHARED_OPTIONS if name in options}


def claimed(outputs: dict[str, Any]) -> Any:
    """The ``with`` block holding ``outputs`` (of :func:`parse_command`): ``out`` and, with ``plot``, ``png``
    (:func:`~phs_torch.cli.outputs.claimed_outputs`)."""
    return claimed_outputs({"out": outputs["out"], "png": outputs["png"] if outputs["plot"] else None},
                           overwrite=outputs["overwrite"])


def parse_command(parser: ArgumentParser, argv: list[str] | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Parse ``argv``, apply the thread policy, and split the options into the command function's
    keyword arguments and the outputs ``{out, png, plot, overwrite, overlay, overlay_trajectory}`` (``out``/``png``
    checked paths)."""
    options = parser.parse_args(argv).as_dict()
    options.pop("config", None)
    shared = take_shared(options)
    try:
        apply_thread_policy(shared.pop("num_threads"))
    except ValueError as err:
        raise ConfigError(str(err)) from None
    out, png = check_output_paths(shared.pop("out"), shared.pop("png"))
    outputs = {"out": out, "png": png, "plot": shared.pop("plot"), "overwrite": shared.pop("overwrite"),
               "overlay": shared.pop("overlay"), "overlay_trajectory": shared.pop("overlay_trajectory")}
    return {**options, **shared}, outputs
