"""PyGpPHs's ``Hyp``: initial hyperparameters and which of them are learned."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from torch import Tensor

from ..structure import DiagonalDissipation, PHSStructure, SkewSymmetricMatrix

__all__ = ["Hyp"]


def _number(value: Any, name: str) -> float:
    """``value`` as a float if it is a real number (not a bool or a string), else a ValueError naming ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"`{name}` must be a number; got {value!r}")
    return float(value)


def _flag(value: Any, name: str) -> bool:
    """``value`` if it is a bool (or 0/1), else a ValueError naming ``name``: ``bool('no')`` would be True."""
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, np.integer)) and value in (0, 1)):
        return bool(value)
    raise ValueError(f"`{name}` must be True or False (learnable or fixed); got {value!r}")


def _value_flag(entry: Any, name: str) -> tuple[float, bool]:
    if not (isinstance(entry, Sequence) and not isinstance(entry, str) and len(entry) == 2):
        raise ValueError(f"`{name}` must be [value, learnable]; got {entry!r}")
    value, flag = _number(entry[0], f"{name}[0]"), _flag(entry[1], f"{name}[1]")
    if not np.isfinite(value):
        raise ValueError(f"`{name}` value must be finite; got {value}")
    return value, flag


class Hyp:
    """Initial hyperparameters and which of them are learned, as in PyGpPHs.

    Args:
        sn: ``[noise std, learnable]`` of the derivative observations.
        sd: ``[signal std, learnable]`` of the SE kernel of H.
        l: ``[[l_1, ..., l_n], [learn_1, ..., learn_n]]`` lengthscales.
        JR: ``[[values], [learnable]]``: the row-major upper triangle (diagonal included) of J - R,
            n(n+1)/2 entries. Off-diagonal entries give the skew J, diagonal entries give -R
            (so they must be <= 0). The default means J = [[0, 1], [-1, 0]], R = diag(0, r) with r
            learned (initial r = 1).
    """

    def __init__(
        self,
        sn: Sequence[Any] = (1.0, True),
        sd: Sequence[Any] = (1.0, True),
        l: Sequence[Sequence[Any]] = ((1.0, 1.0), (True, True)),  # noqa: E741 (the toolbox's name)
        JR: Sequence[Sequence[Any]] = ((0.0, 1.0, -1.0), (False, False, True)),
    ) -> None:
        self.set_SN(sn)
        self.set_SD(sd)
        self.set_L(l)
        self.set_JRvec(JR)

    # the toolbox's accessors
    def get_SN(self) -> list[Any]:
        return list(self.sn_)

    def get_SD(self) -> list[Any]:
        return list(self.sd_)

    def get_L(self) -> list[list[Any]]:
        return [list(self.l_[0]), list(self.l_[1])]

    def get_JRvec(self) -> list[list[Any]]:
        return [list(self.JR_vec_[0]), list(self.JR_vec_[1])]

    def set_SN(self, sn: Sequence[Any]) -> None:
        value, flag = _value_flag(sn, "sn")
        if value <= 0:
            raise ValueError(f"`sn` (noise std) must be > 0; got {value}")
        self.sn_ = [value, flag]

    def set_SD(self, sd: Sequence[Any]) -> None:
        value, flag = _value_flag(sd, "sd")
        if value <= 0:
            raise ValueError(f"`sd` (signal std) must be > 0; got {value}")
        self.sd_ = [value, flag]

    def set_L(self, l: Sequence[Sequence[Any]]) -> None:  # noqa: E741
        if not (isinstance(l, Sequence) and len(l) == 2 and len(l[0]) == len(l[1]) and len(l[0]) > 0):
            raise ValueError(f"`l` must be [[l_1..l_n], [learn_1..learn_n]] with n entries each; got {l!r}")
        values = [_number(v, f"l[0][{i}]") for i, v in enumerate(l[0])]
        if not all(np.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"`l` lengthscales must be finite and > 0; got {values}")
        self.l_ = [values, [_flag(f, f"l[1][{i}]") for i, f in enumerate(l[1])]]

    def set_JRvec(self, JR: Sequence[Sequence[Any]]) -> None:
        if not (isinstance(JR, Sequence) and len(JR) == 2 and len(JR[0]) == len(JR[1])):
            raise ValueError(f"`JR` must be [[values], [learnable]] of equal lengths; got {JR!r}")
        values = [_number(v, f"JR[0][{i}]") for i, v in enumerate(JR[0])]
        if not all(np.isfinite(v) for v in values):
            raise ValueError(f"`JR` values must be finite; got {values}")
        self.JR_vec_ = [values, [_flag(f, f"JR[1][{i}]") for i, f in enumerate(JR[1])]]

    @property
    def n(self) -> int:
        return len(self.l_[0])

    def structure(self, G: Callable[[Tensor], Tensor] | None) -> PHSStructure:
        """J (skew, from the off-diagonal entries) and R = diag(-diagonal entries) with their flags."""
        n = self.n
        values, flags = self.JR_vec_
        if len(values) != n * (n + 1) // 2:
            raise ValueError(
                f"`JR` must hold the n(n+1)/2 = {n * (n + 1) // 2} upper-triangle entries of J - R for n = {n} "
                f"(from `l`); got {len(values)}"
            )
        rows, cols = np.triu_indices(n)
        upper = [(v, f) for v, f, i, j in zip(values, flags, rows, cols) if i != j]
        diag = [(v, f) for v, f, i, j in zip(values, flags, rows, cols) if i == j]
        if any(v > 0 for v, _ in diag):
            raise ValueError(
                f"the diagonal entries of `JR` are -R and must be <= 0 (R positive semi-definite); got {[v for v, _ in diag]}"
            )
        J = SkewSymmetricMatrix(n, [v for v, _ in upper], [f for _, f in upper]) if n > 1 else None
        R = DiagonalDissipation(n, [-v for v, _ in diag], [f for _, f in diag])
        return PHSStructure(n, J=J, R=R, G=G)
