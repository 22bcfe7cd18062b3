"""``incom bench latency``: encoder / decoder-step / chunk timings, side by side in one run, with peak memory.

Each policy is measured in its own fresh process (so peak memory is its own); figures are medians after warm-up.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import sys
import time

import torch

from incom.batch import batch_to
from incom.model.flow import glob_kwargs


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", required=True)
    lat = sub.add_parser("latency", help="ms per action chunk (InCoM encode-once vs re-encode, baselines)")
    lat.add_argument("--preset", default="tiny", choices=["tiny", "paper"])
    lat.add_argument("--device", default="cpu")
    lat.add_argument("--policies", nargs="+", default=["incom"],
                     help="policies to time side by side, e.g. incom dp act dspv2 wbvima")
    lat.add_argument("--repeats", type=int, default=30)
    lat.add_argument("--warmup", type=int, default=3)
    lat.add_argument("--threads", type=int, default=2)
    lat.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    lat.add_argument("--compile", action="store_true", help="also time torch.compile'd decoder (checked equal)")
    lat.add_argument("--json", dest="json_path", help="write the figures here")
    lat.add_argument("--md", dest="md_path", help="write the table (with command, machine and load) here")


def median_ms(fn, repeats: int, warmup: int, sync) -> float:
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


def observation(policy, device):
    from incom.testing import random_batch

    c = policy.config
    n_points = getattr(getattr(c, "points", None), "n_points", 1024)
    obs = random_batch(1, A=c.action_dim, S=c.proprio_dim, V=len(c.cameras), H=c.history, Tp=c.horizon,
                       img=128, N=n_points, with_targets=False)
    return batch_to(obs, device)


def _peak_mb(device) -> float:
    if str(device).startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def measure(name: str, preset: str, device: str, repeats: int, warmup: int, threads: int, dtype: str,
            compile_: bool) -> dict:
    from incom.policies import make_policy

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    policy = make_policy(name, preset).to(device).eval()
    obs = observation(policy, device)
    sync = torch.cuda.synchronize if str(device).startswith("cuda") else (lambda: None)
    autocast = torch.autocast(device_type=str(device).split(":")[0], dtype=torch.bfloat16,
                              enabled=dtype == "bfloat16")
    if str(device).startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    out = {"policy": name, "preset": preset, "device": str(device), "dtype": dtype,
           "params_m": sum(p.numel() for p in policy.parameters()) / 1e6}
    with torch.no_grad(), autocast:
        out["chunk_ms"] = median_ms(lambda: policy.predict_action_chunk(obs), repeats, warmup, sync)
        if hasattr(policy, "encode") and hasattr(policy.head, "net"):
            out.update(incom_breakdown(policy, obs, repeats, warmup, sync, compile_))
    out["peak_mem_mb"] = _peak_mb(device)
    return out


def incom_breakdown(policy, obs, repeats, warmup, sync, compile_) -> dict:
    """Encoder ms, one decoder step ms, and the chunk if the observation were re-encoded at every flow step."""
    norm = policy._normalized(obs)
    enc = policy.encode(obs, norm)
    head = policy.head
    a = torch.randn(1, head.horizon, head.layout.dim, device=enc["cond"].device)
    t = torch.zeros(1, device=a.device)
    ctx = head.net.prepare(enc["cond"], enc["cond_mask"])  # once per chunk, as the sampler does
    kw = glob_kwargs(enc.get("glob"))

    def reencode_chunk():
        x = a
        for i in range(head.steps):
            e = policy.encode(obs, policy._normalized(obs))
            x = x + head.net(x, t + i / head.steps, e["cond"], e["cond_mask"], **kw) / head.steps
        return x

    res = {
        "encode_ms": median_ms(lambda: policy.encode(obs, policy._normalized(obs)), repeats, warmup, sync),
        "decode_step_ms": median_ms(lambda: head.net(a, t, enc["cond"], enc["cond_mask"], ctx=ctx, **kw), repeats,
                                    warmup, sync),
        "reencode_chunk_ms": median_ms(reencode_chunk, max(5, repeats // 3), 1, sync),
        "flow_steps": head.steps,
    }
    if compile_:
        eager = head.net(a, t, enc["cond"], enc["cond_mask"], ctx=ctx, **kw)
        compiled = torch.compile(head.net)
        got = compiled(a, t, enc["cond"], enc["cond_mask"], ctx=ctx, **kw)
        res["compile_max_abs_diff"] = float((got - eager).abs().max())
        res["compiled_decode_step_ms"] = median_ms(lambda: compiled(a, t, enc["cond"], enc["cond_mask"], ctx=ctx, **kw),
                                                   repeats, warmup, sync)
    return res


def _worker(queue, kwargs):
    try:
        queue.put(measure(**kwargs))
    except Exception as e:  # report, don't hang the parent
        queue.put({"policy": kwargs["name"], "error": f"{type(e).__name__}: {e}"})


def run_isolated(**kwargs) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_worker, args=(queue, kwargs))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def table(rows: list[dict]) -> str:
    ref = next((r["chunk_ms"] for r in rows if r.get("policy") == "dp" and "chunk_ms" in r), None)
    lines = ["| policy | chunk ms | encode ms | decode step ms | re-encode chunk ms | peak MB | vs DP |",
             "|---|---|---|---|---|---|---|"]
    fmt = lambda v: f"{v:.1f}" if isinstance(v, float) else "-"
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['policy']} | error: {r['error']} |||||")
            continue
        ratio = f"{ref / r['chunk_ms']:.1f}x faster" if ref else "-"
        lines.append(f"| {r['policy']} | {fmt(r['chunk_ms'])} | {fmt(r.get('encode_ms'))} | "
                     f"{fmt(r.get('decode_step_ms'))} | {fmt(r.get('reencode_chunk_ms'))} | "
                     f"{fmt(r['peak_mem_mb'])} | {ratio} |")
    return "\n".join(lines)


def main(args) -> int:
    rows = []
    for name in args.policies:
        rows.append(run_isolated(name=name, preset=args.preset, device=args.device, repeats=args.repeats,
                                 warmup=args.warmup, threads=args.threads, dtype=args.dtype,
                                 compile_=args.compile))
        print(f"measured {name}", file=sys.stderr)
    print(table(rows))
    incom = next((r for r in rows if r.get("policy") == "incom" and "chunk_ms" in r), None)
    if incom:
        print(f"\nInCoM encode-once vs re-encode per flow step: {incom['reencode_chunk_ms'] / incom['chunk_ms']:.1f}x")
    result = {"command": " ".join(sys.argv), "threads": args.threads, "rows": rows}
    if incom:  # the flat keys the issue names, for the InCoM row
        result.update({k: incom[k] for k in ("encode_ms", "decode_step_ms", "chunk_ms", "reencode_chunk_ms")})
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump(result, f, indent=2)
    if args.md_path:
        load = " ".join(f"{x:.1f}" for x in os.getloadavg())
        header = (f"<!-- {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}: {result['command']} | "
                  f"{platform.machine()}, {os.cpu_count()} cores, {args.threads} torch threads, "
                  f"load average {load} -->")
        with open(args.md_path, "w") as f:
            f.write(f"{header}\n\n{table(rows)}\n")
    return 1 if any("error" in r for r in rows) else 0
