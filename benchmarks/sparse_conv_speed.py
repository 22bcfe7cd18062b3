"""Speed of the sparse 3D point encoder on CPU: forward and forward+backward ms at several batch sizes.

Two inputs: "surface" = points on a synthetic room's surfaces (floor, wall, table, boxes; what depth cameras
give), "volume" = ``incom.testing.random_batch``'s uniform-in-a-box points (a worst case: every coarse cell
full).
Usage: .venv/bin/python benchmarks/sparse_conv_speed.py [--threads 2] [--batch 1 8 64] [--repeats 5]
       [--channels 32 64 128] [--out-dim 256] [--kinds surface volume]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from tqdm import tqdm

from incom.model.points import SparsePointEncoder
from incom.model.sparse_conv import kernel_map
from incom.testing import random_batch


def _plane(n: int, origin, u, v, g: torch.Generator) -> torch.Tensor:
    a, b = torch.rand(n, 1, generator=g), torch.rand(n, 1, generator=g)
    return torch.tensor(origin) + a * torch.tensor(u) + b * torch.tensor(v)


def surface_cloud(B: int, N: int, seed: int = 0) -> torch.Tensor:
    """(B, N, 3) points on a 3 m x 3 m x 1.5 m room's surfaces, area-weighted, 5 mm noise, random table
    pose."""
    g = torch.Generator().manual_seed(seed)
    clouds = []
    for _ in range(B):
        tx, ty = (0.8 + 1.2 * torch.rand(2, generator=g).tolist()[0],
                  -0.8 + 1.0 * torch.rand(1, generator=g).item())
        planes = [((0, -1.5, 0), (3, 0, 0), (0, 3, 0)),  # floor
                  ((3, -1.5, 0), (0, 3, 0), (0, 0, 1.5)),  # back wall
                  ((0, 1.5, 0), (3, 0, 0), (0, 0, 1.5)),  # side wall
                  ((tx, ty, 0.75), (0.8, 0, 0), (0, 1.2, 0)),  # table top
                  ((tx, ty, 0.0), (0, 1.2, 0), (0, 0, 0.75)),  # table front
                  ((tx + 0.2, ty + 0.3, 0.95), (0.2, 0, 0), (0, 0.2, 0)),  # box top
                  ((tx + 0.2, ty + 0.3, 0.75), (0, 0.2, 0), (0, 0, 0.2))]  # box front
        area = torch.tensor([torch.linalg.cross(torch.tensor(u, dtype=torch.float),
                                                torch.tensor(v, dtype=torch.float)).norm()
                             for _, u, v in planes])
        which = torch.multinomial(area / area.sum(), N, replacement=True, generator=g)
        pts = torch.cat([_plane(int((which == i).sum()), *planes[i], g) for i in range(len(planes))])
        clouds.append(pts + 0.005 * torch.randn(N, 3, generator=g))
    return torch.stack(clouds)


def inputs(kind: str, B: int, N: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    if kind == "volume":
        b = random_batch(B, N=N)
        return b["point_cloud"], b["point_rgb"], b["point_mask"]
    pc = surface_cloud(B, N)
    return (pc, torch.rand(B, N, 3, generator=torch.Generator().manual_seed(1)),
            torch.ones(B, N, dtype=torch.bool))


def run(enc: SparsePointEncoder, pc, rgb, mask, backward: bool) -> None:
    if backward:
        enc.zero_grad(set_to_none=True)
        sum(t.feats.sum() for t in enc(pc, rgb, mask)).backward()
    else:
        with torch.no_grad():
            enc(pc, rgb, mask)


def time_ms(repeats: int, *run_args) -> tuple[float, float]:
    """Median wall and process-CPU ms; on a shared, loaded machine CPU time (1 thread) is the steadier one."""
    run(*run_args)  # warm-up (allocator, first-call paths)
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        run(*run_args)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def level_stats(enc: SparsePointEncoder, pc, rgb, mask) -> str:
    """Sites per sample and neighbours per site at each level (what the cost scales with)."""
    inputs_of_last_block = []
    hooks = [stage[-1].register_forward_hook(lambda m, a, o: inputs_of_last_block.append(a[0]))
             for stage in (enc.stem, enc.down1, enc.down2)]
    with torch.no_grad():
        enc(pc, rgb, mask)
    for h in hooks:
        h.remove()
    stats = []
    for i, x in enumerate(inputs_of_last_block):
        in_idx = kernel_map(x, 3)[0]
        stats.append(f"L{i}: {len(x.coords) / x.batch_size:.0f} sites/sample, "
                     f"{in_idx.numel() / len(x.coords):.1f} nbrs/site")
    return "; ".join(stats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--channels", type=int, nargs=3, default=[32, 64, 128])
    ap.add_argument("--out-dim", type=int, default=256)
    ap.add_argument("--kinds", nargs="+", choices=("surface", "volume"), default=["surface", "volume"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    enc = SparsePointEncoder(out_dim=args.out_dim, channels=tuple(args.channels))
    print(f"threads={args.threads} N={args.points} channels={tuple(args.channels)} out_dim={args.out_dim} "
          f"params={sum(p.numel() for p in enc.parameters()):,} loadavg={os.getloadavg()[0]:.1f} "
          f"(ms = median wall; cpu = process CPU time, all threads)")
    jobs = [(kind, B) for kind in args.kinds for B in args.batch]
    for kind, B in tqdm(jobs, desc="benchmark"):
        pc, rgb, mask = inputs(kind, B, args.points)
        f, fc = time_ms(args.repeats, enc, pc, rgb, mask, False)
        fb, fbc = time_ms(args.repeats, enc, pc, rgb, mask, True)
        tqdm.write(f"{kind:7s} B={B:3d}: forward {f:7.1f} ms (cpu {fc:7.1f})  forward+backward {fb:7.1f} ms "
                   f"(cpu {fbc:7.1f})  [{level_stats(enc, pc, rgb, mask)}]")


if __name__ == "__main__":
    main()
