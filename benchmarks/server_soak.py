"""Policy-server soak on loopback: a one-client baseline, then N clients (default 4) held for minutes.

`incom serve` runs as a child process (as for a robot) on a tiny random InCoM policy with a fitted normaliser;
each client is its own process sending tiny-preset-sized observations (2 x 3x128x128 images, depth, camera
geometry, 1024 points) back to back through `incom.client.PolicyClient`, with the executed actions of the
previous chunk and an episode reset every `--reset-every` requests. Recorded: every request's latency (client
round trip) with its time and the server's own `infer_ms + prep_ms`, every error, and the server's RSS, open
fds and threads once a second. Written: a JSON, a PNG (p50/p99 per window over time, requests/s per client,
RSS) and a markdown summary on stdout.

The goal (issue 22 item 6) and how it is judged:
- latency: ``p99_load <= 2 * p99_one + (n - 1) * c``, where ``c`` is the server's mean compute per request in
  the load phase (``infer_ms + prep_ms`` as it reports them). One model serves requests one at a time, so a
  request from one of n back-to-back clients waits on average for the n - 1 others' compute before its own:
  that wait is the policy's own compute share, the rest must stay within 2x the one-client p99.
- RSS flat: after ``--warmup-s`` into the load phase, the median RSS of the last quarter (at most 30 s) minus
  that of the first is at most max(2 MiB, 1 %); the least-squares slope is reported too.
- zero errors: error replies, connection failures and the server's "inference failed" log lines all count.
- no client starved: each client's request count is reported (fair FIFO serving gives equal counts).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/server_soak.py [--baseline-s 60] [--load-s 300] \
        [--clients 4] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import Self

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
READY = re.compile(r"ready ws://[^:]+:(\d+)")
OBS_KEYS = ("images", "depth", "intrinsics", "cam_to_base", "point_cloud", "point_rgb", "point_mask",
            "proprio")
MIB = 2**20
SERVE = [sys.executable, "-m", "incom", "serve"]  # the command a user runs (experiments may swap it)


# --- policy and observations (torch only here: client processes import this module without it) --------------
def build_policy(directory: Path, preset: str, seed: int) -> tuple[dict, object]:
    """Save a random InCoM at ``preset`` with a fitted (plausible) normaliser; return facts and its spec."""
    import torch

    from incom.policies import make_policy
    torch.manual_seed(seed)
    policy = make_policy("incom", preset)
    A, S = policy.config.action_dim, policy.config.proprio_dim
    policy.set_normalization({"action_low": -torch.ones(A), "action_high": torch.ones(A),
                              "proprio_mean": torch.zeros(S), "proprio_std": torch.ones(S)})
    policy.save(directory)
    facts = {"name": policy.name, "preset": preset, "params": sum(p.numel() for p in policy.parameters())}
    return facts, policy.config.batch_spec()


def make_observations(spec, n: int, img: int, seed: int) -> list[dict]:
    """``n`` different valid observations (no batch dim, no history fields: the server keeps the history)."""
    import torch

    from incom.batch import example_batch
    out = []
    for i in range(n):
        b = example_batch(spec, image_size=img, generator=torch.Generator().manual_seed(seed + i))
        out.append({k: b[k][0].numpy() for k in OBS_KEYS if k in b})
    return out


# --- the server ---------------------------------------------------------------------------------------------
def start_server(policy_dir: Path, threads: int, log_path: Path, timeout_s: float = 300) -> tuple:
    """`incom serve` on a free loopback port (``--port 0``: the kernel picks it); return (process, port)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    cmd = [*SERVE, "--run", str(policy_dir), "--host", "127.0.0.1", "--port", "0", "--device", "cpu",
           "--threads", str(threads)]
    log = log_path.open("w")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, env=env, cwd=REPO)
    watchdog = threading.Timer(timeout_s, proc.kill)  # a hung start-up must not block the readline below
    watchdog.start()
    try:
        for line in proc.stdout:  # the server prints only the ready line on stdout (logs go to stderr)
            if m := READY.search(line):
                return proc, int(m.group(1))
    finally:
        watchdog.cancel()
    proc.kill()
    raise RuntimeError(f"incom serve did not get ready (exit {proc.wait()}); see {log_path}")


