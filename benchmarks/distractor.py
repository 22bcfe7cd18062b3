"""Does the distractor steer place_wide's release? A diagnostic only, never a shipped option.

place_wide draws its distractor box on the table's far half, on the goal's other side (y of the opposite
sign), so a policy drawn to the box would release away from the disc. This evaluates a checkpoint on the same
scenes (the same draws, the same env seeds) with the box moved after the draw: ``hide`` (20 m away on the
floor: beyond the cloud's depth cut, under a pixel) or ``mirror`` (its y flipped: on the disc's side).
Arguments after the mode go to ``incom eval``; ``--workers`` above 1 is refused (spawned workers would not
see the change) and so is a task other than place_wide (it has nothing to move).

  python benchmarks/distractor.py hide --run RUN --task place_wide --episodes 20 --seeds 1 --execute 4 \
      --workers 1 --threads 1 --out RUN/eval/place_wide_seed1_hide.json
"""

from __future__ import annotations

import argparse
import sys

from mani_skill.utils.structs import Pose

from incom.cli import main as cli_main
from incom.envs import scene

MODES = ("hide", "mirror")


def patch(mode: str) -> None:
    """Move place_wide's distractor once ``_place_objects`` has drawn the scene (the rng stream unchanged)."""
    place = scene.HabLiteEnv._place_objects

    def _place_objects(self, rng):
        place(self, rng)
        if not self.spread_goal:
            return
        p, q = self.distractor.pose.p[0].tolist(), self.distractor.pose.q[0].tolist()
        p = [p[0] + 20.0, p[1], p[2]] if mode == "hide" else [p[0], -p[1], p[2]]
        self.distractor.set_pose(Pose.create_from_pq(p, q))

    scene.HabLiteEnv._place_objects = _place_objects


def check_eval_args(argv: list[str]) -> None:
    """Refuse what would evaluate the unchanged scenes: spawned workers, or a task without the spread goal."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--task")
    p.add_argument("--workers", type=int, default=1)
    a, _ = p.parse_known_args(argv)
    if a.workers > 1:
        raise SystemExit(f"distractor.py: --workers {a.workers}: the box is moved in this process only; "
                         "use --workers 1")
    if a.task not in ("place_wide", "HabLitePlaceWide-v0"):
        raise SystemExit(f"distractor.py: --task {a.task}: only place_wide has the distractor this moves")


def main() -> int:
    argv = sys.argv[1:]
    if not argv or argv[0] not in MODES:
        raise SystemExit(f"first argument: one of {MODES}, then `incom eval`'s arguments")
    check_eval_args(argv[1:])
    patch(argv[0])
    return cli_main(["eval", *argv[1:]])


if __name__ == "__main__":
    raise SystemExit(main())
