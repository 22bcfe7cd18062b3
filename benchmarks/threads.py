"""Training-step time alone vs. beside one busy neighbour (a one-core Python spin loop), per thread setting.

    python benchmarks/threads.py [--repeats 8]     -> appended to benchmarks/results/threads.md

Each row is one ``incom bench train-step`` subprocess (tiny InCoM, synthetic batch 16), so the OpenMP settings
in its environment apply from the start. "auto" is the commands' default (``incom.threads``: the idle cores at
start-up, libgomp's own wait policy); "spinning"/"passive" rows force ``OMP_WAIT_POLICY``; ``--before SRC``
adds rows run with another checkout's ``src`` (e.g. a ``git worktree`` of the previous commit): its default,
2 threads and libgomp's own wait policy.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
INCOM = [sys.executable, "-m", "incom"]
ROWS = [  # (label, neighbour, --threads or None for auto, OMP_WAIT_POLICY, run the --before checkout)
    ("before: 2 threads, libgomp default", False, 2, None, True),
    ("2 threads, spinning", False, 2, "ACTIVE", False),
    ("2 threads, passive", False, 2, "PASSIVE", False),
    ("auto", False, None, None, False),
    ("before: 2 threads, libgomp default", True, 2, None, True),
    ("2 threads, spinning", True, 2, "ACTIVE", False),
    ("2 threads, passive", True, 2, "PASSIVE", False),
    ("1 thread", True, 1, "PASSIVE", False),
    ("auto", True, None, None, False),
]


def step_ms(threads: int | None, policy: str | None, repeats: int, src: str | None) -> tuple[float, int]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    if src:
        env["PYTHONPATH"] = src
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = INCOM + ["bench", "train-step", "--repeats", str(repeats), "--warmup", "2", "--json", str(out)]
        cmd += ["--threads", str(threads)] if threads else []
        subprocess.run(cmd, env=env, check=True, capture_output=True)
        r = json.loads(out.read_text())
    return r["step_ms"], r["threads"]


def spinner() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=8)
    p.add_argument("--before", help="src dir of the code to compare against (rows marked 'before')")
    args = p.parse_args()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            check=False).stdout.strip()
    lines = [(f"\n<!-- {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {commit}, "
              f"{os.cpu_count()} cores, load before {os.getloadavg()[0]:.1f}: "
              f"python {' '.join(sys.argv)} -->"),
             "| setting | neighbour | torch threads | ms/step (median) |", "|---|---|---|---|"]
    for label, busy, threads, policy, before in ROWS:
        if before and not args.before:
            continue
        proc = spinner() if busy else None
        try:
            time.sleep(1.0 if busy else 0.0)  # the neighbour is running before the step's threads are chosen
            ms, used = step_ms(threads, policy, args.repeats, args.before if before else None)
        finally:
            if proc is not None:
                proc.kill()
                proc.wait()
        lines.append(f"| {label} | {'one busy core' if busy else 'none'} | {used} | {ms:.0f} |")
        print(lines[-1], flush=True)
    with open(RESULTS / "threads.md", "a") as f:
        f.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