def stop_server(proc: subprocess.Popen) -> int:
    """SIGINT, as a user's Ctrl-C; a clean stop exits 0 (docs/serving.md)."""
    proc.send_signal(2)
    try:
        return proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


class Sampler:
    """Samples the server's RSS, open fds and threads, and the load average, once a second (a thread)."""

    def __init__(self, pid: int, period_s: float = 1.0):
        self.pid, self.period_s, self.samples = pid, period_s, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            if (s := sample_process(self.pid)) is not None:
                self.samples.append(s)
            self._stop.wait(self.period_s)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)


def sample_process(pid: int) -> dict | None:
    """One sample: psutil when installed, else /proc/<pid>/status (VmRSS, Threads) and /proc/<pid>/fd."""
    t = time.monotonic()
    with open("/proc/loadavg") as f:
        load = float(f.read().split()[0])
    try:
        import psutil
        p = psutil.Process(pid)
        with p.oneshot():
            cpu = p.cpu_times()
            return {"t": t, "rss_mib": p.memory_info().rss / MIB, "fds": p.num_fds(),
                    "threads": p.num_threads(), "cpu_s": cpu.user + cpu.system, "load": load}
    except ImportError:
        return _sample_proc_fs(pid, t, load)
    except Exception:  # noqa: BLE001 - the server has exited between two samples
        return None


def _sample_proc_fs(pid: int, t: float, load: float) -> dict | None:
    try:
        status = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines())
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    return {"t": t, "rss_mib": int(status["VmRSS"].split()[0]) / 1024, "fds": fds,
            "threads": int(status["Threads"]), "cpu_s": None, "load": load}


def count_logged_failures(log_path: Path) -> int:
    """Server-side failures that the clients may not see as such (a policy exception is logged)."""
    text = log_path.read_text(errors="replace")
    return text.count("inference failed") + text.count("Traceback")


# --- clients (each its own process: a robot is never in the server's or another robot's process) ------------
def client_main(cid: int, port: int, observations: list[dict], reset_every: int, execute: int,
                sync: tuple, queue) -> None:
    """Connect, warm up, say so, wait for the start, then send requests back to back until the end time."""
    try:
        queue.put(_client_loop(cid, port, observations, reset_every, execute, *sync))
    except Exception:  # noqa: BLE001 - reported to the parent, which fails the run
        sync[0].put(cid)  # unblock the parent's wait for readiness
        queue.put({"cid": cid, "fatal": traceback.format_exc()})


def _client_loop(cid, port, observations, reset_every, execute, ready, start, end_at) -> dict:
    from incom.client import PolicyClient
    client = PolicyClient("127.0.0.1", port)
    for obs in observations[:3]:  # first requests allocate (sizes differ from the server's warm-up obs)
        client.infer(obs)
    ready.put(cid)
    start.wait()
    requests, errors, executed, i = [], [], None, 0
    while time.monotonic() < end_at.value:
        obs = observations[i % len(observations)]
        msg = {**obs, "reset": True} if i % reset_every == 0 else obs  # a new episode now and then
        t = time.monotonic()
        try:
            reply = client.infer(msg, executed_actions=None if i % reset_every == 0 else executed)
            timing = reply["server_timing"]
            requests.append((t, (time.monotonic() - t) * 1e3, timing["infer_ms"], timing["prep_ms"]))
            executed = reply["actions"][:execute]  # what a broker would have executed of this chunk
        except Exception as e:  # noqa: BLE001 - every failure is a finding: record, reconnect, go on
            errors.append((t, f"{type(e).__name__}: {e}"))
            client = _reconnect(client, port)
        i += 1
    client.close()
    return {"cid": cid, "requests": requests, "errors": errors}


def _reconnect(client, port: int):
    from incom.client import PolicyClient
    try:
        client.close()
    except Exception:  # noqa: BLE001, S110 - the old connection may already be gone
        pass
    return PolicyClient("127.0.0.1", port)


