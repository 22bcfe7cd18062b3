"""Our analogues of the paper's Tables 1, 3 and 4 on the embedded HabLite suite, built one cell at a time.

A cell is one (table row, task, training seed): ``incom train`` on the task's demos, then ``incom eval`` on an
evaluation seed no demo uses (seed 1: env seeds 100000-100019). Each finished cell is a JSON under
``--cells-dir`` (``TASK/ROW_sSEED.json``, committed): the commands it ran, commit, machine, budget, timings,
success and every episode's outcome. A run skips the cells already there with the same ``config_key`` (a
hash of policy, overrides, budget, demos and evaluation; not of machine, paths, threads or commit), so the
tables fill up over sittings and machines (``--only`` runs some rows); a cell of another config is an error
unless ``--redo``. ``tables.md`` in ``--out`` is assembled from the cells alone; ``--render`` rebuilds it,
running nothing. Runs go ``--jobs`` at a time with ``--threads`` torch threads each (on 2 cores two 1-thread
runs beat one 2-thread run); their checkpoints stay under ``--work``, where a killed training run resumes.
Tables 3 and 4 (InCoM ablations) cover ``--ablation-tasks`` and are read against the full InCoM's Table 1
cells on those tasks, which they run too. Demos: ``--hold`` steps past the first success, by default the quick
start's (30 for pick, place and place_wide, which need it: ``benchmarks/results/pick.md``; 0 else);
``--perturb TASK=SCALE`` collects that task's demos with DART noise (``incom collect --perturb``; none by
default).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import NamedTuple

from tqdm import tqdm

from incom.checkpoint import latest_checkpoint, load_trainer_state
from incom.envs import EXPERT_VERSION
from incom.evaluate import closest_text

ROOT = Path(__file__).resolve().parent.parent
INCOM = [sys.executable, "-m", "incom"]
PRESET = "tiny"
DEMO_SEED = 1000  # first demo seed tried; incom eval's env seeds (seed * 100000 + episode) are far from these
EPISODE_KEYS = ("seed", "episode", "success", "success_at_end", "success_step", "failure", "outcome")  # kept

# (table, label) -> (policy, --set overrides); InCoM ablations are config switches of the one model.
METHODS = {
    ("1", "MLP (floor)"): ("mlp", []),
    ("1", "ACT"): ("act", []),
    ("1", "DP"): ("dp", []),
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
REFERENCE = ("1", "InCoM")  # the full model: the row Tables 3 and 4 are read against
TITLES = {"1": "Table 1 analogue: methods x tasks", "3": "Table 3 analogue: component ablations",
          "4": "Table 4 analogue: fine-grained ablations"}
LEGEND = ("Success once (MS-HAB's main metric): `k/n ±b (p %)`, k successes in n evaluation episodes "
          "pooled over the training seeds, ±b one binomial standard deviation in successes, √(n·p·(1−p)) "
          "(20 episodes at 50 %: ±2.2), p = k/n; `end k/n`: success at the episode's end. `not run`: no cell "
          "yet; `1 of 2 seeds`: some training seeds have no cell yet. `mean %` averages the row's tasks once "
          "every cell has run. Train min: mean training wall-clock minutes of a cell, summed over a resumed "
          "run's sittings (* a cell resumed a run whose checkpoints do not record them: its minutes are the "
          "last sitting's).")


class Cell(NamedTuple):
    table: str
    label: str
    task: str
    seed: int


# --- what a cell is ----------------------------------------------------------------------------------------

def slug(label: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_")


def rel(path: Path) -> str:
    """``path`` relative to the repository when inside it (commands run there): cells read alike anywhere."""
    path = Path(path).resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def cell_path(cell: Cell, a) -> Path:
    return a.cells_dir / cell.task / f"{slug(cell.label)}_s{cell.seed}.json"


def demo_dir(a, task: str) -> Path:
    """One folder per recipe: incom collect resumes a folder, so DART demos never join clean ones."""
    perturb = perturb_of(a, task)
    return a.work / "demos" / (f"{task}_perturb{perturb:g}" if perturb else task)


def hold_of(a, task: str) -> int:
    return a.hold.get(task, a.hold.get("", 0))


def perturb_of(a, task: str) -> float:
    return a.perturb.get(task, a.perturb.get("", 0.0))


def demos_config(a, task: str) -> dict:
    """The demos' recipe; ``perturb`` only when set, so the cells made before it keep their config_key."""
    perturb = perturb_of(a, task)
    return {"task": task, "n": a.demos, "first_seed": DEMO_SEED, "hold": hold_of(a, task),
            "expert": EXPERT_VERSION} | ({"perturb": perturb} if perturb else {})


