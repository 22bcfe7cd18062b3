"""``incom bench latency``: encoder / decoder-step / chunk timings, side by side in one run, with peak memory.
``incom bench train-step``: training throughput of one policy (loader, forward, backward, optimiser, modules).

Latency measures each policy in its own fresh process (so peak memory is its own); train-step runs in-process.
Figures are medians after warm-up.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

from incom.batch import batch_to, example_batch
from incom.config import parse_overrides
from incom.model.flow import glob_kwargs
from incom.threads import set_threads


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
    lat.add_argument("--compile", action="store_true",
                     help="also time torch.compile'd decoder (checked equal)")
    lat.add_argument("--cuda-graph", action="store_true",
                     help="CUDA only: also time InCoM's K decoder steps replayed from one captured "
                          "CUDA graph")
    lat.add_argument("--json", dest="json_path", help="write the figures here")
    lat.add_argument("--md", dest="md_path", help="write the table (with command, machine and load) here")
    ts = sub.add_parser("train-step", help="ms per training step: loader, forward, backward, optimiser")
    ts.add_argument("--policy", default="incom", help="registered policy name")
    ts.add_argument("--preset", default="tiny", choices=["tiny", "paper"])
    ts.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="policy config override, dotted keys, JSON values (repeatable)")
    ts.add_argument("--batch-size", type=int, default=16)
    ts.add_argument("--data", help="demo folder: time its batches through a DataLoader (default: synthetic)")
    ts.add_argument("--num-workers", type=int, default=0, help="DataLoader workers with --data")
    ts.add_argument("--after-epoch", action="store_true",
                    help="with --data: draw one epoch of batches before timing (the steady state of a run, "
                         "whose sample cache is warm after its first epoch)")
    ts.add_argument("--no-point-plan", dest="point_plan", action="store_false",
                    help="batches without the sparse encoder's per-sample index plan, so the step computes "
                         "it (as every step did before issue 26); default: as incom train batches them")
    ts.add_argument("--repeats", type=int, default=10)
    ts.add_argument("--warmup", type=int, default=2)
    ts.add_argument("--threads", type=int, default=None,
                    help="default: the cores idle at start-up (incom.threads)")
    ts.add_argument("--compile", nargs="+", default=[], metavar="SUBMODULE",
                    help="torch.compile these submodules in place (dotted names, e.g. head.net vision); the "
                         "warm-up steps then include the compilation")
    ts.add_argument("--json", dest="json_path", help="write the figures (with command, machine, load) here")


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


def observation(policy, device, batch_size: int = 1, with_targets: bool = False):
    obs = example_batch(policy.config.batch_spec(), batch_size, image_size=128, with_targets=with_targets)
    return batch_to(obs, device)


def _peak_mb(device) -> float:
    if str(device).startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def measure(name: str, preset: str, device: str, repeats: int, warmup: int, threads: int, dtype: str,
            compile_: bool, cuda_graph: bool = False) -> dict:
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
            out.update(incom_breakdown(policy, obs, repeats, warmup, sync, compile_, cuda_graph))
    out["peak_mem_mb"] = _peak_mb(device)
    return out


def incom_breakdown(policy, obs, repeats, warmup, sync, compile_, cuda_graph=False) -> dict:
    """Encoder ms, one decoder step ms (the sampler's: DCFM's Euler plan where it applies), and the chunk if
    the observation were re-encoded at every flow step."""
    encode = lambda: policy.encode(obs, policy._normalized(obs), with_losses=False)
    enc = encode()
    head = policy.head
    a = torch.randn(1, head.horizon, head.layout.dim, device=enc["cond"].device)
    t = torch.zeros(1, device=a.device)
    ctx = head.net.prepare(enc["cond"], enc["cond_mask"])  # once per chunk, as the sampler does
    kw = glob_kwargs(enc.get("glob"))
    step = head._velocity_net(enc["cond"], enc["cond_mask"], enc.get("glob"))

    def reencode_chunk():
        x = a
        for i in range(head.steps):
            e = encode()
            x = x + head._velocity_net(e["cond"], e["cond_mask"], e.get("glob"))(i, x) / head.steps
        return x

    res = {
        "encode_ms": median_ms(encode, repeats, warmup, sync),
        "decode_step_ms": median_ms(lambda: step(0, a), repeats, warmup, sync),
        "reencode_chunk_ms": median_ms(reencode_chunk, max(5, repeats // 3), 1, sync),
        "flow_steps": head.steps,
    }
    if cuda_graph:
        res.update(cuda_graph_decode(head, step, a, repeats, warmup))
    if compile_:
        eager = head.net(a, t, enc["cond"], enc["cond_mask"], ctx=ctx, **kw)
        compiled = torch.compile(head.net)
        got = compiled(a, t, enc["cond"], enc["cond_mask"], ctx=ctx, **kw)
        res["compile_max_abs_diff"] = float((got - eager).abs().max())
        res["compiled_decode_step_ms"] = median_ms(
            lambda: compiled(a, t, enc["cond"], enc["cond_mask"], ctx=ctx, **kw), repeats, warmup, sync)
    return res


def cuda_graph_decode(head, step, a: torch.Tensor, repeats: int, warmup: int) -> dict:
    """The K Euler steps for one fixed conditioning, captured once as a CUDA graph and replayed: what the
    decoder costs without per-kernel launch overhead (the encoder and the plan's set-up stay eager)."""
    static_a = a.clone()
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):  # warm-up off the capture stream, as torch.cuda.graphs asks
        for _ in range(3):
            head.integrate(step, static_a)
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        static_out = head.integrate(step, static_a)
    graph.replay()
    diff = float((static_out - head.integrate(step, a)).abs().max())
    eager_ms = median_ms(lambda: head.integrate(step, a), repeats, warmup, torch.cuda.synchronize)
    return {"graph_decode_ms": median_ms(graph.replay, repeats, warmup, torch.cuda.synchronize),
            "eager_decode_ms": eager_ms, "graph_max_abs_diff": diff}


