"""Learning curves: success (``incom eval`` result JSONs) and held-out action MSE against training samples.

The x value is the number of training samples a checkpoint has seen, step × the run's ``--batch-size`` (from
``RUN/train_config.json``). A curve is a label and the runs of one configuration (its training seeds).

Success comes from the run's evaluation JSONs (``--evals``, a glob inside each run, default ``eval/*.json``),
placed at the checkpoint each one evaluated (its ``policy_dir``, ``.../step_NNNNNNN/policy``): successes out
of episodes, pooled over the JSONs of one checkpoint (same task, execute, overrides; no env seed twice) and,
per label, over its runs at that sample count, with a binomial (Wilson score, ±1 standard error) interval.
Nothing is rolled out here: a point is added by ``incom eval --run RUN/checkpoints/step_NNNNNNN``.

The held-out MSE is measured for every checkpoint, averaged over the runs that have one at that sample count.
``incom train`` keeps only the newest ``--keep`` checkpoints, so a run meant for a curve needs a large
``--keep``. Each checkpoint's MSE is cached in ``RUN/curve/step_NNNNNNN.json`` with the settings it was made
with (held-out folder and samples); it is measured again only when those differ.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

CACHE_DIR = "curve"
FIGURES = ("mse", "mse_base", "mse_arm")
EVALS = "eval/*.json"  # where `incom eval --run RUN` writes (RUN/eval/TASK.json), and learning.sh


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


def _heldout(policy, dataset, samples: int) -> dict:
    """A checkpoint's held-out figures (the module looked up at call time: tests fake it)."""
    from incom import heldout
    res = heldout.heldout_error(policy, dataset, samples=samples)
    return {k: res[k] for k in ("mse", "mse_base", "mse_arm", "valid_steps")}


def run_figures(run: Path, settings: dict, *, device: str, bar) -> list[dict]:
    """``[{step, samples_seen, mse, mse_base, mse_arm, valid_steps}]``, one per checkpoint, each cached."""
    import incom.data
    from incom.checkpoint import POLICY_DIR
    from incom.policies.base import Policy
    bs, rows, dataset = batch_size(run), [], None
    for step, ckpt in checkpoints(run):
        path = run / CACHE_DIR / f"{ckpt.name}.json"
        cache = _read_cache(path)
        bar.set_postfix_str(f"{run.name} {ckpt.name}")
        if cache.get("heldout", {}).get("settings") != settings:
            policy = Policy.load(ckpt / POLICY_DIR, map_location=device)
            if dataset is None:  # one config per run, so one held-out dataset per run
                dataset = incom.data.make_dataset([settings["data"]], policy.config)
                if len(dataset) == 0:
                    raise ValueError(f"{settings['data']}: no held-out windows for {run}'s policy")
            cache["heldout"] = {"settings": settings,
                                "figures": _heldout(policy, dataset, settings["samples"])}
            _write_cache(path, cache)
        rows.append({"step": step, "samples_seen": step * bs, **cache["heldout"]["figures"]})
        bar.update(1)
    return rows


def wilson(successes: int, episodes: int, z: float = 1.0) -> tuple[float, float]:
    """Binomial score interval of a success rate (z = 1: ±1 standard error; unlike p ± √(p(1-p)/n) it is not
    zero-width at 0/n or n/n)."""
    p, zz = successes / episodes, z * z / episodes
    centre = (p + zz / 2) / (1 + zz)
    half = z * math.sqrt(p * (1 - p) / episodes + zz / (4 * episodes)) / (1 + zz)
    return max(0.0, centre - half), min(1.0, centre + half)


def _eval_step(path: Path, result: dict) -> int:
    """The training step of the checkpoint an eval JSON evaluated (``policy_dir`` .../step_NNNNNNN/policy)."""
    name = Path(str(result.get("policy_dir", ""))).parent.name
    if not (name.startswith("step_") and name[5:].isdigit()):
        raise ValueError(f"{path}: policy_dir {result.get('policy_dir')!r} is not a checkpoint's policy "
                         "(.../step_NNNNNNN/policy); narrow --evals to the run's checkpoint evaluations")
    return int(name[5:])


def _read_eval(path: Path) -> dict:
    try:
        result = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read as JSON ({e})") from e
    eps = result.get("episodes") if isinstance(result, dict) else None
    if (not isinstance(eps, list) or not eps or "task" not in result
            or not all(isinstance(e, dict) and {"success", "seed", "env_seed"} <= e.keys() for e in eps)):
        raise ValueError(f"{path}: not an `incom eval` result (task; episodes with success, seed, env_seed)")
    return result


