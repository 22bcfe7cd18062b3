"""Training cost of InCoM configurations on real demos: ms per batch, forward per module and backward+step.

Every variant is the tiny preset plus ``--set``-style overrides, measured side by side in one process on the same
batch (median over repeats after warm-up). Module times come from forward hooks, so the decoder's figure is its
forward inside the flow loss; backward is reported as one number (autograd does not split it by module).
Usage: .venv/bin/python benchmarks/train_cost.py --data runs/quickstart/demos [--threads 2] [--batch-size 16]
       [--variant NAME KEY=VALUE ...]... [--md benchmarks/results/train_cost.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time

import torch
from torch.utils.data import default_collate
from tqdm import tqdm

from incom.config import parse_overrides
from incom.data import make_dataset
from incom.policies import make_policy

MODULES = ("vision", "points", "fusion", "idppm", "head.net")


def _timed_modules(policy) -> dict[str, list[float]]:
    """Forward hooks that append each module's wall time (s) per call."""
    times: dict[str, list[float]] = {name: [] for name in MODULES}
    for name in MODULES:
        module = policy.get_submodule(name)
        module.register_forward_pre_hook(lambda m, i, n=name: times[n].append(-time.perf_counter()))
        module.register_forward_hook(lambda m, i, o, n=name: times[n].__setitem__(-1, times[n][-1] + time.perf_counter()))
    return times


def measure(overrides: dict, batch: dict, repeats: int, warmup: int) -> dict[str, float]:
    torch.manual_seed(0)
    policy = make_policy("incom", "tiny", **overrides).train()
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4)
    times = _timed_modules(policy)
    fwd, bwd = [], []
    for _ in range(warmup + repeats):
        t0 = time.perf_counter()
        loss, _ = policy(batch)
        t1 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        opt.step()
        fwd.append(t1 - t0)
        bwd.append(time.perf_counter() - t1)
    ms = lambda xs: 1000 * statistics.median(xs[warmup:])
    flow_calls = len(times["head.net"]) // (warmup + repeats)  # the sampler is not used in training: 1 call
    out = {name: ms(times[name][::flow_calls] if flow_calls > 1 else times[name]) for name in MODULES}
    out.update(forward=ms(fwd), backward_step=ms(bwd), step=ms([f + b for f, b in zip(fwd, bwd)]),
               params_m=sum(p.numel() for p in policy.parameters()) / 1e6)
    return out


def real_batch(data: str, batch_size: int, n_points: int, proprio_dim: int) -> dict:
    cfg = make_policy("incom", "tiny", proprio_dim=proprio_dim, **{"points.n_points": n_points}).config
    dataset = make_dataset([data], cfg)
    g = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(dataset), generator=g)[:batch_size].tolist()
    return default_collate([dataset[i] for i in idx])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="demo folder (h5) to draw one training batch from")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=6)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--variant", nargs="+", action="append", metavar=("NAME", "KEY=VALUE"),
                   help="a named variant of the tiny preset (repeatable); default: the tiny preset alone")
    p.add_argument("--md", help="write the table (with command, commit, machine) here")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    variants = [(v[0], parse_overrides(v[1:])) for v in (args.variant or [["tiny"]])]
    proprio_dim = make_dataset([args.data], make_policy("incom", "tiny").config).proprio_dim
    batches: dict[int, dict] = {}
    rows = []
    for name, overrides in tqdm(variants, desc="variants"):
        n_points = overrides.get("points.n_points", 1024)
        if n_points not in batches:
            batches[n_points] = real_batch(args.data, args.batch_size, n_points, proprio_dim)
        rows.append((name, overrides, measure({"proprio_dim": proprio_dim, **overrides}, batches[n_points],
                                              args.repeats, args.warmup)))
    base = rows[0][2]["step"]
    head = "| variant | overrides | " + " | ".join(MODULES) + " | forward | backward+step | step | × first | M params |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, overrides, r in rows:
        sets = " ".join(f"{k}={v}" for k, v in overrides.items()) or "—"
        cells = " | ".join(f"{r[m]:.0f}" for m in (*MODULES, "forward", "backward_step", "step"))
        lines.append(f"| {name} | {sets} | {cells} | {r['step'] / base:.2f} | {r['params_m']:.2f} |")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    report = "\n".join([
        "# Training cost per batch (ms, median), tiny preset variants", "",
        f"Command: `{shlex.join([sys.executable.split('/')[-1], *sys.argv])}`", "",
        f"Commit {commit}; {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{args.threads} threads, batch {args.batch_size}, load average before {os.getloadavg()[0]:.2f}.", "",
        *lines, ""])
    print(report)
    if args.md:
        with open(args.md, "w") as f:
            f.write(report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
