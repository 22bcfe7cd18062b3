"""Op-level profile of training steps on real batches: which aten ops (and input shapes) take the time.

    OMP_NUM_THREADS=1 python benchmarks/step_ops.py train-step --threads 1 --data runs/bench_demos \
        --set points.min_z=0.05 --set points.sampler=fps

Arguments are `incom bench train-step`'s (same policy, data and optimiser); two warm-up steps, then three
profiled. `incom bench train-step` splits a step by module; this splits it by op, for what a module spends on.
"""

from __future__ import annotations

import argparse
import sys

import torch

from incom import bench
from incom.train import make_optimizer

OPS = ("aten::mm", "aten::addmm", "aten::fill_", "aten::copy_")  # the matmuls, and the largest memory ops


def profile(args) -> torch.profiler.profile:
    torch.set_num_threads(args.threads or 1)
    torch.manual_seed(0)
    policy, dataset = bench._policy_and_data(args)
    policy.train()
    optimizer = make_optimizer([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    batch = next(bench._batches(policy, dataset, args))[0]
    for _ in range(2):
        bench._train_step(policy, optimizer, batch)
    cpu = [torch.profiler.ProfilerActivity.CPU]
    with torch.profiler.profile(activities=cpu, record_shapes=True) as prof:
        for _ in range(3):
            bench._train_step(policy, optimizer, batch)
    return prof


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bench.add_arguments(p)
    prof = profile(p.parse_args(sys.argv[1:]))
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
    shapes = prof.key_averages(group_by_input_shape=True)
    for name in OPS:
        rows = sorted((e for e in shapes if e.key == name), key=lambda e: -e.self_cpu_time_total)
        print(f"{name}: {sum(e.self_cpu_time_total for e in rows) / 3000:.1f} ms a step; largest by shape:")
        for e in rows[:8]:
            ms, calls = e.self_cpu_time_total / 3000, e.count / 3
            print(f"  {ms:7.1f} ms a step, {calls:.0f} calls, {e.input_shapes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
