"""Numerical settings shared by the exact models, and the CPU thread policy of the command line.

Thread policy (:func:`apply_thread_policy`, used by every ``phs-torch`` command): the number of torch
CPU threads is, in this order,

1. the ``--num_threads`` option of the command;
2. the ``PHS_TORCH_NUM_THREADS`` environment variable;
3. ``OMP_NUM_THREADS`` when it is set (torch read it at start-up: nothing is changed);
4. one thread on a machine (or container) with at most :data:`SMALL_MACHINE_CORES` usable cores,
   torch's own default (the number of physical cores) on larger ones.

On a small shared machine torch's default of one thread per core makes every Cholesky factorisation
wait for the busiest core; one thread is then the faster choice (the measurement is in docs/benchmarks.md).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager

__all__ = [
    "MAX_CHOLESKY_SIZE",
    "NUM_THREADS_ENV",
    "SMALL_MACHINE_CORES",
    "apply_thread_policy",
    "exact_computations",
    "resolve_num_threads",
    "usable_cores",
]

#: Cholesky is used for every matrix up to this size. gpytorch's default (800) would silently switch
#: the marginal likelihood to stochastic CG/Lanczos at N * n = 1000, which breaks L-BFGS.
MAX_CHOLESKY_SIZE = 10**9

#: the environment variable that sets the number of torch CPU threads of the ``phs-torch`` commands
NUM_THREADS_ENV = "PHS_TORCH_NUM_THREADS"

#: machines with at most this many usable cores get one thread by default
SMALL_MACHINE_CORES = 2


@contextmanager
def exact_computations() -> Iterator[None]:
    """Deterministic linear algebra: Cholesky solves and log-determinants, never CG or Lanczos."""
    import gpytorch  # here, not at the top: the command line reads this module's constants before any torch

    with ExitStack() as stack:
        stack.enter_context(gpytorch.settings.max_cholesky_size(MAX_CHOLESKY_SIZE))
        stack.enter_context(
            gpytorch.settings.fast_computations(covar_root_decomposition=False, log_prob=False, solves=False)
        )
        yield


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports one, else all)."""
    affinity = getattr(os, "sched_getaffinity", None)
    if affinity is not None:
        return max(1, len(affinity(0)))
    return max(1, os.cpu_count() or 1)


def _positive_int(value: object, source: str) -> int:
    try:
        number = int(str(value).strip())
    except ValueError:
        number = 0
    if isinstance(value, bool) or number < 1 or str(number) != str(value).strip():
        raise ValueError(f"{source}: must be a positive int (torch CPU threads); got {value!r}")
    return number


def resolve_num_threads(num_threads: int | None = None) -> int | None:
    """The number of threads the policy above gives (None: leave torch's setting as it is); a
    ``ValueError`` naming the option or the variable for anything but a positive int."""
    if num_threads is not None:
        return _positive_int(num_threads, "num_threads")
    env = os.environ.get(NUM_THREADS_ENV)
    if env is not None and env.strip():
        return _positive_int(env, NUM_THREADS_ENV)
    if os.environ.get("OMP_NUM_THREADS"):
        return None
    return 1 if usable_cores() <= SMALL_MACHINE_CORES else None


def apply_thread_policy(num_threads: int | None = None) -> int:
    """Set torch's CPU threads by the policy above; returns the number torch now uses."""
    import torch

    threads = resolve_num_threads(num_threads)
    if threads is not None:
        torch.set_num_threads(threads)
    return torch.get_num_threads()
