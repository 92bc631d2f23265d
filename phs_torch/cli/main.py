"""The ``phs-torch`` command line (also ``python -m phs_torch``).

Subcommands (``phs-torch --help`` lists them): ``fit``, ``validate``, ``test``, ``predict`` are
LightningCLI subcommands driven by YAML configs (:mod:`phs_torch.cli.fit`); ``rollout`` and
``simulate`` load a checkpoint and integrate it (:mod:`phs_torch.cli.rollout`,
:mod:`phs_torch.cli.simulate`); ``compose`` joins learned and known parts (:mod:`phs_torch.cli.compose`)::

    phs-torch fit --config magnet_exact
    phs-torch fit --config magnet_exact --data.path data/magnet.npz
    phs-torch fit --config magnet_exact --ckpt_path last --trainer.max_epochs 2
    phs-torch rollout --ckpt_path CKPT --x0 "[-3, 0]" --t_end 100 --dt 0.01 --out rollout.npz
    phs-torch simulate --ckpt_path CKPT --input signal.npz --out response.npz

``--config`` takes a file or the name of a config shipped with the package
(:mod:`phs_torch.cli.configs`). Mistakes in options, configs, data files and checkpoints stop the
command before any expensive work with one line naming the option, field or file (exit code 2), no
traceback; a fit whose likelihood becomes non-finite says so the same way (exit code 1).

A command's module is imported only when that command runs: ``--help``, ``--version`` and the short
helps of the Lightning subcommands load neither torch nor Lightning. A new subcommand is a module of
this package with ``main(argv: list[str])``, registered in :data:`COMMAND_MODULES` and described in
:data:`phs_torch.cli.help.COMMANDS`.
"""

from __future__ import annotations

import importlib
import sys
import warnings
from typing import TYPE_CHECKING, Any

from .. import __version__
from ..errors import ConfigError
from .configs import resolve_config_arguments, shipped_configs
from .help import COMMANDS, lightning_help, main_help

if TYPE_CHECKING:
    from .fit import PHSCLI

__all__ = ["COMMAND_MODULES", "PHSCLI", "main", "run"]

_LIGHTNING = ("fit", "validate", "test", "predict")

#: the subcommands phs-torch runs itself (not through LightningCLI): name -> the module of this package
#: whose ``main(argv)`` runs it
COMMAND_MODULES: dict[str, str] = {"rollout": "rollout", "simulate": "simulate", "compose": "compose"}

#: Lightning warnings that say nothing to a phs-torch user: the empty validation loader of a run without
#: validation trajectories, and a deprecation inside Lightning itself
_QUIET = (r"Total length of `list` across ranks is zero", r"`isinstance\(treespec, LeafSpec\)` is deprecated")


def main(args: list[str] | None = None) -> None:
    """Entry point of ``phs-torch`` (exit code 2 on a configuration error). Use :func:`run` to get
    the CLI object (trainer, model, datamodule) or the output path."""
    run(args)


def run(args: list[str] | None = None) -> Any:
    """Like :func:`main`, returning the :class:`PHSCLI` (or the path ``rollout``/``simulate`` wrote)."""
    argv = list(sys.argv[1:] if args is None else args)
    try:
        return _dispatch(argv, from_sys_argv=args is None)
    except (ConfigError, FloatingPointError, ValueError) as err:
        config_error = _config_error(err)
        if config_error is not None:
            _fail(str(config_error), 2)
        if isinstance(err, FloatingPointError):
            _fail(str(err), 1)
        raise


def _dispatch(argv: list[str], from_sys_argv: bool) -> Any:
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(main_help(), end="")
        return None
    if argv[0] == "--version":
        print(f"phs-torch {__version__}")
        return None
    command, rest = argv[0], argv[1:]
    if command in COMMAND_MODULES:
        return importlib.import_module(f".{COMMAND_MODULES[command]}", __package__).main(rest)
    if command not in _LIGHTNING:
        _fail(f"unknown command {command!r}; choose one of {', '.join(COMMANDS)} (phs-torch --help)", 2)
    if any(a in ("-h", "--help") for a in rest):
        i = next(i for i, a in enumerate(rest) if a in ("-h", "--help"))
        if i + 1 < len(rest) and rest[i + 1] == "full":
            rest = rest[:i + 1] + rest[i + 2:]  # Lightning's full help
        else:
            print(lightning_help(command, shipped_configs()), end="")
            return None
    for message in _QUIET:
        warnings.filterwarnings("ignore", message=message)
    resolved = [command, *resolve_config_arguments(rest)]
    from .fit import PHSCLI  # Lightning: imported when a Lightning subcommand runs

    if from_sys_argv:  # Lightning reads sys.argv itself, and DDP relaunches this command from it
        sys.argv = [sys.argv[0], *resolved]
        return PHSCLI(args=None)
    return PHSCLI(args=resolved)


def __getattr__(name: str) -> Any:
    if name == "PHSCLI":  # imported on first use (it imports Lightning)
        from .fit import PHSCLI

        return PHSCLI
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _fail(message: str, code: int) -> None:
    print(f"phs-torch: error: {message}", file=sys.stderr)
    raise SystemExit(code)


def _config_error(err: BaseException) -> ConfigError | None:
    """The :class:`ConfigError` behind ``err`` (jsonargparse wraps errors raised while instantiating)."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, ConfigError):
            return err
        seen.add(id(err))
        err = err.__cause__ or err.__context__  # type: ignore[assignment]
    return None


if __name__ == "__main__":  # pragma: no cover
    main()