def run_phase(name: str, n_clients: int, duration_s: float, port: int, observations: list[dict],
              args) -> dict:
    """Start ``n_clients`` processes, let them run ``duration_s`` together, collect their records."""
    ctx = mp.get_context("spawn")
    ready, start, queue, end_at = ctx.Queue(), ctx.Event(), ctx.Queue(), ctx.Value("d", float("inf"))
    per_client = [observations[c::n_clients] or observations for c in range(n_clients)]
    procs = [ctx.Process(target=client_main, daemon=True, args=(c, port, per_client[c], args.reset_every,
                                                                args.execute, (ready, start, end_at), queue))
             for c in range(n_clients)]
    for p in procs:
        p.start()
    _wait_ready(ready, procs, name)
    t0 = time.monotonic()
    end_at.value = t0 + duration_s
    start.set()
    for _ in tqdm(range(int(duration_s)), desc=f"{name} ({n_clients} client{'s' * (n_clients > 1)})",
                  unit="s", file=sys.stderr):
        time.sleep(max(0.0, min(1.0, end_at.value - time.monotonic())))
    results = [queue.get(timeout=120) for _ in procs]  # before join: a child blocks until its put is read
    for p in procs:
        p.join(30)
    fatal = [r["fatal"] for r in results if "fatal" in r]
    if fatal:
        raise RuntimeError(f"{name}: a client failed:\n{fatal[0]}")
    return {"name": name, "clients": n_clients, "t0": t0, "t1": end_at.value,
            "per_client": sorted(results, key=lambda r: r["cid"])}


def _wait_ready(ready, procs: list, name: str, timeout_s: float = 300) -> None:
    """All clients connected and warmed up before the clock starts (spawning takes seconds here)."""
    import queue as queue_mod
    deadline, pending = time.monotonic() + timeout_s, len(procs)
    while pending:
        try:
            ready.get(timeout=1)
            pending -= 1
        except queue_mod.Empty:
            if any(p.exitcode not in (None, 0) for p in procs) or time.monotonic() > deadline:
                raise RuntimeError(f"{name}: a client died or hung before the start "
                                   f"(exit codes {[p.exitcode for p in procs]})") from None


# --- analysis -----------------------------------------------------------------------------------------------
def phase_summary(phase: dict, window_s: float) -> dict:
    """Latency percentiles, compute, throughput and per-client counts of one phase, and its windows."""
    reqs = [r for c in phase["per_client"] for r in c["requests"]]
    lat = np.array([r[1] for r in reqs])
    compute = np.array([r[2] + r[3] for r in reqs])
    overhead = server_overhead(reqs)
    span = phase["t1"] - phase["t0"]
    counts = [len(c["requests"]) for c in phase["per_client"]]
    return {"name": phase["name"], "clients": phase["clients"], "t0": phase["t0"], "t1": phase["t1"],
            "duration_s": span, "requests": len(reqs),
            "errors": sum(len(c["errors"]) for c in phase["per_client"]),
            "p50_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99), "max_ms": _pct(lat, 100),
            "compute_mean_ms": _mean(compute),
            "compute_p99_ms": _pct(compute, 99), "requests_per_s": len(reqs) / span,
            "overhead_p50_ms": _pct(overhead, 50), "overhead_p99_ms": _pct(overhead, 99),
            "per_client_requests": counts, "per_client_p99_ms": [
                _pct(np.array([r[1] for r in c["requests"]]), 99) for c in phase["per_client"]],
            "windows": windows(reqs, overhead, phase["t0"], phase["t1"], window_s, phase["per_client"])}


def server_overhead(reqs: list) -> np.ndarray:
    """Per request: latency - own compute - the others' compute while it waited (ms), i.e. what is not the
    policy's work: transfer, decoding, thread hops, event-loop and CPU scheduling delays.

    The worker's busy intervals are rebuilt from the clients' side as [reply time - compute, reply time]
    (approximate by the reply's transfer, ~1 ms); a request's wait is [sent, its own interval's start].
    """
    if not reqs:
        return np.array([])
    t, lat, c = (np.array([r[k] for r in reqs]) for k in (0, 1, 2))
    c = c + np.array([r[3] for r in reqs])
    end = t + lat / 1e3
    start = end - c / 1e3
    busy_before = _busy_time_function(start, end)
    return lat - c - (busy_before(start) - busy_before(t)) * 1e3