def config(cell: Cell, a) -> dict:
    """What decides a cell's result, hashed into its config_key; machine, paths, threads and commit do not."""
    policy, overrides = METHODS[cell.table, cell.label]
    return {"policy": policy, "overrides": overrides, "model": model_config(policy, overrides),
            "train": {"preset": PRESET, "steps": a.steps, "batch_size": a.batch_size, "lr": a.lr,
                      "warmup": a.warmup},
            "demos": demos_config(a, cell.task),
            "eval": {"task": cell.task, "seed": a.eval_seed, "episodes": a.episodes, "execute": a.execute}}


def model_config(policy: str, overrides: list[str]) -> dict:
    """The preset's config with the row's overrides, as training resolves it: a preset changed since a cell
    was made changes its key, so the cell is not silently reused."""
    from incom.config import parse_overrides, replace, to_dict
    from incom.policies import policy_class
    cfg = replace(policy_class(policy).preset_config(PRESET), **parse_overrides(overrides))
    return json.loads(json.dumps(to_dict(cfg)))  # as a cell's JSON reads back (tuples are lists)


def config_key(cfg: dict) -> str:
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:12]


def plan(a) -> list[Cell]:
    """Every cell the tables ask for, training seed outermost: one seed of everything finishes first."""
    pairs = [(t, label, task) for (t, label) in METHODS if t in a.tables for task in tasks_of(a, t)]
    if {"3", "4"} & set(a.tables):
        pairs += [(*REFERENCE, task) for task in a.ablation_tasks]
    return [Cell(*p, seed) for seed in a.train_seeds for p in dict.fromkeys(pairs)]


def tasks_of(a, table: str) -> list[str]:
    return a.tasks if table == "1" else a.ablation_tasks


def wanted(cells: list[Cell], a) -> list[Cell]:
    """The cells of the rows ``--only`` names by a substring of their label (any case); all without it."""
    if not a.only:
        return cells
    picked = [c for c in cells if any(o.lower() in c.label.lower() for o in a.only)]
    if not picked:
        labels = ", ".join(dict.fromkeys(c.label for c in cells))
        raise SystemExit(f"tables.py: --only {shlex.join(a.only)} matches no row of these tables ({labels})")
    return picked


def load_done(cells: list[Cell], a) -> dict[Cell, dict]:
    """The cells already there with today's config; one of another config is an error (--redo: not done)."""
    done, stale = {}, []
    for cell in cells:
        path = cell_path(cell, a)
        if not path.exists():
            continue
        saved, cfg = json.loads(path.read_text()), config(cell, a)
        if same_config(saved, cfg):
            done[cell] = saved
        elif not a.redo:
            stale.append(f"{rel(path)} ({'; '.join(differences(saved['config'], cfg))})")
    if stale:
        raise SystemExit("tables.py: these cells were made with another config: " + ", ".join(stale)
                         + ". Delete them, or pass --redo to run them again with this one.")
    return done


def same_config(saved: dict, cfg: dict) -> bool:
    """The same key, or the same once the model fields added since the cell was made are left out where
    they hold their declared default: such a field keeps an older config's meaning, as its checkpoint's."""
    return saved["config_key"] == config_key(cfg) or not differences(saved["config"], cfg)


def differences(old: dict, new: dict) -> list[str]:
    added = _added_defaults(old, new)
    old, new = _flat(old), {k: v for k, v in _flat(new).items() if k not in added}
    return [f"{k} {old.get(k)!r}, now {new.get(k)!r}" for k in sorted(old.keys() | new.keys())
            if old.get(k) != new.get(k)]


