"""Start-up times of the command line: ``phs-torch --help`` / ``--version``, ``import phs_torch``, and a fit's
time to its first output line.

Each figure is the median wall time of ``--repeats`` fresh Python processes (``python -m phs_torch ...``, so
an installed entry point is not needed); ``--load`` runs that many busy-looping processes beside them (a
loaded machine). The fit is ``phs-torch fit --config magnet_exact --model.init_args.recipe paper`` on 41
simulated points in a temporary folder; its time to first output is when its first line reaches stdout or
stderr (the process is stopped there, unless ``--full-fit`` lets it finish and reports its total too).

    python experiments/bench_cli_startup.py                 # quiet machine
    python experiments/bench_cli_startup.py --load 2        # two busy processes beside
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import selectors
import statistics
import subprocess
import sys
import tempfile
import time

FIT = ["fit", "--config", "magnet_exact", "--model.init_args.recipe", "paper", "--data.source_options",
       "{num_points: 41}", "--trainer.max_epochs", "1", "--known_system.system", "none"]


def _busy(stop) -> None:  # one loaded core
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def wall(args: list[str]) -> float:
    began = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True)
    return time.perf_counter() - began


def first_line(args: list[str], cwd: str, finish: bool) -> tuple[float, float | None, str]:
    """Seconds to the first line on stdout/stderr, the total (with ``finish``), and that line."""
    began = time.perf_counter()
    proc = subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    selector = selectors.DefaultSelector()
    selector.register(proc.stdout, selectors.EVENT_READ)
    selector.register(proc.stderr, selectors.EVENT_READ)
    line = ""
    while not line:
        for key, _ in selector.select():
            line = key.fileobj.readline()
            if line:
                break
        if proc.poll() is not None and not line:
            break
    first = time.perf_counter() - began
    if not finish:
        proc.kill()
        proc.wait()
        return first, None, line.strip()
    proc.communicate()
    return first, time.perf_counter() - began, line.strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--load", type=int, default=0, help="busy processes running beside the measurements")
    parser.add_argument("--full-fit", action="store_true", help="let the fit finish and report its total time")
    opts = parser.parse_args()
    env_python = [sys.executable]
    stop = multiprocessing.Event()
    workers = [multiprocessing.Process(target=_busy, args=(stop,), daemon=True) for _ in range(opts.load)]
    for w in workers:
        w.start()
    try:
        rows = {
            "phs-torch --help": [wall([*env_python, "-m", "phs_torch", "--help"]) for _ in range(opts.repeats)],
            "phs-torch --version": [wall([*env_python, "-m", "phs_torch", "--version"]) for _ in range(opts.repeats)],
            "import phs_torch": [wall([*env_python, "-c", "import phs_torch"]) for _ in range(opts.repeats)],
            "import torch (reference)": [wall([*env_python, "-c", "import torch"]) for _ in range(opts.repeats)],
        }
        fits = []
        for _ in range(max(1, opts.repeats // 2)):
            with tempfile.TemporaryDirectory() as tmp:
                fits.append(first_line([*env_python, "-m", "phs_torch", *FIT], tmp, opts.full_fit))
    finally:
        stop.set()
        for w in workers:
            w.join()
    print(f"{os.cpu_count()} cores, {opts.load} busy process(es) beside; median of {opts.repeats} runs")
    for name, times in rows.items():
        print(f"  {name:28s} {statistics.median(times):6.2f} s   (min {min(times):.2f}, max {max(times):.2f})")
    print(f"  {'fit: first output line':28s} {statistics.median(f[0] for f in fits):6.2f} s   ({fits[0][2][:70]!r})")
    if opts.full_fit:
        print(f"  {'fit: total':28s} {statistics.median(f[1] for f in fits):6.2f} s")


if __name__ == "__main__":
    main()
