"""Trajectory files (``.npz``, ``.csv``): reading and validation.

**npz** keys (another key, e.g. ``x_true``, is ignored with a warning that names it; one that looks like a
misspelt known key, e.g. ``X`` or ``trajectroy``, is refused):

============== =========== ==========================================================
key            shape       meaning
============== =========== ==========================================================
``t``          (N,)        times; strictly increasing within each trajectory
``x``          (N, n)      observed states ((N,) is read as n = 1)
``u``          (N, m)      inputs at the same times ((N,) is m = 1); optional
``dx``         (N, n)      measured state derivatives; optional (else estimated)
``dx_var``     (N, n)      variances of the measured derivatives; optional, needs ``dx``
``trajectory`` (N,)        integer trajectory ids when the file holds several; optional
============== =========== ==========================================================

**csv**: a header row, then one row per sample. Columns ``t``, ``x0 .. x{n-1}``, optionally
``u0 .. u{m-1}``, ``dx0 .. dx{n-1}``, ``dx_var0 .. dx_var{n-1}``, ``trajectory``; indices start
at 0 (or 1) and have no gaps. A column of another name is ignored with a warning that names it; one that looks
like a misspelt known column (``trajectroy``, ``u_0``, ``X1``) is refused, since reading on without it would
merge trajectories or drop inputs. Example::

    trajectory,t,x0,x1,u0
    0,0.0,5.01,-0.02,0.0
    0,0.1,4.98,-0.27,0.00998

Every error is a ``ValueError`` that names the file and the key/column (and the row where it helps).
"""

from __future__ import annotations

import csv
import difflib
import math
import re
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DataFileError

__all__ = ["TrajectorySet", "read_npz_file", "read_trajectory_file", "trajectory_set", "write_trajectory_file"]

KEYS = ("t", "x", "u", "dx", "dx_var", "trajectory")
_CSV_COLUMN = re.compile(r"^(x|u|dx|dx_var)(\d+)$")


@dataclass(frozen=True)
class TrajectorySet:
    """Validated trajectories, one array per trajectory (in order of first appearance of the ids).

    Attributes:
        ids: the trajectory ids ``(K,)`` (0 for a file without ``trajectory``).
        t, x, u, dx, dx_var: per trajectory ``(N_k,)``, ``(N_k, n)``, ``(N_k, m)`` or None, ...
        source: where the arrays came from (a file name or a case), for messages.
    """

    ids: list[int]
    t: list[np.ndarray]
    x: list[np.ndarray]
    u: list[np.ndarray] | None
    dx: list[np.ndarray] | None
    dx_var: list[np.ndarray] | None
    source: str

    @property
    def n(self) -> int:
        return self.x[0].shape[1]

    @property
    def m(self) -> int:
        return 0 if self.u is None else self.u[0].shape[1]

    @property
    def num_points(self) -> int:
        return sum(len(tk) for tk in self.t)

    def select(self, indices: list[int]) -> "TrajectorySet":
        """The trajectories at positions ``indices`` (positions in ``ids``, not ids)."""

        def pick(values: list[np.ndarray] | None) -> list[np.ndarray] | None:
            return None if values is None else [values[i] for i in indices]

        return TrajectorySet(
            [self.ids[i] for i in indices], pick(self.t), pick(self.x), pick(self.u), pick(self.dx), pick(self.dx_var), self.source
        )

    def head(self, num_points: int) -> "TrajectorySet":
        """The first ``num_points`` samples of every trajectory."""

        def cut(values: list[np.ndarray] | None) -> list[np.ndarray] | None:
            return None if values is None else [v[:num_points] for v in values]

        return TrajectorySet(self.ids, cut(self.t), cut(self.x), cut(self.u), cut(self.dx), cut(self.dx_var), self.source)


def _error(source: str, key: str, message: str) -> DataFileError:
    return DataFileError(f"{source}: `{key}` {message}")


_KNOWN_NAMES = ("t", "trajectory", "x", "u", "dx", "dx_var")


def _check_unknown_columns(path: Path, unknown: list[str]) -> None:
    """Refuse columns that look like a misspelt known one (a case or separator slip, an edit or two away); warn
    about (and ignore) the others."""
    suspicious = []
    for name in unknown:
        key = re.sub(r"[\s_\-.]+(?=\d+$)", "", name.strip()).lower()  # u_0 -> u0, X 1 -> x1
        stem = re.sub(r"\d+$", "", key)
        if key in _KNOWN_NAMES or stem in ("x", "u", "dx", "dx_var") or \
                difflib.get_close_matches(key, ["t", "trajectory"], n=1, cutoff=0.55):
            suspicious.append(name)
    if suspicious:
        raise DataFileError(f"{path}: column(s) {suspicious} look like misspelt known columns (t, x0.., u0.., dx0.., "
                            "dx_var0.., trajectory; numbered without separators, lower case); rename them, or give "
                            "other columns names unlike these")
    if unknown:
        warnings.warn(f"{path}: column(s) {unknown} are not trajectory data (t, x0.., u0.., dx0.., dx_var0.., "
                      "trajectory) and are ignored", UserWarning, stacklevel=4)