def _worker(queue, kwargs):
    try:
        queue.put(measure(**kwargs))
    except Exception as e:  # noqa: BLE001 -- any failure becomes this row's error; don't hang the parent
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
    return train_step_main(args) if args.bench == "train-step" else latency_main(args)


def latency_main(args) -> int:
    if args.cuda_graph and not str(args.device).startswith("cuda"):
        raise ValueError(f"--cuda-graph needs --device cuda, got --device {args.device}")
    rows = []
    for name in args.policies:
        rows.append(run_isolated(name=name, preset=args.preset, device=args.device, repeats=args.repeats,
                                 warmup=args.warmup, threads=args.threads, dtype=args.dtype,
                                 compile_=args.compile, cuda_graph=args.cuda_graph))
        print(f"measured {name}", file=sys.stderr)
    print(table(rows))
    incom = next((r for r in rows if r.get("policy") == "incom" and "chunk_ms" in r), None)
    if incom:
        print("\nInCoM encode-once vs re-encode per flow step: "
              f"{incom['reencode_chunk_ms'] / incom['chunk_ms']:.1f}x")
    if incom and "graph_decode_ms" in incom:
        print(f"InCoM decoder, {incom['flow_steps']} steps: {incom['eager_decode_ms']:.1f} ms eager, "
              f"{incom['graph_decode_ms']:.1f} ms as one CUDA graph "
              f"(max |diff| {incom['graph_max_abs_diff']:.1e})")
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


# --- incom bench train-step ------------------------------------------------------------------------------
SCOPE = "incom.bench::"  # profiler range names: SCOPE + top-level child name
BACKWARD_NODE = "autograd::engine::evaluate_function: "


def _plausible_stats(config) -> dict:
    A, S = config.action_dim, config.proprio_dim
    return {"action_low": -torch.ones(A), "action_high": torch.ones(A), "proprio_mean": torch.zeros(S),
            "proprio_std": torch.ones(S)}


def _policy_and_data(args):
    """The policy with a fitted normaliser, and the --data dataset (None: synthetic batches)."""
    from incom import data
    from incom.policies import make_policy

    overrides = parse_overrides(args.set)
    policy = make_policy(args.policy, args.preset, **overrides)
    if args.data is None:
        policy.set_normalization(_plausible_stats(policy.config))
        return policy, None
    planned = args.point_plan and policy.config.batch_spec().sample_plan is not None
    dataset = data.make_dataset([Path(args.data)], policy.config, **({"plans": True} if planned else {}))
    dim = getattr(dataset, "proprio_dim", None)
    if dim not in (None, policy.config.proprio_dim) and "proprio_dim" not in overrides:  # as incom train does
        policy = make_policy(args.policy, args.preset, **{**overrides, "proprio_dim": dim})
    stats = dataset.stats() if hasattr(dataset, "stats") else _plausible_stats(policy.config)
    policy.set_normalization(stats)
    return policy, dataset


def planned_batch(batch: dict, planner) -> dict:
    """``batch`` as incom train hands it over: each sample planned alone (as its dataset does), collated."""
    samples = [{k: v[i] for k, v in batch.items()} for i in range(batch["proprio"].shape[0])]
    return planner.collate([planner(sample) for sample in samples])


