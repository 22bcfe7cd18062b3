"""Synthetic `incom eval` results for the plot tests and the docs/plots examples.

Regenerate the examples: ``.venv/bin/python tests/viz/viz_synthetic.py docs/plots [IMAGE_PNG_OR_H5]``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def synthetic_episode(T: int = 120, approach: int = 50, seed: int = 0) -> dict:
    """A Fetch episode: base drives for ``approach`` steps, then the arm reaches; weights move from D to S."""
    rng = np.random.default_rng(seed)
    a = np.zeros((T, 13))
    a[:, 7] = 1.0  # gripper held open (an absolute target: must not count as arm motion)
    a[:approach, 11] = 0.5
    a[approach:, :7] = 0.3 * rng.standard_normal((T - approach, 7))
    t = 1 / (1 + np.exp(-(np.arange(T) - approach) / 8))  # base -> arm phase, smooth
    logits = np.stack([2 * t, 0.5 * np.ones(T), 2 * (1 - t)], 1) + 0.1 * rng.standard_normal((T, 3))
    w = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    return {"seed": 0, "episode": seed, "env_seed": seed, "success": True, "steps": T, "replan_steps": [0],
            "actions": np.round(a, 4).tolist(), "scale_weights": np.round(w, 4).tolist()}


def synthetic_eval(task: str = "pick", policy: str = "incom", rates=(0.6, 0.7, 0.65), episodes: int = 1,
                   with_weights: bool = True, run: str | None = None) -> dict:
    eps = [synthetic_episode(seed=i) for i in range(episodes)]
    if not with_weights:
        for e in eps:
            del e["scale_weights"]
    r = np.asarray(rates)
    return {"task": task, "policy": policy, "episodes_per_seed": episodes,
            "seeds": {str(i): float(v) for i, v in enumerate(r)}, "mean": float(r.mean()),
            "std": float(r.std()), "episodes": eps, "run": run or f"runs/{policy}_{task}"}


def write_examples(out_dir: Path) -> None:
    """The three example PNGs of the README (synthetic eval JSONs, a random-init tiny model)."""
    import tempfile

    from incom import viz
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        ev = Path(tmp) / "pick.json"
        ev.write_text(json.dumps(synthetic_eval()))
        viz.plot_scale_weights(ev, out_dir / "scale_weights.png", note=" (synthetic example)")
        files = []
        for task, rates in (("pick", {"incom": (0.6, 0.7, 0.65), "dp": (0.4, 0.45, 0.38)}),
                            ("place", {"incom": (0.8, 0.82, 0.78), "dp": (0.7, 0.6, 0.66)})):
            for policy, r in rates.items():
                files.append(Path(tmp) / f"{policy}_{task}.json")
                files[-1].write_text(json.dumps(synthetic_eval(task, policy, r, with_weights=False)))
        viz.plot_success(files, out_dir / "success.png", note=" (synthetic example)")
    image = viz.load_image(sys.argv[2]) if len(sys.argv) > 2 else demo_image()
    viz.plot_attention(viz.load_vision(None, "tiny"), image, out_dir / "attention.png",
                       note=" — untrained tiny model, random weights (example)")


def demo_image(size: int = 128) -> np.ndarray:
    """A synthetic scene: floor, wall, a red box and a blue ball."""
    yy, xx = np.mgrid[:size, :size] / size
    img = np.zeros((size, size, 3))
    img[:] = np.where((yy > 0.55)[..., None], [0.55, 0.45, 0.35], [0.8, 0.8, 0.85])
    img[(abs(xx - 0.3) < 0.1) & (abs(yy - 0.6) < 0.1)] = [0.85, 0.1, 0.1]
    img[(xx - 0.7) ** 2 + (yy - 0.7) ** 2 < 0.01] = [0.1, 0.2, 0.85]
    return (img * 255).astype(np.uint8)


if __name__ == "__main__":
    write_examples(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/plots"))