def read_npz_file(path: Path, prefix: str = "") -> dict[str, np.ndarray]:
    """The arrays of the ``.npz`` file ``path`` (numeric arrays only: nothing pickled is loaded), or a
    :class:`DataFileError` ``"<prefix><path>: ..."`` saying why it cannot be read."""
    if not zipfile.is_zipfile(path):  # (numpy would try it as a pickle and advise allow_pickle)
        raise DataFileError(f"{prefix}{path}: not an .npz archive (numpy.savez writes a zip archive; this file is none: "
                            "a .csv file needs the .csv suffix)")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: np.asarray(f[k]) for k in f.files}
    except ValueError as err:
        if "allow_pickle" in str(err) or "pickle" in str(err):
            raise DataFileError(f"{prefix}{path}: holds Python objects (an object array), which are never loaded; save "
                                "numeric arrays") from None
        raise DataFileError(f"{prefix}{path}: cannot be read as an .npz archive ({err})") from None
    except (OSError, EOFError, zipfile.BadZipFile) as err:
        raise DataFileError(f"{prefix}{path}: cannot be read as an .npz archive ({err})") from None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise DataFileError(f"{path}: empty file (a header row is needed: t, x0, ..., see the docs)") from None
        rows = [row for row in reader if any(cell.strip() for cell in row)]
    if any(_is_number(h) for h in header):
        raise DataFileError(f"{path}: the first row must be a header (t, x0, x1, ...); got {header}")
    if len(set(header)) != len(header):
        dup = sorted({h for h in header if header.count(h) > 1})
        raise DataFileError(f"{path}: duplicate column(s) {dup} in the header")
    if "t" not in header:
        raise DataFileError(f"{path}: missing column `t` (header: {header})")
    columns: dict[str, list[float]] = {h: [] for h in header}
    for r, row in enumerate(rows, start=2):
        if len(row) != len(header):
            raise DataFileError(f"{path}: line {r} has {len(row)} fields, the header has {len(header)}")
        for h, cell in zip(header, row):
            used = h == "t" or h == "trajectory" or bool(_CSV_COLUMN.match(h))
            try:
                value = float(cell)
            except ValueError:
                if used:
                    raise DataFileError(f"{path}: column `{h}`, line {r}: not a number: {cell!r}") from None
                value = float("nan")  # an ignored column may hold anything
            if used and not math.isfinite(value):
                raise DataFileError(f"{path}: column `{h}`, line {r}: NaN/inf value {cell.strip()!r}")
            columns[h].append(value)
    arrays: dict[str, np.ndarray] = {"t": np.asarray(columns["t"], dtype=np.float64)}
    if "trajectory" in columns:
        arrays["trajectory"] = np.asarray(columns["trajectory"], dtype=np.float64)
    groups: dict[str, dict[int, str]] = {}
    for h in header:
        match = _CSV_COLUMN.match(h)
        if match:
            groups.setdefault(match.group(1), {})[int(match.group(2))] = h
    _check_unknown_columns(path, [h for h in header if h not in ("t", "trajectory") and not _CSV_COLUMN.match(h)])
    if "x" not in groups:
        raise DataFileError(f"{path}: missing state columns `x0`, `x1`, ... (header: {header})")
    for prefix, cols in groups.items():
        want = list(range(len(cols)))
        if sorted(cols) == [i + 1 for i in want]:  # numbered from 1 (x1, x2, ...), as the plots and summaries name them
            want = [i + 1 for i in want]
        if sorted(cols) != want:
            have = [cols[i] for i in sorted(cols)]
            raise DataFileError(f"{path}: columns {have} must be numbered {prefix}0 .. {prefix}{len(cols) - 1} (or "
                                f"{prefix}1 .. {prefix}{len(cols)}) without gaps")
        arrays[prefix] = np.stack([np.asarray(columns[cols[i]], dtype=np.float64) for i in want], -1)
    return arrays


def read_trajectory_file(path: str | Path) -> dict[str, np.ndarray]:
    """The raw arrays of an ``.npz`` or ``.csv`` trajectory file (not yet validated)."""
    path = Path(path)
    if not path.exists():
        raise DataFileError(f"data.path: file not found: {path}")
    if not path.is_file():
        raise DataFileError(f"data.path: not a file: {path}")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        arrays = read_npz_file(path)
        _check_unknown_columns(path, [k for k in arrays if k not in _KNOWN_NAMES])
        return arrays
    if suffix == ".csv":
        return _read_csv(path)
    raise DataFileError(f"data.path: {path}: unsupported file type {suffix!r}; use .npz or .csv")


