"""The ``phs-torch`` command line (also ``python -m phs_torch``); see :mod:`phs_torch.cli.main`."""

from typing import TYPE_CHECKING, Any

from .main import main, run

if TYPE_CHECKING:
    from .fit import PHSCLI

__all__ = ["PHSCLI", "main", "run"]


def __getattr__(name: str) -> Any:
    if name == "PHSCLI":  # imported on first use (it imports Lightning)
        from .fit import PHSCLI

        return PHSCLI
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
