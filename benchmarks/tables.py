"""Our analogues of the paper's Tables 1, 3 and 4 on the embedded HabLite suite.

Trains every method on the same demos of each task with ``incom train``, evaluates it with ``incom eval``, and
writes ``tables.md`` + ``tables.json`` (rows: method, task, mean, std). Resumable: finished (method, task) pairs
are skipped, so a killed run continues where it stopped. Example (the command recorded in tables.md):

    python benchmarks/tables.py --tasks close --demos 20 --steps 1500 --episodes 10 --seeds 0
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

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


def run(cmd: list[str]) -> None:
    print("+", shlex.join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def train_and_eval(label, policy, overrides, task, demos: Path, work: Path, a) -> dict:
    out = work / task / slug(label)
    result = out / "eval.json"
    if result.exists():
        return json.loads(result.read_text())
    cmd = INCOM + ["train", "--data", str(demos), "--policy", policy, "--preset", "tiny", "--out", str(out / "run"),
                   "--steps", str(a.steps), "--batch-size", str(a.batch_size), "--lr", str(a.lr),
                   "--warmup", str(a.warmup), "--save-every", str(a.steps), "--num-workers", "0"]
    cmd += [x for o in overrides for x in ("--set", o)]
    if (out / "run" / "checkpoints").exists():
        cmd.append("--resume")
    run(cmd)
    run(INCOM + ["eval", "--run", str(out / "run"), "--task", task, "--episodes", str(a.episodes),
                 "--seeds", *map(str, a.seeds), "--out", str(result)])
    return json.loads(result.read_text())


def markdown(rows: list[dict], tasks: list[str], header: str) -> str:
    lines = [header, ""]
    for table, title in (("1", "Table 1 analogue: methods x tasks"), ("3", "Table 3 analogue: component ablations"),
                         ("4", "Table 4 analogue: fine-grained ablations")):
        sel = [r for r in rows if r["table"] == table]
        if not sel:
            continue
        lines += [f"### {title}", "", "| method | " + " | ".join(tasks) + " | mean |",
                  "|---|" + "---|" * (len(tasks) + 1)]
        for label in dict.fromkeys(r["method"] for r in sel):
            cells, means = [], []
            for task in tasks:
                r = next((r for r in sel if r["method"] == label and r["task"] == task), None)
                cells.append(f"{100 * r['mean']:.1f} ± {100 * r['std']:.1f}" if r else "not run")
                means += [r["mean"]] if r else []
            avg = f"{100 * sum(means) / len(means):.1f}" if len(means) == len(tasks) else "-"
            lines.append(f"| {label} | " + " | ".join(cells) + f" | {avg} |")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["close"])
    p.add_argument("--tables", nargs="+", default=["1", "3", "4"])
    p.add_argument("--demos", type=int, default=20)
    p.add_argument("--demo-dir", default=str(ROOT / "runs" / "tables" / "demos"))
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--work", default=str(ROOT / "runs" / "tables"))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    a = p.parse_args()
    t0, rows = time.time(), []
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout
    header = (f"<!-- command: python benchmarks/tables.py {shlex.join(sys.argv[1:])} | commit {commit.strip()} | "
              f"machine: {platform.node()} {platform.machine()}, {len(__import__('os').sched_getaffinity(0))} "
              f"cores, CPU | {a.demos} demos/task, {a.steps} steps (batch {a.batch_size}, lr {a.lr}), "
              f"{a.episodes} episodes x seeds {a.seeds} -->")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for task in a.tasks:
        demos = Path(a.demo_dir) / task
        run(INCOM + ["collect", "--task", task, "--episodes", str(a.demos), "--out", str(demos)])
        for (table, label), (policy, overrides) in METHODS.items():
            if table not in a.tables:
                continue
            res = train_and_eval(label, policy, overrides, task, demos, Path(a.work), a)
            rows.append({"table": table, "method": label, "policy": policy, "overrides": overrides, "task": task,
                         "mean": res["mean"], "std": res["std"], "episodes": a.episodes, "seeds": a.seeds})
            wall = f"{(time.time() - t0) / 60:.0f} min so far"
            (out / "tables.md").write_text(markdown(rows, a.tasks, header + f"\n<!-- wall time: {wall} -->"))
            (out / "tables.json").write_text(json.dumps({"command": header, "rows": rows}, indent=1))
    print((out / "tables.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