def _added_defaults(old: dict, new: dict) -> set[str]:
    """Flat keys of ``new``'s model config that ``old`` lacks and that hold the config class's default."""
    from incom.config import to_dict
    from incom.policies import policy_class
    default = _flat({"model": json.loads(json.dumps(to_dict(policy_class(new["policy"]).config_class())))})
    flat_old = _flat(old)
    return {k for k, v in _flat(new).items() if k.startswith("model.") and k not in flat_old
            and k in default and default[k] == v}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out |= _flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v}
    return out


# --- running a cell ----------------------------------------------------------------------------------------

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


def collect_demos(tasks, a) -> None:
    """Each task's demos, once (incom collect resumes a folder and keeps its first N successful seeds)."""
    for task in tasks:
        perturb = perturb_of(a, task)
        run(INCOM + ["collect", "--task", task, "--episodes", str(a.demos), "--out", rel(demo_dir(a, task)),
                     "--seed", str(DEMO_SEED), "--workers", str(a.jobs), "--hold", str(hold_of(a, task))]
            + (["--perturb", str(perturb)] if perturb else []))


def demo_seeds(folder: Path) -> list[int]:
    return sorted(int(p.stem.rpartition("_seed")[2]) for p in folder.glob("*_seed*.h5"))


def run_cell(cell: Cell, a) -> dict:
    """Train and evaluate one cell, then write its JSON (atomically: a killed run leaves no half cell)."""
    cfg = config(cell, a)
    data = {"table": cell.table, "row": cell.label, "task": cell.task, "train_seed": cell.seed,
            "config_key": config_key(cfg), "config": cfg, "commit": commit(), "machine": machine()}
    work = a.work / cell.task / f"{slug(cell.label)}_s{cell.seed}_{data['config_key']}"  # never another's run
    work.mkdir(parents=True, exist_ok=True)
    data["train"] = train(cell, cfg, work, a)
    data["eval"], result = evaluate(cell, cfg, work, a)
    data |= outcome(result)
    path = cell_path(cell, a)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".json.tmp").write_text(json.dumps(data, indent=1) + "\n")
    os.replace(path.with_suffix(".json.tmp"), path)
    return data


def train(cell: Cell, cfg: dict, work: Path, a) -> dict:
    """Train under ``work``, resuming a killed run from its checkpoint; what ran and how long it took (the
    run's own training seconds over every sitting where its checkpoint has them, else this sitting's)."""
    t, demos = cfg["train"], demo_dir(a, cell.task)
    cmd = INCOM + ["train", "--data", rel(demos), "--policy", cfg["policy"], "--preset", t["preset"],
                   "--out", rel(work / "run"), "--steps", str(t["steps"]),
                   "--batch-size", str(t["batch_size"]), "--lr", str(t["lr"]), "--warmup", str(t["warmup"]),
                   "--seed", str(cell.seed), "--save-every", str(max(1, t["steps"] // 4)),
                   "--num-workers", "0", "--threads", str(a.threads)]
    cmd += [x for o in cfg["overrides"] for x in ("--set", o)]
    resumed = (work / "run" / "checkpoints").exists()
    cmd += ["--resume"] if resumed else []
    t0 = time.perf_counter()
    run(cmd, work / "log.txt", a.threads)
    sitting = round(time.perf_counter() - t0, 1)
    own = own_seconds(work / "run")
    return {"command": shlex.join(cmd), "threads": a.threads, "demos": rel(demos),
            "demo_seeds": demo_seeds(demos), "seconds": sitting if own is None else round(own, 1),
            "seconds_of": "sitting" if own is None else "run", "resumed": resumed}


def own_seconds(run_dir: Path) -> float | None:
    """The training seconds the run's newest checkpoint records over all its sittings (None: not recorded)."""
    ckpt = latest_checkpoint(run_dir)
    return None if ckpt is None else load_trainer_state(ckpt).get("train_seconds")


def evaluate(cell: Cell, cfg: dict, work: Path, a) -> tuple[dict, dict]:
    """``incom eval`` of the trained run: (what ran and how long it took, the eval result)."""
    e = cfg["eval"]
    out = work / "run" / "eval" / f"{cell.task}_seed{e['seed']}.json"
    cmd = INCOM + ["eval", "--run", rel(work / "run"), "--task", cell.task, "--episodes", str(e["episodes"]),
                   "--seeds", str(e["seed"]), "--execute", str(e["execute"]), "--threads", str(a.threads),
                   "--out", rel(out)]
    t0 = time.perf_counter()
    run(cmd, work / "log.txt", a.threads)
    seconds, result = round(time.perf_counter() - t0, 1), json.loads(out.read_text())
    env = [r["env_seed"] for r in result["episodes"]]
    return {"command": shlex.join(cmd), "env_seeds": [min(env), max(env)], "seconds": seconds}, result


def outcome(result: dict) -> dict:
    """What a cell keeps of an eval result: successes once and at the end, failure counts, episodes' small
    fields (not their actions)."""
    episodes = [{k: r.get(k) for k in EPISODE_KEYS} for r in result["episodes"]]
    n, at_end = len(episodes), [r["success_at_end"] for r in episodes]
    return {"success_once": {"successes": sum(r["success"] for r in episodes), "episodes": n},
            "success_at_end": None if None in at_end else {"successes": sum(at_end), "episodes": n},
            "failures": result["failures"], "episodes": episodes}


def commit() -> dict:
    """HEAD's short hash; dirty: tracked files differ from it (benchmarks/results aside: runs rewrite it)."""
    git = ["git", "-C", str(ROOT)]
    head = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False)
    status = subprocess.run(git + ["status", "--porcelain", "--untracked-files=no", "--", ".",
                                   ":(exclude)benchmarks/results"],
                            capture_output=True, text=True, check=False)
    return {"hash": head.stdout.strip() or None, "dirty": bool(status.stdout.strip())}


def machine() -> dict:
    return {"node": platform.node(), "cores": len(os.sched_getaffinity(0)), "cpu": cpu_model(),
            "gpus": gpus()}


def cpu_model() -> str | None:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    return next((line.partition(":")[2].strip() for line in lines if line.startswith("model name")), None)


def gpus() -> list[str]:
    """The NVIDIA GPUs (train and eval take CUDA where there is one); [] where nvidia-smi is absent."""
    if shutil.which("nvidia-smi") is None:
        return []
    names = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                           text=True, check=False).stdout
    return [n.strip() for n in names.splitlines() if n.strip()]