def _numeric(arrays: dict[str, Any], key: str, source: str) -> np.ndarray:
    value = np.asarray(arrays[key])
    if value.dtype == object or not (np.issubdtype(value.dtype, np.number) or value.dtype == bool):
        raise _error(source, key, f"must hold numbers; got dtype {value.dtype}")
    value = value.astype(np.float64)
    bad = ~np.isfinite(value)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise _error(source, key, f"contains {int(bad.sum())} NaN/inf value(s), the first in row {row}")
    return value


def _rows(value: np.ndarray, key: str, source: str, N: int, columns: int | None = None, what: str = "n") -> np.ndarray:
    if value.ndim == 1:
        value = value[:, None]
    if value.ndim != 2:
        raise _error(source, key, f"must have shape (N, {what}); got shape {value.shape}")
    if value.shape[0] != N:
        raise _error(source, key, f"must have N = {N} rows like `t`; got shape {value.shape}")
    if columns is not None and value.shape[1] != columns:
        raise _error(source, key, f"must have {columns} columns like `x`; got shape {value.shape}")
    return value


def trajectory_set(arrays: dict[str, Any], source: str) -> TrajectorySet:
    """Validate raw arrays (see the module docstring) and split them into trajectories."""
    for key in ("t", "x"):
        if key not in arrays:
            raise _error(source, key, f"missing (required keys: t, x; found: {sorted(arrays)})")
    t = _numeric(arrays, "t", source)
    if t.ndim != 1:
        raise _error(source, "t", f"must have shape (N,); got shape {t.shape}")
    N = t.shape[0]
    if N == 0:
        raise _error(source, "t", "is empty")
    x = _rows(_numeric(arrays, "x", source), "x", source, N)
    n = x.shape[1]
    u = _rows(_numeric(arrays, "u", source), "u", source, N, what="m") if "u" in arrays else None
    dx = _rows(_numeric(arrays, "dx", source), "dx", source, N, n) if "dx" in arrays else None
    dx_var = None
    if "dx_var" in arrays:
        if dx is None:
            raise _error(source, "dx_var", "given without `dx` (variances of measured derivatives need the derivatives)")
        dx_var = _rows(_numeric(arrays, "dx_var", source), "dx_var", source, N, n)
        if (dx_var < 0).any():
            row = int(np.argwhere(dx_var < 0)[0][0])
            raise _error(source, "dx_var", f"must be non-negative; row {row} is negative")
    if "trajectory" in arrays:
        raw = _numeric(arrays, "trajectory", source)
        if raw.ndim != 1 or raw.shape[0] != N:
            raise _error(source, "trajectory", f"must have shape (N,) = ({N},); got shape {raw.shape}")
        if (raw != np.round(raw)).any():
            row = int(np.argwhere(raw != np.round(raw))[0][0])
            raise _error(source, "trajectory", f"must hold integer ids; row {row} is {raw[row]}")
        traj = raw.astype(np.int64)
    else:
        traj = np.zeros(N, dtype=np.int64)
    _, first = np.unique(traj, return_index=True)
    ids = [int(traj[i]) for i in sorted(first)]
    rows = [np.flatnonzero(traj == k) for k in ids]
    for k, r in zip(ids, rows):
        label = f"trajectory {k}: " if len(ids) > 1 else ""
        if r.size < 3:
            raise _error(source, "t", f"{label}needs at least 3 samples per trajectory; got {r.size}")
        steps = np.diff(t[r])
        if (steps <= 0).any():
            i = int(np.argmax(steps <= 0))
            raise _error(
                source, "t", f"{label}must be strictly increasing within a trajectory; row {int(r[i + 1])} "
                f"has t = {t[r[i + 1]]} after t = {t[r[i]]} (row {int(r[i])})"
            )

    def split(v: np.ndarray | None) -> list[np.ndarray] | None:
        return None if v is None else [v[r] for r in rows]

    return TrajectorySet(ids, split(t), split(x), split(u), split(dx), split(dx_var), source)  # type: ignore[arg-type]


def write_trajectory_file(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write arrays (``t, x, ...``; extra keys such as ``x_true`` allowed) to ``.npz`` or ``.csv``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".npz":
        np.savez(path, **arrays)
        return path
    if path.suffix.lower() != ".csv":
        raise DataFileError(f"{path}: unsupported file type {path.suffix!r}; use .npz or .csv")
    header: list[str] = []
    cols: list[np.ndarray] = []
    for key in ("trajectory", "t"):
        if key in arrays:
            header.append(key)
            cols.append(np.asarray(arrays[key], dtype=np.float64))
    for key in ("x", "u", "dx", "dx_var", "x_true"):
        if key in arrays:
            v = np.asarray(arrays[key], dtype=np.float64)
            v = v[:, None] if v.ndim == 1 else v
            header += [f"{key}{j}" for j in range(v.shape[1])]
            cols += list(v.T)
    table = np.stack(cols, -1)
    fmt = ["%d" if h == "trajectory" else "%.17g" for h in header]
    np.savetxt(path, table, delimiter=",", header=",".join(header), comments="", fmt=fmt)
    return path
