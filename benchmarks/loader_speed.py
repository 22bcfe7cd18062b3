"""Samples/s of ``ManiSkillH5Dataset`` via a DataLoader (0 and 2 workers) on a synthetic 128x128 demo file.

    .venv/bin/python benchmarks/loader_speed.py [--episodes 4 --steps 100 --batch 16 --compression gzip]

The file is written with the tests' synthetic RecordEpisode-layout writer (gzip level 4 like RecordEpisode's
default when ``--compression gzip``), both Fetch cameras, 1024 points per sample.
"""

from __future__ import annotations

import argparse
import importlib.util
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from incom.data import ManiSkillH5Dataset

CONFTEST = Path(__file__).resolve().parents[1] / "tests" / "data" / "conftest.py"


def load_writer():
    spec = importlib.util.spec_from_file_location("incom_data_synth", CONFTEST)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.write_demo_h5


def measure(ds: ManiSkillH5Dataset, workers: int, batch: int, max_samples: int, shuffle: bool) -> float:
    loader = DataLoader(ds, batch_size=batch, shuffle=shuffle, num_workers=workers,
                        generator=torch.Generator().manual_seed(0), persistent_workers=False)
    it = iter(loader)
    next(it)  # worker start-up and first file open are not steady-state throughput
    n, t0 = 0, time.perf_counter()
    for b in tqdm(it, desc=f"{workers} workers", leave=False):
        n += len(b["proprio"])
        if n >= max_samples:
            break
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--samples", type=int, default=320, help="samples timed per setting")
    p.add_argument("--compression", choices=("gzip", "none"), default="gzip")
    p.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    p.add_argument("--cache-mb", type=int, default=2048, help="decoded-chunk cache per process (0 = off)")
    p.add_argument("--sequential", action="store_true", help="read in order instead of shuffled")
    args = p.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = load_writer()(Path(tmp) / "bench.h5", lengths=[args.steps] * args.episodes, img=128,
                             compression=None if args.compression == "none" else args.compression)
        ds = ManiSkillH5Dataset([path], n_points=1024, cache_mb=args.cache_mb)
        size_mb = path.stat().st_size / 2**20
        print(f"file: {args.episodes} episodes x {args.steps} steps, 2 cams 128x128, {args.compression}, "
              f"{size_mb:.0f} MB; batch {args.batch}, 1024 points, cache {args.cache_mb} MB, "
              f"{'sequential' if args.sequential else 'shuffled'}")
        for w in args.workers:
            rate = measure(ds, w, args.batch, args.samples, not args.sequential)
            print(f"workers={w}: {rate:.1f} samples/s")


if __name__ == "__main__":
    main()