def run_all(pending: list[Cell], done: dict[Cell, dict], a, head: str) -> list[str]:
    """Run the pending cells --jobs at a time, rewriting tables.md after each; the failed ones' messages."""
    failed = []
    with ThreadPoolExecutor(a.jobs) as pool:
        futures = {pool.submit(run_cell, cell, a): cell for cell in pending}
        try:
            for fut in tqdm(as_completed(futures), total=len(futures), desc="cells", dynamic_ncols=True):
                try:
                    done[futures[fut]] = fut.result()
                except RuntimeError as e:  # one failed stage does not stop the night's other cells
                    failed.append(str(e))
                write_md(done, a, head)
        finally:
            for fut in futures:  # Ctrl-C: the queued cells do not start
                fut.cancel()
    return failed


# --- tables.md ---------------------------------------------------------------------------------------------

def binomial_sd(successes: int, n: int) -> float:
    """One binomial standard deviation in successes, √(n·p·(1−p)) at p = successes/n."""
    p = successes / n
    return math.sqrt(n * p * (1 - p))


def pooled(cells: list[dict]) -> dict:
    """A (row, task)'s cells pooled over their training seeds."""
    ends = [c["success_at_end"] for c in cells]
    return {"k": sum(c["success_once"]["successes"] for c in cells),
            "n": sum(c["success_once"]["episodes"] for c in cells),
            "end": None if None in ends else sum(e["successes"] for e in ends), "seeds": len(cells),
            "train_min": sum(c["train"]["seconds"] for c in cells) / 60 / len(cells),
            "resumed": any(sitting_only(c["train"]) for c in cells),
            "failures": sum((Counter(c["failures"]) for c in cells), Counter()),
            "closest": closest_text([e for c in cells for e in c.get("episodes", [])])}


def sitting_only(train: dict) -> bool:
    """A resumed run's seconds are the last sitting's when its checkpoints predate ``train_seconds``."""
    return train["resumed"] and train.get("seconds_of", "sitting") == "sitting"