def _batches(policy, dataset, args):
    """Endless (batch, ms spent waiting for it): one synthetic batch over and over, or --data's DataLoader;
    with the per-sample point plans incom train's batches carry (unless --no-point-plan)."""
    from incom.train import ResumableBatchSampler, collate_fn

    planner = policy.config.batch_spec().sample_plan if args.point_plan else None
    if dataset is None:
        batch = observation(policy, "cpu", args.batch_size, with_targets=True)
        batch = batch if planner is None else planned_batch(batch, planner)
        while True:
            yield batch, 0.0
    from torch.utils.data import DataLoader

    sampler = ResumableBatchSampler(len(dataset), args.batch_size, seed=0)  # endless, as incom train's
    collate = collate_fn(policy.config) if args.point_plan else None
    loader = iter(DataLoader(dataset, batch_sampler=sampler, num_workers=args.num_workers,
                             collate_fn=collate))
    if args.after_epoch:
        from tqdm import tqdm
        for _ in tqdm(range(sampler.per_epoch), desc="first epoch (untimed)", leave=False):
            next(loader)
    while True:
        t0 = time.perf_counter()
        batch = next(loader)
        yield batch, (time.perf_counter() - t0) * 1000


def compile_submodules(policy, names: list[str]) -> None:
    """``torch.compile`` each named submodule in place (``nn.Module.compile``); an unknown name is an error
    that lists the top-level ones."""
    for name in names:
        try:
            policy.get_submodule(name).compile()
        except AttributeError:
            top = ", ".join(n for n, _ in policy.named_children())
            raise ValueError(f"--compile {name}: {type(policy).__name__} has no such submodule "
                             f"(top level: {top})") from None


def _train_step(policy, optimizer, batch) -> dict:
    """One step as incom train takes it (gradients clipped at its default norm 1); ms per phase."""
    t0 = time.perf_counter()
    loss, _ = policy(batch)
    t1 = time.perf_counter()
    loss.backward()
    t2 = time.perf_counter()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    t3 = time.perf_counter()
    return {"forward_ms": (t1 - t0) * 1000, "backward_ms": (t2 - t1) * 1000, "optimizer_ms": (t3 - t2) * 1000}


def _medians(steps: list[dict]) -> dict:
    return {key: statistics.median(step[key] for step in steps) for key in steps[0]}


class _Scope:
    """A profiler range from the first call into a child's modules until it returns (inner calls nest)."""

    def __init__(self, name: str):
        self.name, self.depth, self.range = SCOPE + name, 0, None

    def enter(self, *_):
        if self.depth == 0:
            self.range = torch.profiler.record_function(self.name).__enter__()
        self.depth += 1

    def exit(self, *_):
        self.depth -= 1
        if self.depth == 0:
            self.range.__exit__(None, None, None)


@contextlib.contextmanager
def _module_scopes(policy):
    """Hooks on every module of each top-level child; they only open and close profiler ranges."""
    handles = []
    for name, child in policy.named_children():
        scope = _Scope(name)
        for module in child.modules():
            handles.append(module.register_forward_pre_hook(scope.enter))
            handles.append(module.register_forward_hook(scope.exit, always_call=True))
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


def _scope_of(event) -> str | None:
    while event is not None and not event.name.startswith(SCOPE):
        event = event.cpu_parent
    return None if event is None else event.name[len(SCOPE):]


def _per_module(events, names: list[str]) -> dict[str, dict]:
    """Forward ms = the child's profiler ranges; backward ms = the autograd nodes its forward ops created."""
    out = {name: {"forward_ms": 0.0, "backward_ms": 0.0} for name in names}
    owner, backward = {}, []
    for e in sorted(events, key=lambda e: e.time_range.start):
        if e.name.startswith(BACKWARD_NODE):
            backward.append(e)
        elif e.name.startswith(SCOPE):
            out[e.name[len(SCOPE):]]["forward_ms"] += e.cpu_time_total / 1000
        elif e.sequence_nr >= 0 and not backward:  # composite ops record a node's number before its maker
            owner[e.sequence_nr] = _scope_of(e)
    last = None
    for e in backward:
        # AccumulateGrad has no sequence number; the engine runs it right after the node that fed it.
        if not e.name.endswith("AccumulateGrad"):
            last = owner.get(e.sequence_nr)
        if last is not None:
            out[last]["backward_ms"] += e.cpu_time_total / 1000
    return out


