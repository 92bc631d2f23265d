"""Output files that no command replaces unawares, and that two commands never write at once.

``rollout``, ``simulate`` and ``compose`` write to paths the user names (``--out``, ``--png``,
``--summary``). :func:`claimed_outputs` takes those paths for one command before it does any work:

* a path that exists is refused, naming the option, unless the command runs with ``--overwrite``;
* each path is locked by creating ``<path>.lock`` with ``O_CREAT | O_EXCL`` (the operating system lets
  exactly one of several racing processes create it), so a second command writing the same path stops
  at once, naming the process that holds it, instead of both reporting the file as theirs. A lock left
  by a process that no longer runs (killed) on this machine is taken over.

:func:`write_atomically` then writes each file under a temporary name in the same folder and renames it
into place (``os.replace``), so a reader never sees half a file and an interrupted command leaves the
previous file as it was. ``fit`` needs none of this: each run gets its own version folder
(:func:`phs_torch.lightning.allocate_version`).
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Iterator, Mapping
from contextlib import ExitStack, contextmanager
from pathlib import Path

from ..errors import ConfigError

__all__ = ["claimed_outputs", "lock_path", "write_atomically"]


def lock_path(path: Path) -> Path:
    """The lock file of the output ``path``: ``<path>.lock`` beside it."""
    return path.with_name(path.name + ".lock")


def _holder(lock: Path) -> tuple[str, int] | None:
    """(host, process id) written in ``lock``, or None when it cannot be read."""
    try:
        host, pid = lock.read_text().split()
        return host, int(pid)
    except (OSError, ValueError):
        return None


def _is_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # a process of another user
        return True
    return True


@contextmanager
def _locked(option: str, path: Path) -> Iterator[None]:
    lock = lock_path(path)
    lock.parent.mkdir(parents=True, exist_ok=True)
    me = f"{socket.gethostname()} {os.getpid()}\n"
    for attempt in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = _holder(lock)
            stale = holder is not None and holder[0] == socket.gethostname() and not _is_running(holder[1])
            if stale and attempt == 0:  # left by a killed command: take it over
                lock.unlink(missing_ok=True)
                continue
            who = f"process {holder[1]} on {holder[0]}" if holder else "another command"
            raise ConfigError(f"{option}: {path} is being written by {who} (lock file {lock}); wait for it to "
                              f"finish or choose another --{option} (remove the lock file if no command is "
                              "writing it)") from None
        with os.fdopen(fd, "w") as file:
            file.write(me)
        break
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


@contextmanager
def claimed_outputs(paths: Mapping[str, Path | None], *, overwrite: bool) -> Iterator[None]:
    """Hold the outputs ``{option: path}`` (None: not written) for the ``with`` block: each locked, and
    refused when it exists and ``overwrite`` is False (a :class:`ConfigError` naming the option)."""
    with ExitStack() as stack:
        for option, path in paths.items():
            if path is None:
                continue
            stack.enter_context(_locked(option, path))
            if path.exists() and not overwrite:
                raise ConfigError(f"{option}: {path} exists; pass --overwrite to replace it, or choose another --{option}")
        yield


def write_atomically(path: Path, write: Callable[[Path], object]) -> Path:
    """Call ``write(temporary)`` (a path in ``path``'s folder with ``path``'s suffix) and rename the
    result to ``path``; the temporary file is removed if ``write`` fails. Returns ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path
