"""Learning curves: held-out action MSE (and, with a task, success rate) of every checkpoint of some runs.

The x value is the number of training samples a checkpoint has seen, step × the run's ``--batch-size`` (from
``RUN/train_config.json``). A curve is a label and the runs of one configuration (its training seeds); each
figure is averaged over the runs that have a checkpoint at that sample count. ``incom train`` keeps only the
newest ``--keep`` checkpoints, so a run meant for a curve needs a large ``--keep``.

Each checkpoint's figures are cached in ``RUN/curve/step_NNNNNNN.json``, one part per measurement with the
settings it was made with (held-out folder and samples; task, episodes, seed and execute); a part is measured
again only when those settings differ, so an interrupted or repeated call redoes only what is missing.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

CACHE_DIR = "curve"
FIGURES = ("mse", "mse_base", "mse_arm", "success")


def parse_curve(spec: str) -> tuple[str, list[Path]]:
    """``LABEL=RUN1,RUN2`` -> (label, run dirs)."""
    label, sep, runs = spec.partition("=")
    paths = [Path(r) for r in runs.split(",") if r]
    if not sep or not label or not paths:
        raise ValueError(f"--curve {spec!r}: expected LABEL=RUN[,RUN...], e.g. incom=runs/a,runs/b")
    return label, paths


def batch_size(run: Path) -> int:
    path = run / "train_config.json"
    if not path.is_file():
        raise ValueError(f"{path}: no such file (is {run} an `incom train` run folder?)")
    try:
        return int(json.loads(path.read_text())["args"]["batch_size"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: cannot read args.batch_size ({e!r})") from e


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    """(step, checkpoint dir) of a run's complete checkpoints, oldest first."""
    from incom.checkpoint import CKPT_DIR, list_checkpoints
    found = list_checkpoints(run)
    if not found:
        raise ValueError(f"{run}: no checkpoints (no complete {CKPT_DIR}/step_NNNNNNN/ with policy/ inside)")
    return [(int(p.name.removeprefix("step_")), p) for p in found]


def _read_cache(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):  # missing or torn: it is only a cache, measure again
        return {}


def _write_cache(path: Path, cache: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(cache, indent=1))
    tmp.replace(path)  # atomic: an interrupted call never leaves a half-written cache file


def _measure(part: str, policy, policy_dir: Path, settings: dict, dataset, workers: int) -> dict:
    """One part's figures for a checkpoint's policy (modules looked up at call time: tests fake them)."""
    from incom import evaluate, heldout
    if part == "heldout":
        res = heldout.heldout_error(policy, dataset, samples=settings["samples"])
        return {k: res[k] for k in ("mse", "mse_base", "mse_arm", "valid_steps")}
    res = evaluate.evaluate(policy, settings["task"], seeds=(settings["seed"],),
                            episodes=settings["episodes"], execute=settings["execute"], workers=workers,
                            policy_dir=policy_dir)
    return {"success": res["mean"]}


def run_figures(run: Path, wanted: dict[str, dict], *, device: str, workers: int, bar) -> dict:
    """``{run, batch_size, checkpoints: [{step, samples_seen, mse, ..., success}]}``, cached by checkpoint."""
    import incom.data
    from incom.checkpoint import POLICY_DIR
    from incom.policies.base import Policy
    bs, rows, dataset = batch_size(run), [], None
    for step, ckpt in checkpoints(run):
        path = run / CACHE_DIR / f"{ckpt.name}.json"
        cache = _read_cache(path)
        todo = [part for part, settings in wanted.items() if cache.get(part, {}).get("settings") != settings]
        bar.set_postfix_str(f"{run.name} {ckpt.name}")
        if todo:
            policy = Policy.load(ckpt / POLICY_DIR, map_location=device)
            if "heldout" in todo and dataset is None:  # one config per run, so one held-out dataset per run
                dataset = incom.data.make_dataset([wanted["heldout"]["data"]], policy.config)
                if len(dataset) == 0:
                    raise ValueError(f"{wanted['heldout']['data']}: no held-out windows for {run}'s policy")
            for part in todo:
                figures = _measure(part, policy, ckpt / POLICY_DIR, wanted[part], dataset, workers)
                cache[part] = {"settings": wanted[part], "figures": figures}
                _write_cache(path, cache)  # per part: a crash in the rollouts keeps the held-out figures
        row = {"step": step, "samples_seen": step * bs}
        for part in wanted:
            row.update(cache[part]["figures"])
        rows.append(row)
        bar.update(1)
    return {"run": str(run), "batch_size": bs, "checkpoints": rows}


def aggregate(runs: list[dict]) -> list[dict]:
    """Per training sample count: how many runs have it and each figure's mean, std (ddof=0), min and max."""
    by_x = defaultdict(list)
    for run in runs:
        for row in run["checkpoints"]:
            by_x[row["samples_seen"]].append(row)
    out = []
    for x, rows in sorted(by_x.items()):
        entry = {"samples_seen": x, "runs": len(rows)}
        for key in (k for k in FIGURES if k in rows[0]):
            v = np.array([r[key] for r in rows], dtype=np.float64)
            entry[key] = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()),
                          "max": float(v.max())}
        out.append(entry)
    return out


def learning_curves(curves: dict[str, list[Path]], heldout, *, samples: int = 128, task: str | None = None,
                    episodes: int = 20, seed: int = 0, execute: int = 4, workers: int = 1,
                    device: str | None = None) -> dict:
    """All runs' checkpoint figures and their per-label aggregates (the ``--json`` payload)."""
    import torch
    from tqdm import tqdm
    heldout = Path(heldout)
    if not heldout.is_dir():
        raise ValueError(f"{heldout}: no such held-out demo folder")
    if samples < 1 or episodes < 1:
        raise ValueError(f"--samples and --episodes must be >= 1, got {samples}, {episodes}")
    wanted = {"heldout": {"data": str(heldout.resolve()), "samples": samples}}
    if task:
        wanted["success"] = {"task": task, "episodes": episodes, "seed": seed, "execute": execute}
    total = 0
    for run in (run for runs in curves.values() for run in runs):  # all checked first: a typo in the last run
        batch_size(run)  # should not surface after an hour of measuring the others
        total += len(checkpoints(run))
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    out = {"heldout": str(heldout), "samples": samples, "eval": wanted.get("success"), "curves": {}}
    with tqdm(total=total, desc="learning curve", dynamic_ncols=True) as bar:
        for label, runs in curves.items():
            figures = [run_figures(run, wanted, device=device, workers=workers, bar=bar) for run in runs]
            out["curves"][label] = {"runs": figures, "mean": aggregate(figures)}
    return out
