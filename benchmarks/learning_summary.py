"""Markdown summary of learning runs: held-out action MSE per checkpoint and success per evaluation, per run.

Reads what ``benchmarks/learning.sh`` (``incom train``, ``incom eval``, ``incom plot learning-curve``) left in
the run folders, so no figure is typed by hand:
    python benchmarks/learning_summary.py runs/exp/ada4_s0 runs/exp/mlp_s0 ...
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def curve_points(run: Path) -> list[dict]:
    """Held-out MSE per checkpoint from the learning-curve cache (``RUN/curve/step_*.json``)."""
    points = []
    for path in sorted((run / "curve").glob("step_*.json")):
        cached = json.loads(path.read_text())
        heldout = cached.get("heldout", {}).get("figures") or cached.get("heldout")
        if isinstance(heldout, dict) and "mse" in heldout:
            points.append({"step": int(path.stem.split("_")[1]), **heldout})
    return points


def evaluations(run: Path) -> list[tuple[str, dict]]:
    return [(p.stem, json.loads(p.read_text())) for p in sorted((run / "eval").glob("*.json"))]


def success_cell(result: dict) -> str:
    eps = result["episodes"]
    ok = [e.get("success_step") or e["steps"] for e in eps if e["success"]]  # older results stopped there
    median = f", median {statistics.median(ok):.0f} steps" if ok else ""
    overrides = f" `{' '.join(result['overrides'])}`" if result.get("overrides") else ""
    return f"{len(ok)}/{len(eps)} (env seeds {eps[0]['env_seed']}–{eps[-1]['env_seed']}{median}){overrides}"


def run_rows(run: Path) -> list[str]:
    cfg = json.loads((run / "train_config.json").read_text())["args"]
    mse = ", ".join(f"{p['step'] * cfg['batch_size']}: {p['mse']:.4f}" for p in curve_points(run)) or "—"
    evals = "; ".join(f"{name}: {success_cell(r)}" for name, r in evaluations(run)) or "—"
    sets = " ".join(f"`{s}`" for s in cfg.get("set", []) if not s.startswith("flow_temperature")) or "—"
    return [(f"| {run.name} | {cfg['policy']} | {sets} | {cfg['lr']:g} | {cfg['steps']} | {cfg['seed']} | "
             f"{mse} | {evals} |")]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("runs", nargs="+", type=Path)
    args = p.parse_args(argv)
    print("| run | policy | overrides | lr | steps | seed | held-out MSE by training samples | success |")
    print("|---|---|---|---|---|---|---|---|")
    for run in args.runs:
        for row in run_rows(run):
            print(row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