def success_text(p: dict | None, seeds: int) -> str:
    if p is None:
        return "not run"
    text = f"{p['k']}/{p['n']} ±{binomial_sd(p['k'], p['n']):.1f} ({100 * p['k'] / p['n']:.1f} %)"
    text += "" if p["end"] is None else f" · end {p['end']}/{p['n']}"
    return text + ("" if p["seeds"] == seeds else f" · {p['seeds']} of {seeds} seeds")


def mean_text(pools: list[dict | None], seeds: int) -> str:
    """The mean success once % over the row's tasks, only once every cell of the row has run."""
    if any(p is None or p["seeds"] < seeds for p in pools):
        return "-"
    return f"{sum(100 * p['k'] / p['n'] for p in pools) / len(pools):.1f}"


def detail_line(name: str, task: str, p: dict, seeds: int) -> str:
    failures = ", ".join(f"`{k}` {v}" for k, v in p["failures"].most_common(3)) or "none"
    minutes = f"{p['train_min']:.1f}{' *' if p['resumed'] else ''}"
    return f"| {name} | {task} | {p['seeds']} of {seeds} | {minutes} | {p['closest'] or '-'} | {failures} |"


def section(table: str, found: dict, tasks: list[str], seeds: list[int]) -> list[str]:
    """One table: the success matrix, then each (row, task)'s seeds, training minutes and failure labels."""
    rows = [(label, label) for (t, label) in METHODS if t == table]
    if table != "1":  # the ablations are read against the full model's Table 1 cells
        rows.insert(0, (f"{REFERENCE[1]} (full, from Table 1)", REFERENCE[1]))
    lines = [f"### {TITLES[table]}", "", "| method | " + " | ".join(tasks) + " | mean % |",
             "|---|" + "---|" * (len(tasks) + 1)]
    details = []
    for name, label in rows:
        pools = [pool(found, label, task, seeds) for task in tasks]
        lines.append(f"| {name} | " + " | ".join(success_text(p, len(seeds)) for p in pools)
                     + f" | {mean_text(pools, len(seeds))} |")
        details += [detail_line(name, t, p, len(seeds)) for t, p in zip(tasks, pools) if p is not None]
    head = [("| method | task | training seeds | train min | closest gripper-target (place: object-goal "
             "at the end) | most frequent failures (at the end) |"), "|---|---|---|---|---|---|"]
    return lines + ([""] + head + details if details else []) + [""]


def pool(found: dict, label: str, task: str, seeds: list[int]) -> dict | None:
    cells = [found[label, task, s] for s in seeds if (label, task, s) in found]
    return pooled(cells) if cells else None


def markdown(found: dict[tuple[str, str, int], dict], tasks: dict[str, list[str]], seeds: list[int],
             header: str) -> str:
    """tables.md from the cells keyed (row label, task, training seed); ``tasks``: each table's columns."""
    if not found:
        return header + "\n\nNo cell has been run yet: no cell JSON matches this command's config.\n"
    lines = [header, "", LEGEND, ""]
    for table, columns in tasks.items():
        lines += section(table, found, columns, seeds)
    return "\n".join(lines)


def header(a) -> str:
    command = shlex.join(["python", "benchmarks/tables.py", *(x for x in a.argv if x != "--render")])
    tasks = list(dict.fromkeys(t for table in a.tables for t in tasks_of(a, table)))
    holds = {hold_of(a, t) for t in tasks}
    hold = str(min(holds)) if len(holds) == 1 else ", ".join(f"{t} {hold_of(a, t)}" for t in tasks)
    dart = ", ".join(f"{t} {perturb_of(a, t):g}" for t in tasks if perturb_of(a, t))
    return (f"<!-- command: {command} -->\n\n"
            f"Assembled from the cell JSONs under `{rel(a.cells_dir)}/` (one per row, task and training "
            "seed, each written by the run that made it): every cell's JSON holds its own commands, commit "
            f"and machine, which may differ between cells. `{command} --render` rebuilds this file.\n\n"
            f"Every cell: {PRESET} preset, {a.steps} steps (batch {a.batch_size}, lr {a.lr}, "
            f"warmup {a.warmup}), "
            f"{a.demos} demos per task (seeds from {DEMO_SEED}, --hold {hold}"
            f"{f', DART --perturb {dart}' if dart else ''}), training seeds "
            f"{' '.join(map(str, a.train_seeds))}; `incom eval` seed {a.eval_seed}, {a.episodes} episodes, "
            f"re-plan every {a.execute} actions.")


