"""How many CPU threads torch uses: the cores that are idle now, not all of them.

An OpenMP team as wide as the machine collapses when another process holds one of its cores: every parallel
region waits for the descheduled thread. So commands default to the cores idle at start-up (sampled from
/proc/stat), at least one; ``--threads N`` overrides. OpenMP's wait policy is left to libgomp: PASSIVE threads
made a step ~1.8x slower on an idle machine, ACTIVE ones spin a core even between steps, which a neighbour
starting later would lose (``benchmarks/threads.py``; ``OMP_WAIT_POLICY=ACTIVE`` is the user's to choose).
"""

from __future__ import annotations

import math
import os
import time


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask; containers often restrict it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _cpu_times() -> tuple[int, int] | None:
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return sum(fields), fields[3] + (fields[4] if len(fields) > 4 else 0)  # total, idle + iowait


def idle_cores(window_s: float = 0.3) -> float | None:
    """Cores' worth of idle CPU over the next ``window_s`` seconds (None where /proc/stat is unreadable)."""
    before = _cpu_times()
    time.sleep(window_s)
    after = _cpu_times()
    if before is None or after is None or after[0] == before[0]:
        return None
    return (os.cpu_count() or 1) * (after[1] - before[1]) / (after[0] - before[0])


def env_threads() -> int | None:
    """``OMP_NUM_THREADS`` when it is a positive integer: a user who exported it chose the count."""
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    return int(value) if value.isdigit() and int(value) >= 1 else None


def auto_threads() -> int:
    """``OMP_NUM_THREADS`` if set, else the idle cores rounded to the nearest whole core, between 1 and the
    usable cores."""
    if env_threads() is not None:
        return env_threads()
    n, idle = usable_cores(), idle_cores()
    return n if idle is None else max(1, min(n, math.floor(idle + 0.5)))


def set_threads(requested: int | None = None) -> int:
    """Set torch's intra-op threads to ``requested`` (>= 1) or ``auto_threads()``; return the count."""
    import torch
    if requested is not None and requested < 1:
        raise ValueError(f"--threads must be >= 1, got {requested}")
    n = requested or auto_threads()
    torch.set_num_threads(n)
    return n


def add_threads_argument(p) -> None:
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: $OMP_NUM_THREADS, else the cores idle at start-up, "
                   "at least 1)")
