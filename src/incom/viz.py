"""``incom plot``: matplotlib PNGs of the paper's analysis figures.

- ``scale-weights``: IDPPM's w_S, w_M, w_D over one evaluation episode, base / arm motion shaded
  (App. "Multi-scale Modulation Weights Analysis").
- ``attention``: head-averaged patch-to-patch attention of the shallow / mid / deep layers for five query
  patches, a 3×5 grid of heat maps over the image with white hollow circles at the query centres (App.
  "Visualization Analysis of Feature Receptive Field and Multi-scale Spatial Attention").
- ``success``: grouped bar chart of the success rate per (method, task) with its error bar.
- ``learning-curve``: against training samples seen, success at each evaluated checkpoint (``incom eval``
  JSONs in the runs: successes/episodes over a label's runs, binomial bar) and, beside it, the held-out action
  MSE of every checkpoint (mean over runs, min-max band, each run a thin line); ``incom.curve`` gathers them.

``success`` reads ``incom eval`` result JSONs (``task``, ``policy``, ``mean``, ``std``, optional ``run``: bar
± std over seeds), tables JSONs of this schema, rates as fractions in [0, 1]::

    {"rows": [{"method": "InCoM", "task": "pick", "mean": 0.42, "std": 0.03}, ...]}

and ``benchmarks/tables.py`` cell JSONs (files, or folders searched for them): a (row, task)'s cells pooled
over their training seeds, successes/episodes with a ±1 binomial s.d. bar (``--table`` keeps one table's).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

LEVEL_NAMES = ("shallow", "mid", "deep")
WEIGHT_NAMES = ("$w_S$", "$w_M$", "$w_D$")
H5_HEAD_RGB = "traj_0/obs/sensor_data/fetch_head/rgb"


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt
    return plt


def _read_json(path) -> dict | list:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def _save(fig, out) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    _pyplot().close(fig)
    print(f"wrote {out}")
    return out


# --- scale weights ------------------------------------------------------------------------------------------

def segments(mask) -> list[tuple[int, int]]:
    """Half-open ``[start, end)`` runs of True steps in a 1-D boolean sequence."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def motion_segments(actions, layout, base_threshold: float = 0.05,
                    arm_threshold: float = 0.05) -> dict[str, list[tuple[int, int]]]:
    """Steps where the base / the arm moves, as ``{"base": [(start, end), ...], "arm": [...]}``.

    A part moves where the L2 norm of its per-step increment exceeds its threshold; the increment is the
    action itself for increment parts and the step-to-step difference for absolute ones (as IDPPM's Eq. 2).
    Gripper dims are left out of the arm: on Fetch the gripper command is an absolute finger target, never 0.
    """
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != layout.dim:
        raise ValueError(f"actions must be (T, {layout.dim}) for layout {layout.name!r}, got shape {a.shape}")
    arm = [i for i in layout.arm if not (layout.names and "gripper" in layout.names[i])]

    absolute = np.isin(np.arange(layout.dim), layout.absolute)
    steps = np.where(absolute, np.diff(a, axis=0, prepend=a[:1]), a)

    def moving(dims, threshold):
        return segments(np.linalg.norm(steps[:, list(dims)], axis=1) > threshold)

    return {"base": moving(layout.base, base_threshold), "arm": moving(arm, arm_threshold)}


def load_episode(path, episode: int = 0) -> tuple[dict, dict]:
    """(eval result, its ``episode``-th record) with (T, 3) scale weights aligned to (T, A) actions."""
    result = _read_json(path)
    episodes = result.get("episodes") if isinstance(result, dict) else None
    if not episodes:
        raise ValueError(f"{path}: no 'episodes' list (not an `incom eval` result JSON)")
    if not 0 <= episode < len(episodes):
        raise ValueError(f"{path}: episode index {episode} out of range (file has {len(episodes)} episodes)")
    rec = episodes[episode]
    if not rec.get("scale_weights"):
        raise ValueError(f"{path}: episode {episode} has no 'scale_weights' (policy {result.get('policy')!r} "
                         "is not an InCoM run)")
    w, a = np.asarray(rec["scale_weights"], float), np.asarray(rec.get("actions", []), float)
    if w.ndim != 2 or w.shape[1] != 3:
        raise ValueError(f"{path}: episode {episode} field 'scale_weights' must be (T, 3), "
                         f"got shape {w.shape}")
    if a.ndim != 2 or len(a) != len(w):
        raise ValueError(f"{path}: episode {episode} field 'actions' has shape {a.shape}, expected "
                         f"({len(w)}, A) to match 'scale_weights'")
    return result, rec


