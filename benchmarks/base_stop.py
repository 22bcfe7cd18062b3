"""Where did the base stop? Replays an ``incom eval`` JSON's executed actions on the state-only env (the CPU
physics is deterministic for the same env seed and actions) and reads, at the step the gripper came closest to
the object, the object's position in the base frame (privileged, read only here). Beside it, the same for
demos (``--demos``, at their first grasp): the scripted expert plans its reach from where its base stopped,
so the demos show the range of base-frame object positions the policy's arm was taught to reach. The closest
step counts only until the first grasp (carried, the object stays at the gripper wherever the arm goes).

A failure whose object sits far from the demos' range is a base that stopped off its mark; one inside it is
the arm's (or the grasp's) fault.

An evaluation of a keypoint policy (``keypoint_target``: its episodes record ``keypoints``, one per re-plan)
also gets the keypoint's error in the closed loop, against the object replayed at each re-plan, by the
object's distance from the base before the grasp and while held: does it find the cube where the policy
drives, or only on the demos' frames (``oracle.py score``)?

  python benchmarks/base_stop.py --eval RUN/eval/pick_seed1.json [RUN2/eval/pick_seed1.json ...] --demos DEMOS
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

KEY = "obj_pose_wrt_base"
FAR_OFF = 0.2  # m: a keypoint this far off has left the object (the distractor or the gripper, pick.md 10)
NEAR = 0.1  # m: a far-off keypoint this near the distractor or the gripper is counted as on it


def grasp_place(path: Path) -> np.ndarray:
    """The object's base-frame xyz at the demo's first grasped frame."""
    with h5py.File(path, "r") as f:
        extra = f["traj_0/obs/extra"]
        obj, grasped = extra[KEY][:, :3], extra["is_grasped"][:].reshape(-1).astype(bool)
    if not grasped.any():
        raise ValueError(f"{path}: the demo never grasps")
    return obj[int(np.argmax(grasped))]


def replay(env, record: dict) -> tuple[float, np.ndarray]:
    """(closest gripper-object distance before the first grasp, the object's base-frame xyz there) of one
    evaluated episode, replayed on a state-only raw env (``incom.envs.make_raw(task, render=False)``)."""
    env.reset(seed=record["env_seed"])
    best, where = float("inf"), None
    for action in record["actions"]:
        obs, _, _, _, info = env.step(np.asarray(action, dtype=np.float32))
        dist = float(np.asarray(info["tcp_obj_dist"]).reshape(-1)[0])
        if dist < best:
            best, where = dist, np.asarray(obs["extra"][KEY]).reshape(-1)[:3].copy()
        if bool(np.asarray(info["is_grasped"]).reshape(-1)[0]):
            break
    if where is None:
        raise ValueError(f"env seed {record['env_seed']}: the episode recorded no actions")
    return best, where


def keypoint_trace(env, record: dict) -> np.ndarray:
    """(R, 5) per re-plan of a replayed episode: the recorded keypoint's xyz error (m), the object's distance
    from the base (m), whether it was grasped then, and the keypoint's distance (m) from the distractor (xy;
    NaN in a scene without one) and from the gripper (the tcp)."""
    obs, _ = env.reset(seed=record["env_seed"])
    seen = [_scene(env, obs, False)]
    for action in record["actions"]:
        obs, _, _, _, info = env.step(np.asarray(action, dtype=np.float32))
        seen.append(_scene(env, obs, bool(np.asarray(info["is_grasped"]).reshape(-1)[0])))
    steps, kps = record["replan_steps"], np.asarray(record["keypoints"], np.float64)
    if len(steps) != len(kps):
        raise ValueError(f"env seed {record['env_seed']}: {len(kps)} keypoints for {len(steps)} re-plans")
    true, grasped, other, tcp = (np.stack([seen[t][i] for t in steps]) for i in range(4))
    return np.stack([np.linalg.norm(kps - true, axis=1), np.linalg.norm(true, axis=1), grasped,
                     np.linalg.norm(kps[:, :2] - other, axis=1), np.linalg.norm(kps - tcp, axis=1)], 1)


def _scene(env, obs, grasped: bool) -> tuple:
    """(object xyz, grasped, distractor xy, tcp xyz), base frame, of one replayed step."""
    extra = obs["extra"]
    obj, tcp = (np.asarray(extra[k]).reshape(-1)[:3].copy() for k in (KEY, "tcp_pose_wrt_base"))
    distractor = getattr(env.unwrapped, "distractor", None)
    if distractor is None:
        return obj, grasped, np.full(2, np.nan), tcp
    x, y, yaw = np.asarray(obs["agent"]["qpos"], np.float64).reshape(-1)[:3]  # Fetch: the base pose first
    dx, dy = np.asarray(distractor.pose.p, np.float64).reshape(-1)[:2] - (x, y)
    c, s = np.cos(yaw), np.sin(yaw)
    return obj, grasped, np.array([c * dx + s * dy, -s * dx + c * dy]), tcp


def print_keypoint_table(traces: list[tuple[str | None, np.ndarray]]) -> None:
    """The closed-loop keypoint error (median cm; re-plans) by the object's distance before the grasp and
    while held, for the successful and the failed episodes; where the far-off keypoints lie."""
    bands = (("0-1 m", 0.0, 1.0), ("1-1.6 m", 1.0, 1.6), ("> 1.6 m", 1.6, 99.0))
    print("\n| episodes | " + " | ".join(f"keypoint error before the grasp, {b}: median cm (re-plans)"
                                         for b, _, _ in bands) + f" | while held | before the grasp, > "
                                                                 f"{100 * FAR_OFF:.0f} cm off |")
    print("|---|" + "---|" * (len(bands) + 2))
    notes = []
    for ok, name in ((True, "successes"), (False, "failures")):
        rows = [t for f, t in traces if (f is None) == ok]
        if not rows:
            continue
        t = np.concatenate(rows)
        cells = [t[(t[:, 2] == 0) & (t[:, 1] >= lo) & (t[:, 1] < hi), 0] for _, lo, hi in bands]
        cells.append(t[t[:, 2] == 1, 0])
        before = t[t[:, 2] == 0]
        far = before[before[:, 0] > FAR_OFF]
        share = f"{len(far) / len(before):.1%}" if len(before) else "–"
        print(f"| {name} ({len(rows)}) | " + " | ".join(
            f"{100 * np.median(c):.1f} ({len(c)})" if len(c) else "–" for c in cells) + f" | {share} |")
        if len(far):
            on, held = np.mean(far[:, 3] < NEAR), np.mean(far[:, 4] < NEAR)
            notes.append(f"{name}: of the {len(far)} far-off re-plans, {on:.0%} lie within "
                         f"{100 * NEAR:.0f} cm of the distractor, {held:.0%} of the gripper")
    print("\n" + "\n".join(notes) if notes else "")


def episodes(eval_json: Path) -> tuple[str, list[dict]]:
    result = json.loads(eval_json.read_text())
    eps = [e for e in result.get("episodes", []) if e.get("actions")]
    if not eps:
        raise ValueError(f"{eval_json}: no episode with recorded actions")
    return result["task"], eps


def print_table(rows: list[tuple], demo: np.ndarray | None) -> None:
    print("| env seed | failure | closest cm before a grasp (replayed) / in the episode (recorded) "
          "| object in the base frame there: x, y cm |")
    print("|---|---|---|---|")
    for seed, failure, rec, best, xyz in rows:
        print(f"| {seed} | {failure or 'success'} | {100 * best:.1f} / {100 * rec:.1f} | "
              f"{100 * xyz[0]:.1f}, {100 * xyz[1]:.1f} |")
    if demo is None:
        return
    centre, spread = 100 * demo.mean(0), 100 * demo.std(0)
    print(f"\ndemos ({len(demo)}): object at the first grasp x {centre[0]:.1f} ± {spread[0]:.1f}, "
          f"y {centre[1]:.1f} ± {spread[1]:.1f} cm (mean ± std)")
    for ok, name in ((True, "successes"), (False, "failures")):
        off = [np.linalg.norm(100 * xyz[:2] - centre[:2]) for _, f, _, _, xyz in rows if (f is None) == ok]
        if off:
            print(f"{name} ({len(off)}): the object {np.median(off):.1f} cm (median; max {max(off):.1f}) "
                  "from the demos' mean place in the base frame")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--eval", required=True, type=Path, nargs="+",
                   help="incom eval JSONs of one task (their episodes' actions), summarised together")
    p.add_argument("--demos", type=Path, help="a demo folder: the expert's base-frame object places beside")
    args = p.parse_args(argv)
    from incom.envs import make_raw

    parts = [episodes(path) for path in args.eval]
    task, eps = parts[0][0], [e for _, some in parts for e in some]
    if any(t != task for t, _ in parts):
        raise SystemExit(f"--eval: the JSONs are of different tasks ({sorted({t for t, _ in parts})})")
    demo = None
    if args.demos is not None:
        files = sorted(args.demos.glob("*.h5"))
        if not files:
            raise SystemExit(f"{args.demos}: no .h5 demos")
        demo = np.stack([grasp_place(f) for f in files])
    env = make_raw(task, render=False)
    rows = []
    for e in tqdm(eps, desc="replay", unit="episode"):
        best, xyz = replay(env, e)
        rows.append((e["env_seed"], e.get("failure"), e["outcome"]["closest_tcp_obj_dist"], best, xyz))
    traces = [(e.get("failure"), keypoint_trace(env, e)) for e in eps if e.get("keypoints")]
    env.close()
    print_table(rows, demo)
    if traces:
        print_keypoint_table(traces)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
