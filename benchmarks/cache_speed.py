"""Per-sample read time of ``ManiSkillH5Dataset`` on real demos, decoded-chunk cache off vs on, side by side.

    .venv/bin/python benchmarks/cache_speed.py --data runs/quickstart/demos [--samples 400 --cache-mb 0 2048]

Random sampling like training: without a cache each sample inflates whole gzip chunks for one frame.
"""

from __future__ import annotations

import argparse
import time

import torch

from incom.data import ManiSkillH5Dataset, find_h5_files


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--samples", type=int, default=400)
    p.add_argument("--passes", type=int, default=3,
                   help="passes over the same random indices (cache warms in 1)")
    p.add_argument("--cache-mb", type=float, nargs="+", default=[0, 2048])
    a = p.parse_args()
    torch.set_num_threads(1)
    files = find_h5_files(a.data)
    for mb in a.cache_mb:
        ds = ManiSkillH5Dataset(files, cache_mb=mb)
        idx = torch.randint(len(ds), (a.samples,), generator=torch.Generator().manual_seed(0)).tolist()
        for k in range(a.passes):
            t = time.perf_counter()
            for i in idx:
                ds[i]
            ms = (time.perf_counter() - t) / a.samples * 1e3
            print(f"cache {mb:6.0f} MB  pass {k}: {ms:5.1f} ms/sample  "
                  f"({len(ds)} samples in {len(files)} files)")


if __name__ == "__main__":
    main()