def infer_layout(action_dim: int, name: str | None = None):
    """The named layout, else the only known layout with ``action_dim`` dims."""
    from incom.layout import LAYOUTS, get_layout
    if name:
        return get_layout(name)
    matches = [lay for lay in LAYOUTS.values() if lay.dim == action_dim]
    if len(matches) != 1:
        raise ValueError(f"cannot infer the action layout from {action_dim}-D actions; pass --layout "
                         f"({sorted(LAYOUTS)})")
    return matches[0]


def plot_scale_weights(path, out, episode: int = 0, layout: str | None = None, base_threshold: float = 0.05,
                       arm_threshold: float = 0.05, note: str = "") -> Path:
    result, rec = load_episode(path, episode)
    w, a = np.asarray(rec["scale_weights"]), np.asarray(rec["actions"])
    lay = infer_layout(a.shape[1], layout)
    segs = motion_segments(a, lay, base_threshold, arm_threshold)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for part, colour in (("base", "tab:blue"), ("arm", "tab:orange")):
        for i, (s, e) in enumerate(segs[part]):
            ax.axvspan(s - 0.5, e - 0.5, color=colour, alpha=0.15, lw=0,
                       label=f"{part} moving" if i == 0 else None)
    steps = np.arange(len(w))
    for k, (name, colour) in enumerate(zip(WEIGHT_NAMES, ("tab:red", "tab:green", "tab:purple"))):
        ax.plot(steps, w[:, k], color=colour, lw=1.8, label=name)
    ax.set(xlabel="control step", ylabel="modulation weight", xlim=(-0.5, len(w) - 0.5), ylim=(0, 1))
    status = "success" if rec.get("success") else "failure"
    ax.set_title(f"{result.get('task', '?')} — {result.get('policy', '?')}, seed {rec.get('seed')} "
                 f"episode {rec.get('episode')}: {status}{note}")
    ax.legend(loc="upper right", fontsize=8, ncol=5)
    return _save(fig, out)


# --- attention ----------------------------------------------------------------------------------------------

def query_patches(grid: int) -> list[tuple[int, int]]:
    """(row, col) of the image centre and four patches near the corners, ~1/5 of the grid in from the edge."""
    m = max(1, round(grid / 5))  # off the border row/column: ViT edge effects (paper App.)
    c, far = grid // 2, grid - 1 - m
    return [(c, c), (m, m), (m, far), (far, m), (far, far)]