def _busy_time_function(starts: np.ndarray, ends: np.ndarray):
    """x -> total time in the union of [starts, ends] intervals before x (vectorised)."""
    order = np.argsort(starts)
    merged = []
    for a, b in zip(starts[order], ends[order]):
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    lo, hi = np.array(merged).T
    before = np.concatenate([[0.0], np.cumsum(hi - lo)[:-1]])

    def busy(x: np.ndarray) -> np.ndarray:
        k = np.searchsorted(lo, x, side="right") - 1
        inside = np.clip(x - lo[np.maximum(k, 0)], 0, (hi - lo)[np.maximum(k, 0)])
        return np.where(k >= 0, before[np.maximum(k, 0)] + inside, 0.0)
    return busy


def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if len(x) else None


def windows(reqs: list, overhead: np.ndarray, t0: float, t1: float, window_s: float,
            per_client: list) -> list[dict]:
    """Per ``window_s`` window (by request start time): latency p50 / p99, mean server compute, overhead p99
    and each client's requests/s."""
    t = np.array([r[0] for r in reqs])
    lat, compute = np.array([r[1] for r in reqs]), np.array([r[2] + r[3] for r in reqs])
    out = []
    for lo in np.arange(t0, t1, window_s):
        hi = min(lo + window_s, t1)
        sel = (t >= lo) & (t < hi)
        rate = [sum(lo <= r[0] < hi for r in c["requests"]) / (hi - lo) for c in per_client]
        out.append({"t": float(lo), "t_end": float(hi), "n": int(sel.sum()), "p50_ms": _pct(lat[sel], 50),
                    "p99_ms": _pct(lat[sel], 99), "compute_mean_ms": _mean(compute[sel]),
                    "overhead_p99_ms": _pct(overhead[sel], 99), "client_rps": rate})
    return out


def _mean(x: np.ndarray) -> float | None:
    return float(x.mean()) if len(x) else None


