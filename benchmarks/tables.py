"""Our analogues of the paper's Tables 1, 3 and 4 on the embedded HabLite suite.

Trains every method on the same demos of each task with ``incom train``, evaluates it with ``incom eval``
(rollout success plus the action MSE on held-out demos of other seeds), and writes ``tables.md`` +
``tables.json``.
Runs go ``--jobs`` at a time with ``--threads`` torch threads each (on 2 cores, two 1-thread runs beat one
2-thread run). Resumable: finished (method, task) pairs are skipped, a killed run resumes from its checkpoint.
Table 1 covers ``--tasks``; Tables 3 and 4 (InCoM ablations) cover ``--ablation-tasks``. The command that made
the committed tables is written at the top of ``tables.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
INCOM = [sys.executable, "-m", "incom"]

# (table, label) -> (policy, --set overrides); InCoM ablations are config switches of the one model.
METHODS = {
    ("1", "DP"): ("dp", []),
    ("1", "ACT"): ("act", []),
    ("1", "WB-VIMA"): ("wbvima", []),
    ("1", "DSPv2"): ("dspv2", []),
    ("1", "InCoM"): ("incom", []),
    ("3", "w/o IDPPM (single scale)"): ("incom", ["scale_weights=single_scale"]),
    ("3", "w/o scale weights (fixed uniform)"): ("incom", ["scale_weights=fixed_uniform"]),
    ("3", "w/o DARM (Q-Former)"): ("incom", ["fusion=qformer"]),
    ("3", "w/o DCFM (dense head)"): ("incom", ["decoder=dense"]),
    ("4", "history encoder w/o intent modulation"): ("incom", ["scale_weights=fixed_uniform",
                                                                "history_tokens=true"]),
    ("4", "unidirectional interaction"): ("incom", ["decoder=unidirectional"]),
    ("4", "w/o stop-gradient"): ("incom", ["stop_gradient=false"]),
    ("4", "w/o geometric regularisation"): ("incom", ["darm.geometric_regulariser=false"]),
    ("4", "w/o trend token"): ("incom", ["trend_token=false"]),
}


def slug(label: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in label.lower()).strip("_")


def run(cmd: list[str], log: Path | None = None, threads: int | None = None) -> None:
    """Run one CLI stage; with ``log`` its output goes to that file (parallel jobs would interleave)."""
    print("+", shlex.join(cmd), flush=True)
    env = os.environ | ({"OMP_NUM_THREADS": str(threads)} if threads else {})
    if log is None:
        subprocess.run(cmd, check=True, cwd=ROOT, env=env)
        return
    with log.open("a") as f:
        f.write(f"+ {shlex.join(cmd)}\n")
        f.flush()
        code = subprocess.run(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT,
                              check=False).returncode
    if code:
        raise RuntimeError(f"{shlex.join(cmd)} failed (exit {code}); see {log}")


def collect(task: str, n: int, out: Path, seed: int, a) -> Path:
    run(INCOM + ["collect", "--task", task, "--episodes", str(n), "--out", str(out), "--seed", str(seed),
                 "--workers", str(a.jobs)])
    return out


def train_and_eval(label, policy, overrides, task, demos: Path, heldout: Path | None, a) -> dict:
    out = Path(a.work) / task / slug(label)
    result = out / "eval.json"
    if result.exists():
        return json.loads(result.read_text())
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    cmd = INCOM + ["train", "--data", str(demos), "--policy", policy, "--preset", "tiny",
                   "--out", str(out / "run"),
                   "--steps", str(a.steps), "--batch-size", str(a.batch_size), "--lr", str(a.lr),
                   "--warmup", str(a.warmup), "--save-every", str(max(1, a.steps // 4)), "--num-workers", "0"]
    cmd += [x for o in overrides for x in ("--set", o)]
    if (out / "run" / "checkpoints").exists():
        cmd.append("--resume")
    run(cmd, out / "log.txt", a.threads)
    t1 = time.time()
    ev = INCOM + ["eval", "--run", str(out / "run"), "--task", task, "--episodes", str(a.episodes),
                  "--seeds", *map(str, a.seeds), "--execute", str(a.execute),
                  "--out", str(out / "eval.tmp.json")]
    ev += ["--heldout", str(heldout), "--heldout-samples", str(a.heldout_samples)] if heldout else []
    run(ev, out / "log.txt", a.threads)
    res = json.loads((out / "eval.tmp.json").read_text()) | {"train_s": t1 - t0, "eval_s": time.time() - t1}
    result.write_text(json.dumps(res, indent=1))
    (out / "eval.tmp.md").replace(out / "eval.md")
    (out / "eval.tmp.json").unlink()
    return res


def _cell(r: dict | None) -> str:
    if r is None:
        return "not run"
    mse = f" · {r['heldout_mse']:.3f}" if r.get("heldout_mse") is not None else ""
    end = f" (end {100 * r['mean_at_end']:.0f})" if r.get("mean_at_end") is not None else ""
    return f"{100 * r['mean']:.0f} ± {100 * r['std']:.0f}{end}{mse}"


def markdown(rows: list[dict], tasks: dict[str, list[str]], header: str) -> str:
    legend = ("Cells: success once % (mean ± std over seeds) (success at the episode's end %) · "
              "held-out action MSE (normalised units, lower is better). "
              "`mean` averages the tasks' success once of that row.")
    lines = [header, "", legend, ""]
    for table, title in (("1", "Table 1 analogue: methods x tasks"),
                         ("3", "Table 3 analogue: component ablations"),
                         ("4", "Table 4 analogue: fine-grained ablations")):
        sel = [r for r in rows if r["table"] == table]
        if not sel:
            continue
        if table != "1":  # the full model's Table 1 runs are the reference the ablations are read against
            sel = [r | {"method": "InCoM (full, from Table 1)"} for r in rows
                   if r["table"] == "1" and r["method"] == "InCoM" and r["task"] in tasks[table]] + sel
        cols = tasks[table]
        lines += [f"### {title}", "", "| method | " + " | ".join(cols) + " | mean success % | mean MSE |",
                  "|---|" + "---|" * (len(cols) + 2)]
        for label in dict.fromkeys(r["method"] for r in sel):
            found = [next((r for r in sel if r["method"] == label and r["task"] == t), None) for t in cols]
            done = [r for r in found if r]
            succ = f"{100 * sum(r['mean'] for r in done) / len(done):.1f}" if len(done) == len(cols) else "-"
            mses = [r["heldout_mse"] for r in done if r.get("heldout_mse") is not None]
            mse = f"{sum(mses) / len(mses):.3f}" if len(mses) == len(cols) else "-"
            lines.append(f"| {label} | " + " | ".join(map(_cell, found)) + f" | {succ} | {mse} |")
        lines.append("")
    return "\n".join(lines)


def render(out: Path, a) -> int:
    saved = json.loads((out / "tables.json").read_text())
    tasks = {"1": a.tasks, "3": a.ablation_tasks, "4": a.ablation_tasks}
    header = (saved["command"]
              + f"\n<!-- wall time: {saved['wall_min']:.0f} min, {len(saved['rows'])} runs -->")
    (out / "tables.md").write_text(markdown(saved["rows"], tasks, header))
    print((out / "tables.md").read_text())
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["pick", "place", "open", "close"], help="Table 1 tasks")
    p.add_argument("--ablation-tasks", nargs="+", default=["close"], help="tasks of Tables 3 and 4")
    p.add_argument("--tables", nargs="+", default=["1", "3", "4"])
    p.add_argument("--demos", type=int, default=20)
    p.add_argument("--heldout-demos", type=int, default=5,
                   help="extra demos (other seeds) for the held-out MSE")
    p.add_argument("--heldout-samples", type=int, default=64)
    p.add_argument("--demo-dir", default=str(ROOT / "runs" / "tables" / "demos"))
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--execute", type=int, default=4, help="actions run per chunk before re-planning")
    p.add_argument("--jobs", type=int, default=2, help="(method, task) runs in parallel")
    p.add_argument("--threads", type=int, default=1, help="torch threads per run")
    p.add_argument("--work", default=str(ROOT / "runs" / "tables"))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--render", action="store_true",
                   help="only rewrite tables.md from the existing tables.json")
    a = p.parse_args()
    if a.render:
        return render(Path(a.out), a)
    t0 = time.time()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT,
                            check=False).stdout
    header = (f"<!-- command: python benchmarks/tables.py {shlex.join(sys.argv[1:])} | "
              f"commit {commit.strip()} | "
              f"machine: {platform.node()} {platform.machine()}, {len(os.sched_getaffinity(0))} cores, CPU, "
              f"{a.jobs} runs in parallel x {a.threads} thread(s) | {a.demos} demos/task (+{a.heldout_demos} "
              f"held out), tiny preset, {a.steps} steps (batch {a.batch_size}, lr {a.lr}), "
              f"{a.episodes} episodes x seeds {a.seeds}, re-plan every {a.execute} -->")
    tasks = {"1": a.tasks, "3": a.ablation_tasks, "4": a.ablation_tasks}
    jobs = [(table, label, pol, ov, task) for (table, label), (pol, ov) in METHODS.items()
            if table in a.tables for task in tasks[table]]
    data = {}
    for task in dict.fromkeys(j[4] for j in jobs):
        demos = collect(task, a.demos, Path(a.demo_dir) / task, 1000, a)
        held = collect(task, a.heldout_demos, Path(a.demo_dir) / f"{task}_heldout", 9000, a) \
            if a.heldout_demos else None
        data[task] = (demos, held)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []

    def write() -> None:
        order = {(j[1], j[4]): i for i, j in enumerate(jobs)}
        rows.sort(key=lambda r: order[(r["method"], r["task"])])
        wall = f"{(time.time() - t0) / 60:.0f} min, {len(rows)}/{len(jobs)} runs"
        (out / "tables.md").write_text(markdown(rows, tasks, header + f"\n<!-- wall time: {wall} -->"))
        (out / "tables.json").write_text(json.dumps({"command": header, "wall_min": (time.time() - t0) / 60,
                                                     "rows": rows}, indent=1))

    def one(job) -> dict:
        table, label, policy, overrides, task = job
        res = train_and_eval(label, policy, overrides, task, *data[task], a)
        held = res.get("heldout", {})
        return {"table": table, "method": label, "policy": policy, "overrides": overrides, "task": task,
                "mean": res["mean"], "std": res["std"], "mean_at_end": res.get("mean_at_end"),
                "std_at_end": res.get("std_at_end"), "episodes": a.episodes, "seeds": a.seeds,
                "heldout_mse": held.get("mse"), "heldout_mse_base": held.get("mse_base"),
                "heldout_mse_arm": held.get("mse_arm"), "train_s": res.get("train_s"),
                "eval_s": res.get("eval_s")}

    with ThreadPoolExecutor(a.jobs) as pool:
        for fut in tqdm(as_completed([pool.submit(one, j) for j in jobs]), total=len(jobs), desc="tables",
                        dynamic_ncols=True):
            rows.append(fut.result())
            write()
    print((out / "tables.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