def load_image(path) -> np.ndarray:
    """(H, W, 3) uint8 from a PNG/JPEG, or the first head-camera frame of a ManiSkill h5 demo."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such image file")
    if path.suffix.lower() in (".h5", ".hdf5"):
        import h5py
        with h5py.File(path, "r") as f:
            if H5_HEAD_RGB not in f:
                raise ValueError(f"{path}: no dataset {H5_HEAD_RGB!r}")
            img = np.asarray(f[H5_HEAD_RGB][0])
    else:
        try:
            img = _pyplot().imread(path)
        except Exception as e:  # PIL/matplotlib raise several types for unreadable files
            raise ValueError(f"{path}: cannot read image ({e})") from e
        if img.dtype != np.uint8:
            img = np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] not in (3, 4):
        raise ValueError(f"{path}: expected an (H, W, 3) RGB image, got shape {img.shape}")
    return np.ascontiguousarray(img[..., :3])


def attention_maps(vision, image: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """(3, 5, g, g) attention maps of the S/M/D levels for the five query patches, and those (row, col)s."""
    import torch
    g = vision.grid
    queries = query_patches(g)
    images = torch.from_numpy(image).permute(2, 0, 1)[None].to(next(vision.parameters()).device)
    maps = vision.patch_attention(images, [r * g + c for r, c in queries])  # (levels, 1, Q, P)
    return maps[:, 0].reshape(len(maps), len(queries), g, g).cpu().numpy(), queries


def plot_attention(vision, image: np.ndarray, out, note: str = "") -> Path:
    maps, queries = attention_maps(vision, image)
    H, W = image.shape[:2]
    g = vision.grid
    plt = _pyplot()
    fig, axes = plt.subplots(len(maps), len(queries), figsize=(2.2 * len(queries), 2.2 * len(maps)),
                             squeeze=False)
    for i, row in enumerate(axes):
        for j, ax in enumerate(row):
            m = maps[i, j]
            span = m.max() - m.min()
            ax.imshow(image)
            ax.imshow((m - m.min()) / (span if span > 0 else 1.0), cmap="jet", alpha=0.5, extent=(0, W, H, 0),
                      interpolation="bilinear", vmin=0, vmax=1)  # linear per-map normalisation, as the paper
            r, c = queries[j]
            ax.add_patch(plt.Circle(((c + 0.5) * W / g, (r + 0.5) * H / g), radius=0.35 * W / g, fill=False,
                                    edgecolor="white", lw=1.5))
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(f"{LEVEL_NAMES[i]} (layer {vision.cfg.levels[i]})")
            if i == 0:
                ax.set_title(f"query ({r}, {c})", fontsize=9)
    fig.suptitle(f"patch-to-patch attention{note}", fontsize=10)
    return _save(fig, out)


def load_vision(run: str | None, preset: str | None, seed: int = 0):
    """The ``VisionEncoder`` of a saved policy (run, checkpoint or policy dir) or of a fresh InCoM preset."""
    import torch

    from incom.model.vision import VisionEncoder
    from incom.policies.base import Policy, policy_class
    if (run is None) == (preset is None):
        raise ValueError("give exactly one of --run and --preset")
    if run is not None:
        from incom.checkpoint import latest_policy_dir
        policy = Policy.load(latest_policy_dir(run))
    else:
        torch.manual_seed(seed)
        policy = policy_class("incom").from_preset(preset)
    vision = getattr(policy, "vision", None)
    if not isinstance(vision, VisionEncoder):  # a wrong --run is bad input: ValueError, as in the CLI
        raise ValueError(f"policy {policy.name!r} ({run or preset}) has no ViT encoder (policy.vision)")  # noqa: TRY004
    return vision.eval()


# --- success ------------------------------------------------------------------------------------------------

# The bar's meaning, by whether the rows are pooled cells: (False,) none, (True,) all, (False, True) some.
SUCCESS_TITLES = {(False,): "success rate, mean ± std over seeds",
                  (True,): "success once: successes/episodes pooled over training seeds, bar ±1 binomial sd",
                  (False, True): "success rate, bar ± std over seeds (eval results), ±1 binomial sd (cells)"}
CELL_KEYS = {"config_key", "row", "task", "train_seed", "success_once"}  # what marks a tables.py cell


def success_rows(paths, table: str | None = None) -> list[dict]:
    """``[{method, task, mean, std}]`` from eval result, tables and cell JSONs (see the module docstring); a
    pooled (row, task) of cells also has ``successes``, ``episodes``, ``seeds``; ``table``: its cells only."""
    rows, origin, cells = [], [], []
    for path, data in _success_inputs(paths):
        if _is_cell(data):
            cells.append((path, data))
            continue
        found = _result_rows(path, data)
        rows += found
        origin += [Path(path).stem] * len(found)
    pooled = _pool_cells([(p, c) for p, c in cells if table is None or c.get("table") == table])
    return _disambiguate(rows + pooled, origin + ["cells"] * len(pooled))


def _success_inputs(paths):
    """(path, JSON) of each file; a folder gives the cell JSONs under it (other JSONs there are skipped)."""
    for path in map(Path, paths):
        if not path.is_dir():
            yield path, _read_json(path)
            continue
        for f in sorted(path.rglob("*.json")):
            data = _read_json(f)
            if _is_cell(data):
                yield f, data



def _is_cell(data) -> bool:
    """A ``benchmarks/tables.py`` cell: one (row, task, training seed) trained and evaluated."""
    return isinstance(data, dict) and CELL_KEYS <= data.keys()


def _result_rows(path, data) -> list[dict]:
    """The checked rows of an eval result or a tables JSON."""
    if isinstance(data, dict) and "rows" in data:
        found = data["rows"]
    elif isinstance(data, dict) and {"task", "policy", "mean", "std"} <= data.keys():
        found = [{"method": data["policy"], "task": data["task"], "mean": data["mean"],
                  "std": data["std"], "run": data.get("run")}]
    else:
        raise ValueError(f"{path}: neither an eval result (task, policy, mean, std), a tables JSON (rows) "
                         "nor a tables.py cell (config_key, row, task, train_seed, success_once)")
    for k, row in enumerate(found):
        missing = [f for f in ("method", "task", "mean", "std") if not isinstance(row, dict) or f not in row]
        if missing:
            raise ValueError(f"{path}: row {k} lacks field(s) {missing}")
        for f in ("mean", "std"):
            if not 0.0 <= float(row[f]) <= 1.0:
                raise ValueError(f"{path}: row {k} field {f!r} = {row[f]} is not a fraction in [0, 1]")
    return [dict(row, mean=float(row["mean"]), std=float(row["std"])) for row in found]


def _pool_cells(cells: list[tuple[Path, dict]]) -> list[dict]:
    """One row per (row, task), in the order first met: its cells pooled over their training seeds."""
    groups: dict[tuple[str, str], list[tuple[Path, dict]]] = {}
    for path, cell in cells:
        groups.setdefault((cell["row"], cell["task"]), []).append((path, cell))
    return [_pooled_row(method, task, group) for (method, task), group in groups.items()]


def _pooled_row(method: str, task: str, group: list[tuple[Path, dict]]) -> dict:
    """successes/episodes over the cells; ``std`` the binomial s.d. of that rate, √(p(1−p)/n)."""
    names = ", ".join(str(p) for p, _ in group)
    if len({c["config_key"] for _, c in group}) > 1:  # pooling other budgets would average other experiments
        raise ValueError(f"success: {method} on {task}: cells {names} were made with different configs "
                         "(config_key); give one config's cells")
    seeds = [c["train_seed"] for _, c in group]
    if len(set(seeds)) < len(seeds):
        raise ValueError(f"success: {method} on {task}: a training seed appears twice among {names}")
    k = sum(c["success_once"]["successes"] for _, c in group)
    n = sum(c["success_once"]["episodes"] for _, c in group)
    return {"method": method, "task": task, "mean": k / n, "std": float(np.sqrt(k / n * (1 - k / n) / n)),
            "successes": k, "episodes": n, "seeds": len(group)}


def _disambiguate(rows: list[dict], origin: list[str]) -> list[dict]:
    """Label repeated (method, task) rows (e.g. ablation runs of one policy) by their run dir or file name."""
    keys = [(r["method"], r["task"]) for r in rows]
    for r, key, name in zip(rows, keys, origin):
        if keys.count(key) > 1:
            r["method"] = f"{r['method']} ({Path(r['run']).name if r.get('run') else name})"
    keys = [(r["method"], r["task"]) for r in rows]
    dup = {k for k in keys if keys.count(k) > 1}
    if dup:
        raise ValueError(f"success: (method, task) pairs {sorted(dup)} appear more than once")
    return rows


def plot_success(paths, out, note: str = "", table: str | None = None) -> Path:
    rows = success_rows(paths, table)
    if not rows:
        raise ValueError("success: no result rows in " + ", ".join(map(str, paths)))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by_pair = {(r["method"], r["task"]): r for r in rows}
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(5.0, 1.2 * len(tasks) * max(1, len(methods)) ** 0.5 + 2), 3.8))
    width = 0.8 / len(methods)
    x = np.arange(len(tasks))
    for k, method in enumerate(methods):
        sel = [by_pair[(method, t)] for t in tasks if (method, t) in by_pair]
        idx = [tasks.index(r["task"]) for r in sel]
        bars = ax.bar(x[idx] + (k - (len(methods) - 1) / 2) * width, [100 * r["mean"] for r in sel], width,
                      yerr=[100 * r["std"] for r in sel], capsize=3, label=method)
        ax.bar_label(bars, [f"{r['successes']}/{r['episodes']}" if "successes" in r else "" for r in sel],
                     fontsize=6, padding=2)
    ax.set_xticks(x, tasks)
    ax.set(ylabel="success rate (%)", ylim=(0, 105))
    ax.set_title(SUCCESS_TITLES[tuple(sorted({"successes" in r for r in rows}))] + note, fontsize=9)
    ax.legend(fontsize=8)
    return _save(fig, out)


# --- learning curve -----------------------------------------------------------------------------------------

def _success_panel(ax, result: dict) -> None:
    """Success (%) per label: pooled successes/episodes with its binomial bar; each run's rate as a dot."""
    for i, (label, curve) in enumerate(result["curves"].items()):
        for run in curve["runs"]:
            pts = run["evals"]
            ax.plot([p["samples_seen"] for p in pts], [100 * p["successes"] / p["episodes"] for p in pts],
                    ".", color=f"C{i}", alpha=0.45)
        pts = curve["success"]
        if not pts:
            continue
        x, rate = [p["samples_seen"] for p in pts], np.array([100 * p["rate"] for p in pts])
        bar = [rate - [100 * p["lo"] for p in pts], [100 * p["hi"] for p in pts] - rate]
        ax.errorbar(x, rate, yerr=bar, color=f"C{i}", lw=2, marker="o", ms=4, capsize=4,
                    label=f"{label} ({len(curve['runs'])} run{'s' if len(curve['runs']) > 1 else ''})")
        for p, y in zip(pts, rate):
            ax.annotate(f"{p['successes']}/{p['episodes']}", (p["samples_seen"], y), xytext=(5, 4),
                        textcoords="offset points", fontsize=7, color=f"C{i}")
    seeds = sorted({s for c in result["curves"].values() for r in c["runs"] for p in r["evals"]
                    for s in p["eval_seeds"]})
    if not seeds:
        ax.text(0.5, 0.5, f"no evaluations (RUN/{result['evals']})", ha="center", transform=ax.transAxes)
    ax.set(ylabel="success rate (%)", ylim=(-2, 102))
    ax.set_title(f"{result.get('task') or '-'}, evaluation seed(s) {seeds}: successes/episodes pooled over "
                 "runs\n(dots: each run), bar ±1 s.e. (Wilson)", fontsize=9)


