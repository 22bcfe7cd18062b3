"""What Sinkhorn's tolerance check costs: ms a call and iterations run, by ``check_every`` (issue 26 item 4).

    python benchmarks/sinkhorn_speed.py --device cuda            # on a GPU: the check is a sync each time
    python benchmarks/sinkhorn_speed.py --device cpu --repeats 5

Costs are DARM's (C = 1 - softmax(sharpness * randn), eps 0.05, tol 1e-3, float32); sharpness 3-10 gives the
peaked maps of a trained A_geo, which need tens to hundreds of iterations. Shapes: (batch, voxels, patches) of
one level, the tiny preset's and the paper preset's. Alternates the cadences within each repeat, so drift on
a shared machine falls on all of them alike; prints a markdown table (median ms a call).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from incom.model import sinkhorn as sk

SHAPES = ((16, 32, 72), (4, 512, 512))


def cost(shape, sharpness, device) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return (1 - (sharpness * torch.randn(*shape, generator=g)).softmax(-1)).to(device)


def timed(c: torch.Tensor, every: int) -> float:
    sync = torch.cuda.synchronize if c.device.type == "cuda" else (lambda: None)
    sync()
    t = time.perf_counter()
    sk.sinkhorn(c, check_every=every)
    sync()
    return (time.perf_counter() - t) * 1e3


def iterations(c: torch.Tensor, every: int) -> int:
    calls, matvec = [], sk._matvec
    sk._matvec = lambda m, v: calls.append(1) or matvec(m, v)
    try:
        sk.sinkhorn(c, check_every=every)
    finally:
        sk._matvec = matvec
    return (len(calls) - 1) // 2


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--check-every", type=int, nargs="+", default=[1, 4, 8, 16])
    p.add_argument("--sharpness", type=float, nargs="+", default=[3.0, 10.0])
    p.add_argument("--repeats", type=int, default=20)
    a = p.parse_args()
    print(f"device {a.device} ({torch.cuda.get_device_name() if a.device == 'cuda' else 'cpu'}), "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, median of {a.repeats}\n")
    print("| batch × voxels × patches | sharpness | check_every | iterations | ms a call |")
    print("|---|---|---|---|---|")
    for shape in SHAPES:
        for s in a.sharpness:
            c = cost(shape, s, a.device)
            ms = {k: [] for k in a.check_every}
            for k in a.check_every:  # warm-up: kernels, allocator
                timed(c, k)
            for _ in range(a.repeats):
                for k in a.check_every:
                    ms[k].append(timed(c, k))
            for k in a.check_every:
                print(f"| {' × '.join(map(str, shape))} | {s:g} | {k} | {iterations(c, k)} | "
                      f"{statistics.median(ms[k]):.2f} |")


if __name__ == "__main__":
    main()