def _pool(step: int, bs: int, found: list[tuple[Path, dict]]) -> dict:
    """A checkpoint's evaluations as one success count (same task, execute, overrides; no env seed twice)."""
    files = ", ".join(str(p) for p, _ in found)
    kinds = {(r["task"], r.get("execute"), json.dumps(r.get("overrides") or {}, sort_keys=True))
             for _, r in found}
    episodes = [e for _, r in found for e in r["episodes"]]
    env_seeds = [e["env_seed"] for e in episodes]
    if len(kinds) > 1 or len(set(env_seeds)) < len(env_seeds):
        raise ValueError(f"{files}: evaluations of step {step} differ in task, execute or overrides or "
                         "repeat env seeds; narrow --evals to one setting")
    return {"step": step, "samples_seen": step * bs, "task": found[0][1]["task"],
            "successes": sum(bool(e["success"]) for e in episodes), "episodes": len(episodes),
            "eval_seeds": sorted({e["seed"] for e in episodes}), "files": [str(p) for p, _ in found]}


def eval_points(run: Path, pattern: str = EVALS) -> list[dict]:
    """``[{step, samples_seen, task, successes, episodes, eval_seeds, files}]`` per evaluated checkpoint."""
    by_step = defaultdict(list)
    for path in sorted(run.glob(pattern)):
        result = _read_eval(path)
        by_step[_eval_step(path, result)].append((path, result))
    bs = batch_size(run)
    return [_pool(step, bs, found) for step, found in sorted(by_step.items())]


def _by_samples(runs: list[dict], key: str) -> list[tuple[int, list[dict]]]:
    """Each run's ``key`` rows grouped by training sample count, in increasing order."""
    by_x = defaultdict(list)
    for run in runs:
        for row in run[key]:
            by_x[row["samples_seen"]].append(row)
    return sorted(by_x.items())


def success_aggregate(runs: list[dict]) -> list[dict]:
    """Per sample count: successes and episodes pooled over the runs evaluated there, rate and interval."""
    out = []
    for x, points in _by_samples(runs, "evals"):
        k, n = sum(p["successes"] for p in points), sum(p["episodes"] for p in points)
        lo, hi = wilson(k, n)
        out.append({"samples_seen": x, "runs": len(points), "successes": k, "episodes": n, "rate": k / n,
                    "lo": lo, "hi": hi})
    return out


def aggregate(runs: list[dict]) -> list[dict]:
    """Per training sample count: how many runs have it and each figure's mean, std (ddof=0), min and max."""
    out = []
    for x, rows in _by_samples(runs, "checkpoints"):
        entry = {"samples_seen": x, "runs": len(rows)}
        for key in (k for k in FIGURES if k in rows[0]):
            v = np.array([r[key] for r in rows], dtype=np.float64)
            entry[key] = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()),
                          "max": float(v.max())}
        out.append(entry)
    return out


def learning_curves(curves: dict[str, list[Path]], heldout, *, samples: int = 128, evals: str = EVALS,
                    device: str | None = None) -> dict:
    """All runs' checkpoint and evaluation figures and their per-label aggregates (the ``--json`` payload)."""
    import torch
    from tqdm import tqdm
    heldout = Path(heldout)
    if not heldout.is_dir():
        raise ValueError(f"{heldout}: no such held-out demo folder")
    if samples < 1:
        raise ValueError(f"--samples must be >= 1, got {samples}")
    settings = {"data": str(heldout.resolve()), "samples": samples}
    total, points = 0, {}
    for run in (run for runs in curves.values() for run in runs):  # all checked first: a typo in the last run
        points[run] = eval_points(run, evals)  # should not surface after an hour of measuring the others
        total += len(checkpoints(run))
    tasks = {p["task"] for found in points.values() for p in found}
    if len(tasks) > 1:
        raise ValueError(f"--evals {evals!r} matches evaluations of several tasks {sorted(tasks)}; narrow it")
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    out = {"heldout": str(heldout), "samples": samples, "evals": evals, "task": next(iter(tasks), None),
           "curves": {}}
    with tqdm(total=total, desc="learning curve", dynamic_ncols=True) as bar:
        for label, runs in curves.items():
            figures = [{"run": str(run), "batch_size": batch_size(run), "evals": points[run],
                        "checkpoints": run_figures(run, settings, device=device, bar=bar)} for run in runs]
            out["curves"][label] = {"runs": figures, "mean": aggregate(figures),
                                    "success": success_aggregate(figures)}
    return out