def _mse_panel(ax, result: dict) -> None:
    """Held-out MSE per label: mean over runs, min-max band, each run a thin line."""
    for i, (label, curve) in enumerate(result["curves"].items()):
        for run in curve["runs"]:
            rows = run["checkpoints"]
            ax.plot([r["samples_seen"] for r in rows], [r["mse"] for r in rows], color=f"C{i}", lw=0.7,
                    alpha=0.45)
        x = [m["samples_seen"] for m in curve["mean"]]
        lo, hi = ([m["mse"][k] for m in curve["mean"]] for k in ("min", "max"))
        ax.fill_between(x, lo, hi, color=f"C{i}", alpha=0.15, lw=0)
        ax.plot(x, [m["mse"]["mean"] for m in curve["mean"]], color=f"C{i}", lw=2, marker="o", ms=3,
                label=label)
    ax.set_yscale("log")  # MSE falls by orders of magnitude over training
    ax.set(ylabel="held-out action MSE (normalised, teacher-forced)")
    ax.set_title(f"held-out {result['heldout']}, {result['samples']} windows\nmean over runs, min-max band, "
                 "thin lines = runs", fontsize=9)


def plot_learning_curve(result: dict, out, note: str = "") -> Path:
    """Plot an ``incom.curve.learning_curves`` result: success with its binomial bar (left), MSE (right)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12.8, 4.6), sharex=True, constrained_layout=True)
    _success_panel(axes[0], result)
    _mse_panel(axes[1], result)
    for ax in axes:
        # Checkpoints are spaced evenly in steps but the interesting early part is short: log samples.
        ax.set_xscale("log")
        ax.margins(x=0.08)  # the last checkpoint, often the only evaluated one, off the frame
        ax.set(xlabel="training samples seen (step × batch size)")
        ax.grid(alpha=0.3, which="both")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(f"learning curve{note}", fontsize=10)
    return _save(fig, out)


def curves_arg(specs: list[str]) -> dict[str, list[Path]]:
    """Repeated ``--curve LABEL=RUN[,RUN...]`` -> ``{label: [run, ...]}`` (labels unique)."""
    from incom.curve import parse_curve
    curves: dict[str, list[Path]] = {}
    for spec in specs:
        label, runs = parse_curve(spec)
        if label in curves:
            raise ValueError(f"--curve: label {label!r} given twice; list all its runs in one --curve")
        curves[label] = runs
    return curves


# --- CLI ----------------------------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    from incom.curve import EVALS
    sub = p.add_subparsers(dest="plot", required=True)
    s = sub.add_parser("scale-weights", help="w_S, w_M, w_D over one eval episode, base/arm motion shaded")
    s.add_argument("--eval", required=True, help="an `incom eval` result JSON of an InCoM run")
    s.add_argument("--episode", type=int, default=0, help="index into the file's episodes list")
    s.add_argument("--layout", default=None, help="action layout (default: inferred from the action size)")
    s.add_argument("--base-threshold", type=float, default=0.05,
                   help="base moves where |a_base| exceeds this")
    s.add_argument("--arm-threshold", type=float, default=0.05, help="arm moves where |a_arm| exceeds this")
    s.add_argument("--out", default="scale_weights.png")
    a = sub.add_parser("attention", help="3x5 patch-to-patch attention heat maps (shallow/mid/deep)")
    src = a.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="run dir (newest checkpoint), checkpoint dir or policy dir")
    src.add_argument("--preset", help="random-init InCoM preset (tiny, paper) instead of a trained policy")
    a.add_argument("--image", required=True, help="a PNG, or an h5 demo (its first head-camera frame)")
    a.add_argument("--seed", type=int, default=0, help="weight init seed for --preset")
    a.add_argument("--out", default="attention.png")
    c = sub.add_parser("success", help="bar chart of success per (method, task): mean ± std over seeds, or "
                       "tables.py cells pooled over training seeds with a binomial bar")
    c.add_argument("--results", nargs="+", required=True,
                   help="eval result JSONs, tables JSONs, tables.py cell JSONs and/or folders of cells")
    c.add_argument("--table", default=None, help="of the cells, only this table's rows (1, 3 or 4)")
    c.add_argument("--out", default="success.png")
    lc = sub.add_parser("learning-curve", help="success of the evaluated checkpoints (incom eval JSONs) and "
                        "held-out MSE of each checkpoint against training samples; train with a large --keep")
    lc.add_argument("--curve", action="append", required=True, metavar="LABEL=RUN[,RUN...]",
                    help="one curve: runs of one config (training seeds) under one label; repeatable")
    lc.add_argument("--heldout", required=True, help="held-out demo folder (never trained on)")
    lc.add_argument("--samples", type=int, default=128, help="held-out windows per checkpoint")
    lc.add_argument("--evals", default=EVALS, help="glob inside each run of the `incom eval` result JSONs "
                    "that give success (e.g. 'eval/close_seed1.json'); one task, one setting per checkpoint")
    lc.add_argument("--device", default=None, help="default: cuda when available, else cpu")
    lc.add_argument("--out", default="learning_curve.png")
    lc.add_argument("--json", help="figures JSON (default: --out with .json)")
    for q in (s, a, c, lc):
        q.add_argument("--title-note", default="", help="text appended to the title (e.g. ' (synthetic)')")


def main(args: argparse.Namespace) -> int:
    if args.plot == "scale-weights":
        plot_scale_weights(args.eval, args.out, args.episode, args.layout, args.base_threshold,
                           args.arm_threshold, args.title_note)
    elif args.plot == "attention":
        note = args.title_note or (" — untrained, random weights" if args.preset else "")
        plot_attention(load_vision(args.run, args.preset, args.seed), load_image(args.image), args.out, note)
    elif args.plot == "success":
        plot_success(args.results, args.out, args.title_note, args.table)
    else:
        from incom.curve import learning_curves
        result = learning_curves(curves_arg(args.curve), args.heldout, samples=args.samples, evals=args.evals,
                                 device=args.device)
        js = Path(args.json) if args.json else Path(args.out).with_suffix(".json")
        js.parent.mkdir(parents=True, exist_ok=True)
        js.write_text(json.dumps(result, indent=1))
        print(f"wrote {js}")
        plot_learning_curve(result, args.out, args.title_note)
    return 0