def rss_summary(samples: list[dict], t_from: float, t_to: float) -> dict:
    """RSS after warm-up: first- vs last-quarter medians (at most 30 s each) and the fitted slope."""
    s = [x for x in samples if t_from <= x["t"] <= t_to]
    if len(s) < 4:
        return {"samples": len(s), "flat": None}
    t, rss = np.array([x["t"] for x in s]), np.array([x["rss_mib"] for x in s])
    k = max(2, min(30, len(s) // 4))
    first, last = float(np.median(rss[:k])), float(np.median(rss[-k:]))
    slope = float(np.polyfit(t - t[0], rss, 1)[0] * 60)
    fds, threads = [x["fds"] for x in s], [x["threads"] for x in s]
    return {"samples": len(s), "first_mib": first, "last_mib": last, "growth_mib": last - first,
            "slope_mib_per_min": slope, "max_mib": float(rss.max()),
            "flat": bool(last - first <= max(2.0, 0.01 * first)),
            "fds_min_max": [min(fds), max(fds)], "threads_min_max": [min(threads), max(threads)]}


def verdicts(base: dict, load: dict, rss: dict, logged_failures: int) -> dict:
    """The three goals of the issue (+ fairness), each with the numbers it compares."""
    share = (load["clients"] - 1) * load["compute_mean_ms"]
    bound = 2 * base["p99_ms"] + share
    counts = load["per_client_requests"]
    return {"compute_share_ms": share, "p99_bound_ms": bound, "p99_ok": load["p99_ms"] <= bound,
            "rss_flat": rss["flat"], "errors": base["errors"] + load["errors"] + logged_failures,
            "errors_ok": base["errors"] + load["errors"] + logged_failures == 0,
            "fairness_min_over_max": min(counts) / max(counts) if max(counts) else None}


# --- outputs ------------------------------------------------------------------------------------------------
def plot(result: dict, path: Path) -> None:
    """Three panels over time since the server got ready: latency p50/p99 per window, client req/s, RSS."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t_ready, v = result["t_ready"], result["verdicts"]
    fig, (ax_l, ax_r, ax_m) = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for ph, colour in zip(result["phases"], ("tab:blue", "tab:red")):
        mid = [(w["t"] + w["t_end"]) / 2 - t_ready for w in ph["windows"]]
        ax_l.plot(mid, [w["p50_ms"] for w in ph["windows"]], "o--", color=colour, label=f"{ph['name']} p50")
        ax_l.plot(mid, [w["p99_ms"] for w in ph["windows"]], "o-", color=colour, label=f"{ph['name']} p99")
        ax_l.plot(mid, [w["compute_mean_ms"] for w in ph["windows"]], ":", color=colour,
                  label=f"{ph['name']} server compute (mean)")
        for c in range(ph["clients"]):
            ax_r.plot(mid, [w["client_rps"][c] for w in ph["windows"]], ".-", color=colour, alpha=0.6,
                      label=f"{ph['name']}" if c == 0 else None)
    ax_l.axhline(v["p99_bound_ms"], color="k", lw=0.8, ls=":", label="goal: p99 bound under load")
    ax_l.set_ylabel("request latency (ms)")
    ax_l.legend(fontsize=8, ncol=3)
    ax_r.set_ylabel("requests/s per client")
    ax_r.legend(fontsize=8)
    rss = result["rss_samples"]
    ax_m.plot([x["t"] - t_ready for x in rss], [x["rss_mib"] for x in rss], color="tab:green")
    ax_m.axvline(result["rss"]["t_from"] - t_ready, color="k", lw=0.8, ls=":", label="end of warm-up")
    ax_m.set_ylabel("server RSS (MiB)")
    ax_m.set_xlabel(f"seconds since the server was ready ({result['window_s']:.0f} s windows)")
    ax_m.legend(fontsize=8)
    for ph in result["phases"]:
        for ax in (ax_l, ax_r, ax_m):
            ax.axvspan(ph["t0"] - t_ready, ph["t1"] - t_ready, color="0.5", alpha=0.05)
    fig.suptitle(f"incom serve soak: 1 client, then {result['phases'][1]['clients']} clients "
                 f"(commit {result['commit']}, load avg {result['load_mean']:.1f} on {os.cpu_count()} CPUs)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(result: dict) -> str:
    """The summary as markdown: one row per phase, then the goals."""
    head = ("| phase | clients | s | requests | req/s | p50 ms | p99 ms | max ms | compute ms mean / p99 "
            "| overhead ms p50 / p99 | per-client requests | errors |")
    rows = [head, "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in result["phases"]:
        rows.append(f"| {p['name']} | {p['clients']} | {p['duration_s']:.0f} | {p['requests']} | "
                    f"{p['requests_per_s']:.1f} | {p['p50_ms']:.1f} | {p['p99_ms']:.1f} | "
                    f"{p['max_ms']:.1f} | {p['compute_mean_ms']:.1f} / {p['compute_p99_ms']:.1f} | "
                    f"{p['overhead_p50_ms']:.1f} / {p['overhead_p99_ms']:.1f} | "
                    f"{', '.join(map(str, p['per_client_requests']))} | {p['errors']} |")
    note = ("overhead = latency - own compute - the others' compute while the request waited (transfer, "
            "decoding, thread hops, scheduling): what the server adds beyond the policy's work.")
    return "\n".join([*rows, "", note, "", *goal_lines(result)])


def goal_lines(result: dict) -> list[str]:
    v, r = result["verdicts"], result["rss"]
    base, load = result["phases"]
    ok = {True: "met", False: "NOT met", None: "n/a"}
    flat = {True: "flat", False: "NOT flat", None: "n/a"}[r["flat"]]
    p99 = (f"- p99 under load {load['p99_ms']:.1f} ms vs bound 2 x {base['p99_ms']:.1f} + "
           f"({load['clients']} - 1) x {load['compute_mean_ms']:.1f} = {v['p99_bound_ms']:.1f} ms: "
           f"**{ok[v['p99_ok']]}**")
    rss = (f"- RSS after {result['warmup_s']:.0f} s warm-up: {r.get('first_mib', 0):.1f} -> "
           f"{r.get('last_mib', 0):.1f} MiB (growth {r.get('growth_mib', 0):+.1f} MiB, slope "
           f"{r.get('slope_mib_per_min', 0):+.2f} MiB/min, max {r.get('max_mib', 0):.1f}; "
           f"fds {r.get('fds_min_max')}, threads {r.get('threads_min_max')}): **{flat}**")
    errors = (f"- errors: {v['errors']} (client-side {base['errors'] + load['errors']}, server log "
              f"{result['logged_failures']}); server exit code {result['server_exit']}: "
              f"**{ok[v['errors_ok']]}**")
    fair = f"- fairness (fewest / most requests of a client under load): {v['fairness_min_over_max']:.2f}"
    return [p99, rss, errors, fair]


def machine() -> dict:
    def git(*a):
        out = subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True, check=False)
        return out.stdout.strip()
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    return {"commit": git("rev-parse", "--short", "HEAD"), "cpus": os.cpu_count(), "loadavg_start": load,
            "dirty_src": bool(git("status", "--porcelain", "src"))}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline-s", type=float, default=60, help="one-client phase length")
    p.add_argument("--load-s", type=float, default=300, help="N-client phase length")
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--warmup-s", type=float, default=30, 
                   help="start of the load phase left out of the RSS check")
    p.add_argument("--window-s", type=float, default=10, help="latency percentile window")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--img", type=int, default=128, help="camera frame side sent (the policy resizes)")
    p.add_argument("--threads", type=int, default=1, help="the server's --threads")
    p.add_argument("--reset-every", type=int, default=50, help="requests per episode (then a reset)")
    p.add_argument("--execute", type=int, default=4, help="actions of each chunk reported as executed")
    p.add_argument("--json", type=Path, default=REPO / "runs/server_soak.json")  # every request: a run output
    p.add_argument("--png", type=Path, default=REPO / "docs/plots/server_soak.png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--from-json", type=Path, default=None, help="only redraw the PNG and summary of a run")
    args = p.parse_args()
    if args.from_json:
        return report(json.loads(args.from_json.read_text()), args.png)
    result = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
              "command": " ".join(sys.argv), **machine()}
    with tempfile.TemporaryDirectory(prefix="incom-soak-") as tmp:
        result |= soak(Path(tmp), args)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.json}")
    return report(result, args.png)


def report(result: dict, png: Path) -> int:
    """Draw the PNG, print the summary; exit status 0 only when every goal is met."""
    plot(result, png)
    dirty = " (src modified)" * result["dirty_src"]
    print(f"\n<!-- commit {result['commit']}{dirty}, {result['cpus']} CPUs, load avg "
          f"{result['loadavg_start'][0]} at start, {result['load_mean']:.1f} mean during the run: "
          f"{result['command']} -->")
    print(markdown(result))
    print(f"\nwrote {png}")
    return 0 if all(result["verdicts"][k] for k in ("p99_ok", "rss_flat", "errors_ok")) else 1


def soak(tmp: Path, args) -> dict:
    """Build the policy, serve it, run both phases while sampling the server, analyse."""
    info, spec = build_policy(tmp / "policy", args.preset, args.seed)
    observations = make_observations(spec, max(4, args.clients * 2), args.img, args.seed)
    log_path = args.json.with_suffix(".server.log")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    proc, port = start_server(tmp / "policy", args.threads, log_path)
    t_ready = time.monotonic()
    try:
        with Sampler(proc.pid) as sampler:
            raw = [run_phase("baseline", 1, args.baseline_s, port, observations, args),
                   run_phase("load", args.clients, args.load_s, port, observations, args)]
    finally:
        exit_code = stop_server(proc)
    phases = [phase_summary(ph, args.window_s) for ph in raw]
    t_from = raw[1]["t0"] + args.warmup_s
    rss = {**rss_summary(sampler.samples, t_from, raw[1]["t1"]), "t_from": t_from}
    logged = count_logged_failures(log_path)
    return {"policy": info, "clock": "t, t0, t1, t_ready: time.monotonic() s; request rows: s since t_ready",
            "t_ready": t_ready, "window_s": args.window_s, "warmup_s": args.warmup_s,
            "phases": phases, "rss": rss, "rss_samples": sampler.samples, "logged_failures": logged,
            "server_exit": exit_code, "load_mean": float(np.mean([s["load"] for s in sampler.samples])),
            "verdicts": verdicts(*phases, rss, logged) | {"server_exit_ok": exit_code == 0},
            "errors": [{"phase": ph["name"], "cid": c["cid"], "t": t - t_ready, "error": e}
                       for ph in raw for c in ph["per_client"] for t, e in c["errors"]],
            "requests": {ph["name"]: request_rows(ph, t_ready) for ph in raw}}


def request_rows(phase: dict, t_ready: float) -> list[list]:
    """Every request of a phase: [client, s since ready, latency ms, infer ms, prep ms]."""
    return [[c["cid"], round(t - t_ready, 4), round(lat, 3), round(inf, 3), round(pr, 3)]
            for c in phase["per_client"] for t, lat, inf, pr in c["requests"]]


if __name__ == "__main__":
    sys.exit(main())
