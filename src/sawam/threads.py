"""How many torch threads a ``sawam`` command uses.

On a small CPU machine the worst case is oversubscription: two processes with two threads each on two cores
make torch's small ops ~50x slower (BENCHMARKS.md). So the default is never "all cores": it is the cores that are
free when the command starts (``os.cpu_count()`` minus the 1-minute load average, rounded), at least 1. An explicit
``--threads N`` (or ``SAWAM_THREADS``) wins, then ``OMP_NUM_THREADS`` as torch itself reads it.
"""
from __future__ import annotations

import os

ENV = "SAWAM_THREADS"


def free_cores() -> int:
    """Cores not busy with other work right now (>= 1)."""
    total = os.cpu_count() or 1
    try:
        busy = int(os.getloadavg()[0] + 0.5)
    except OSError:  # not available on this platform
        busy = 0
    return max(1, total - busy)


def choose_threads(explicit: int | None = None) -> tuple[int, str]:
    """The thread count and where it came from (``"--threads"``, ``SAWAM_THREADS``, ``OMP_NUM_THREADS`` or
    ``"free cores"``). Raises ``ValueError`` naming the setting for a count below 1 or not an integer."""
    for value, source in ((explicit, "--threads"), (os.environ.get(ENV), ENV),
                          (os.environ.get("OMP_NUM_THREADS"), "OMP_NUM_THREADS")):
        if value is None or value == "":
            continue
        try:
            n = int(value)
        except (TypeError, ValueError):
            raise ValueError(f"{source} must be a positive integer, got {value!r}") from None
        if n < 1:
            raise ValueError(f"{source} must be a positive integer, got {value!r}")
        return n, source
    return free_cores(), "free cores"


def apply_threads(explicit: int | None = None, announce=None) -> int:
    """Set torch's intra-op thread count from :func:`choose_threads`; ``announce(msg)`` is told the choice."""
    import torch  # lazy: `sawam presets` needs no torch

    n, source = choose_threads(explicit)
    torch.set_num_threads(n)
    if announce is not None:
        hint = "" if source == "--threads" else "; --threads N overrides"
        announce(f"sawam: {n} torch thread{'s' if n > 1 else ''} ({source}{hint})")
    return n