def write_md(done: dict[Cell, dict], a, head: str) -> Path:
    found = {(c.label, c.task, c.seed): data for c, data in done.items()}
    text = markdown(found, {t: tasks_of(a, t) for t in a.tables}, a.train_seeds, head)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "tables.md.tmp").write_text(text)
    os.replace(a.out / "tables.md.tmp", a.out / "tables.md")
    return a.out / "tables.md"


# --- CLI ---------------------------------------------------------------------------------------------------

def per_task_arg(values: list[str], flag: str, unit: str, pattern: str, cast) -> dict:
    """``FLAG 0`` or ``FLAG pick=30 place=30`` -> {task: value}; "" is every other task."""
    out = {}
    for value in values:
        task, _, text = value.rpartition("=")
        if not re.fullmatch(pattern, text):
            raise SystemExit(f"tables.py: {flag} {value}: give {unit} or TASK={unit} ({unit} >= 0)")
        out[task] = cast(text)
    return out


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["pick", "place", "open", "close"], help="Table 1 tasks")
    p.add_argument("--ablation-tasks", nargs="+", default=["close"], help="tasks of Tables 3 and 4")
    p.add_argument("--tables", nargs="+", default=["1", "3", "4"], choices=sorted(TITLES))
    p.add_argument("--only", nargs="+", metavar="ROW-SUBSTRING",
                   help="run only the rows whose label contains one of these (any case); tables.md shows all")
    p.add_argument("--train-seeds", type=int, nargs="+", default=[1, 2], help="a cell per training seed")
    p.add_argument("--eval-seed", type=int, default=1,
                   help="incom eval seed: env seeds SEED*100000 + episode, which no demo uses")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per cell")
    p.add_argument("--execute", type=int, default=4, help="actions run per chunk before re-planning")
    p.add_argument("--demos", type=int, default=30, help="demos per task (seeds from 1000)")
    p.add_argument("--hold", nargs="+", default=["0", "pick=30", "place=30", "place_wide=30"],
                   metavar="[TASK=]STEPS", help="incom collect --hold: expert steps recorded past the first "
                   "success (the quick start's: 30 for pick, place and place_wide, 0 else)")
    p.add_argument("--perturb", nargs="+", default=[], metavar="[TASK=]SCALE",
                   help="incom collect --perturb: DART noise in the demos (none by default)")
    p.add_argument("--steps", type=int, default=2400)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--jobs", type=int, default=2, help="cells run in parallel")
    p.add_argument("--threads", type=int, default=1, help="torch threads per run")
    p.add_argument("--work", default=str(ROOT / "runs" / "tables"),
                   help="demos (WORK/demos/TASK) and training runs; never committed")
    p.add_argument("--cells-dir", default=str(ROOT / "benchmarks" / "results" / "tables"),
                   help="the cell JSONs, TASK/ROW_sSEED.json (committed)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="where tables.md goes")
    p.add_argument("--render", action="store_true", help="only rebuild tables.md from the cell JSONs")
    p.add_argument("--redo", action="store_true",
                   help="run again the cells whose JSON holds another config (without it they are an error)")
    a = p.parse_args(argv)
    a.argv = sys.argv[1:] if argv is None else list(argv)
    a.work, a.cells_dir, a.out = (Path(x).resolve() for x in (a.work, a.cells_dir, a.out))
    a.hold = per_task_arg(a.hold, "--hold", "STEPS", r"\d+", int)
    a.perturb = per_task_arg(a.perturb, "--perturb", "SCALE", r"\d+(\.\d*)?|\.\d+", float)
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    cells = plan(a)
    done, head = load_done(cells, a), header(a)
    if a.render:
        print(write_md(done, a, head).read_text())
        return 0
    todo = wanted(cells, a)
    for cell in todo:
        if cell in done:
            print(f"skip {rel(cell_path(cell, a))}: done with this config ({done[cell]['config_key']})")
    pending = [c for c in todo if c not in done]
    collect_demos(dict.fromkeys(c.task for c in pending), a)
    failed = run_all(pending, done, a, head)
    print(write_md(done, a, head).read_text())
    for message in failed:
        print(f"tables.py: cell failed: {message}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