def _profiled_step(policy, optimizer, batch) -> tuple[dict, dict]:
    names = [name for name, _ in policy.named_children()]
    cpu = [torch.profiler.ProfilerActivity.CPU]
    with _module_scopes(policy), torch.profiler.profile(activities=cpu) as prof:
        phases = _train_step(policy, optimizer, batch)
    modules = _per_module(prof.events(), names)
    for name, child in policy.named_children():
        modules[name]["params_m"] = sum(p.numel() for p in child.parameters()) / 1e6
    return phases, modules


def _module_profile(policy, optimizer, batch) -> dict:
    step, modules = _profiled_step(policy, optimizer, batch)
    outside = {key: step[key] - sum(m[key] for m in modules.values())
               for key in ("forward_ms", "backward_ms")}
    return {"profiled_step": step, "modules": modules, "outside_modules": outside}


def train_step_table(r: dict) -> str:
    source = f"--data {r['data']} ({r['num_workers']} workers)" if r["data"] else "one synthetic batch"
    source += "" if r.get("point_plan", True) else ", no point plan"
    phases = (("loader_ms", "loader (wait for the batch)"), ("forward_ms", "forward (loss)"),
              ("backward_ms", "backward"), ("optimizer_ms", "optimiser (clip + Adam + zero_grad)"),
              ("step_ms", "step"))
    lines = [(f"incom bench train-step: {r['policy']} {r['preset']} ({r['params_m']:.2f} M params), batch "
              f"{r['batch_size']}, {source}, torch threads {r['threads']}; median of {r['repeats']} steps "
              f"after {r['warmup']} warm-up"), "", "| phase | ms |", "|---|---|"]
    lines += [f"| {label} | {r[key]:.1f} |" for key, label in phases]
    lines += [f"\nsamples/s: {r['samples_per_s']:.1f}"]
    if r["modules"] is None:
        return "\n".join(lines + ["", "(no per-module profile: compiled submodules hide their calls)"])
    lines += ["", ("One profiled step (profiler overhead included), per top-level module: forward = time "
                   "inside calls to its modules, backward = its autograd nodes"), "",
              "| module | params M | forward ms | backward ms |", "|---|---|---|---|"]
    rows = [(name, f"{m['params_m']:.3f}", m) for name, m in r["modules"].items()]
    rows += [("(outside these modules)", "-", r["outside_modules"]),
             ("profiled step", "-", r["profiled_step"])]
    lines += [f"| {name} | {params} | {m['forward_ms']:.2f} | {m['backward_ms']:.2f} |"
              for name, params, m in rows]
    return "\n".join(lines)


def train_step_main(args) -> int:
    """Phases: medians of unprofiled steps. Modules: one profiled step; a module another top-level child calls
    counts in both, and work a child's methods do outside its modules' calls (FlowHead.loss) is outside."""
    load = os.getloadavg()
    for flag in ("repeats", "batch_size"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    from incom.train import make_optimizer

    args.threads = set_threads(args.threads)
    torch.manual_seed(0)
    policy, dataset = _policy_and_data(args)
    policy.train()
    compile_submodules(policy, args.compile)
    optimizer = make_optimizer((p for p in policy.parameters() if p.requires_grad), lr=1e-4)  # train's --lr
    batches = _batches(policy, dataset, args)
    steps = []
    for i in range(args.warmup + args.repeats):
        batch, loader_ms = next(batches)
        phases = _train_step(policy, optimizer, batch)
        if i >= args.warmup:
            steps.append({"loader_ms": loader_ms, **phases})
    result = {"command": " ".join(sys.argv), "policy": args.policy, "preset": args.preset, "set": args.set,
              "batch_size": args.batch_size, "data": args.data, "num_workers": args.num_workers,
              "after_epoch": args.after_epoch, "point_plan": args.point_plan, "compile": args.compile,
              "repeats": args.repeats, "warmup": args.warmup, "threads": args.threads,
              "torch": torch.__version__,
              "machine": {"processor": platform.processor(), "machine": platform.machine(),
                          "cpu_count": os.cpu_count()},
              "load_average_start": list(load),
              "params_m": sum(p.numel() for p in policy.parameters()) / 1e6, **_medians(steps)}
    result["step_ms"] = sum(result[k] for k in ("loader_ms", "forward_ms", "backward_ms", "optimizer_ms"))
    result["samples_per_s"] = args.batch_size / (result["step_ms"] / 1000)
    no_profile = {"profiled_step": None, "modules": None, "outside_modules": None}  # its scopes break compile
    result |= no_profile if args.compile else _module_profile(policy, optimizer, next(batches)[0])
    print(train_step_table(result))
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump(result, f, indent=2)
    return 0
