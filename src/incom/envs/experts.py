"""Scripted experts for the HAB-lite tasks: privileged state in, the policy's 13-D normalised action out.

Each expert drives the base to a pre-manipulation pose with a P-controller on the virtual base joints, then
moves the arm along IK waypoints (SAPIEN's pinocchio model) and emits ``pd_joint_delta_pos`` actions in
[-1, 1] (arm/body: +-1 = +-0.1 rad per step; gripper absolute; base +-1 m/s, +-pi rad/s). The drawer experts
start their reach at once, while the base drives (its IK plans for the base goal): the reach turns the wrist
~2.8 rad at ~0.04 rad a step, and waiting for the base first filled up to 193 of open's 200 steps.
"""

from __future__ import annotations

import numpy as np
import sapien
from transforms3d.quaternions import mat2quat

from incom.envs.scene import ARM_QIDX, BODY_QIDX, REST_ARM, REST_BODY, TABLE_Z, HabLiteEnv

ARM_STEP = 0.1  # rad per step at action 1
OPEN, CLOSE = 1.0, -1.0
# Continuous (unlimited) arm joints, which IK may return wrapped by 2 pi: upperarm, forearm and wrist roll.
CONTINUOUS = (2, 4, 6)
READY_ARM = np.array([0.0, 0.0, 0.0, 1.2, 0.0, 0.4, 0.0])  # elbow bent, gripper forward: an IK seed
IK_SEEDS = [np.array([p, l, r, 1.5, 0.0, w, 0.0]) for p in (0.8, 0.3) for l in (-0.3, 0.4)
            for r in (-1.0, 1.0) for w in (1.0, -0.5)]


def wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def grasp_pose(p, approach, closing) -> sapien.Pose:
    """Gripper pose with x along ``approach`` and y along ``closing`` (Fetch's gripper_link axes)."""
    x = np.asarray(approach, float) / np.linalg.norm(approach)
    y = np.asarray(closing, float) - np.dot(closing, x) * x
    y /= np.linalg.norm(y)
    return sapien.Pose(p, mat2quat(np.stack([x, y, np.cross(x, y)], axis=1)))


class Expert:
    """A staged controller; call :meth:`act` once per control step after ``env.reset``."""

    def __init__(self, env: HabLiteEnv, stop_offset=(0.0, 0.0)):
        """``stop_offset``: (along, lateral) metres added to every base goal the expert sets
        (``incom.envs.perturb.StopSpread``); the reach is planned from where the base then stops."""
        self.env = env
        self.stop_offset = np.asarray(stop_offset, dtype=np.float64)
        robot = env.agent.robot._objs[0]
        self.pin = robot.create_pinocchio_model()
        self.tcp_index = env.agent.tcp._objs[0].index
        self.qlim = robot.get_qlimits()[ARM_QIDX]
        self.mask = np.zeros(15, dtype=np.int32)
        self.mask[ARM_QIDX] = 1
        self.stage, self.t, self.plan = 0, 0, None
        self.gripper = CLOSE if env.subtask in ("place", "close") else OPEN
        self.arm_goal = REST_ARM.copy()
        self.base_goal = None
        self._on_final = False  # base is on the last straight stretch to base_goal
        self.base_cmd = None  # a fixed base command (drawer pull/push) instead of the P-controller

    # ------------------------------------------------------------------ low level
    def qpos(self) -> np.ndarray:
        return self.env.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)

    def ik(self, pose: sapien.Pose, seed_arm: np.ndarray) -> np.ndarray:
        """Arm joints (7) reaching ``pose`` (world == articulation root frame here), near ``seed_arm``."""
        best = None
        for seed in (seed_arm, READY_ARM, *IK_SEEDS):  # several seeds; keep the solution nearest seed_arm
            q0 = self.qpos()
            q0[ARM_QIDX] = seed
            if self.base_goal is not None:  # plan for where the base is going, not where it is
                q0[:3] = self.base_goal
            q, ok, _ = self.pin.compute_inverse_kinematics(self.tcp_index, pose, initial_qpos=q0,
                                                           active_qmask=self.mask, max_iterations=300)
            arm = np.array(q)[ARM_QIDX]
            for j in CONTINUOUS:
                arm[j] = seed_arm[j] + wrap(arm[j] - seed_arm[j])
            if ok and np.all(arm >= self.qlim[:, 0] - 1e-3) and np.all(arm <= self.qlim[:, 1] + 1e-3):
                cost = np.max(np.abs(arm - seed_arm))
                if best is None or cost < best[0]:
                    best = (cost, arm)
                if cost < 0.3:  # a near solution: no need to try more seeds
                    break
        if best is not None:
            return best[1]
        raise RuntimeError(f"IK failed for {self.env.subtask} at {pose}")

    def line(self, start: sapien.Pose, end: sapien.Pose, seed_arm: np.ndarray, step: float = 0.02):
        """Arm waypoints along a straight tcp line (same orientation), each IK seeded from the previous."""
        n = max(1, int(np.ceil(np.linalg.norm(end.p - start.p) / step)))
        out, arm = [], seed_arm
        for k in range(1, n + 1):
            arm = self.ik(sapien.Pose(start.p + (end.p - start.p) * k / n, end.q), arm)
            out.append(arm)
        return out

    def base_action(self) -> tuple[np.ndarray, bool]:
        """P-control towards ``base_goal`` = (x, y, yaw) via a point 0.3 m before it on the final heading,
        so the last stretch is a straight line (the base is non-holonomic) with lateral steering.

        Returns the 2-D base action and whether the base has arrived (1.5 cm along, 5 cm across, 0.04 rad).
        """
        if self.base_goal is None:
            return np.zeros(2), True
        q = self.qpos()
        gx, gy, gyaw = self.base_goal
        fwd_g = np.array([np.cos(gyaw), np.sin(gyaw)])
        pre = np.array([gx, gy]) - 0.3 * fwd_g
        if not self._on_final and np.linalg.norm(pre - q[:2]) < 0.06:
            self._on_final = True
        d = (np.array([gx, gy]) if self._on_final else pre) - q[:2]
        if self._on_final:
            lateral, along = float(d @ [-fwd_g[1], fwd_g[0]]), float(d @ fwd_g)
            # steer out lateral error while still travelling; face the goal yaw for the last few cm
            yaw_des = gyaw + np.clip(3.0 * lateral, -0.4, 0.4) * min(1.0, abs(along) / 0.1)
        else:
            yaw_des = np.arctan2(d[1], d[0])
        yaw_err = wrap(yaw_des - q[2])
        forward = float(d @ [np.cos(q[2]), np.sin(q[2])])  # signed distance along the heading
        v = np.clip(2.0 * forward, -0.8, 0.8) * max(0.0, np.cos(yaw_err)) ** 4
        w = np.clip(4.0 * yaw_err, -2.5, 2.5) / np.pi
        arrived = self._on_final and np.linalg.norm(d) < 0.05 and abs(forward) < 0.015
        return np.array([v, w]), bool(arrived and abs(wrap(gyaw - q[2])) < 0.04)

    def base_near(self, r: float = 0.3) -> bool:
        return self.base_goal is not None and np.linalg.norm(self.base_goal[:2] - self.qpos()[:2]) < r

    def recoverable(self) -> bool:
        """Whether a base perturbation would be corrected in time: the base is P-controlled towards a goal
        over 10 cm away (not pushing with a fixed command, not in the slow last stretch of an arrival)."""
        return self.base_cmd is None and self.base_goal is not None and not self.base_near(0.1)

    def action(self) -> np.ndarray:
        q = self.qpos()
        a = np.zeros(13)
        a[:7] = np.clip((self.arm_goal - q[ARM_QIDX]) / ARM_STEP, -1, 1)
        a[7] = self.gripper
        a[8:11] = np.clip((REST_BODY - q[BODY_QIDX]) / ARM_STEP, -1, 1)  # hold head and torso (torso sags)
        a[11:13] = self.base_action()[0] if self.base_cmd is None else self.base_cmd
        return a

    def arm_reached(self, tol: float = 0.02) -> bool:
        return bool(np.max(np.abs(self.arm_goal - self.qpos()[ARM_QIDX])) < tol)

    def follow(self) -> bool:
        """Advance through ``self.plan`` (one waypoint per step once close); True when finished."""
        if self.plan and self.arm_reached(0.05):
            self.arm_goal = self.plan.pop(0)
        done = not self.plan and self.arm_reached()
        if done:
            self.plan = None
        return done

    # ------------------------------------------------------------------ stages
    def act(self) -> np.ndarray:
        stages = getattr(self, f"_{self.env.subtask}")()
        if self.stage < len(stages) and stages[self.stage]():
            self.stage, self.t = self.stage + 1, 0
        else:
            self.t += 1
        return self.action()

    def base_pose_for(self, target_xy, standoff: float) -> np.ndarray:
        """Face +x (towards the table/counter), ``standoff`` metres behind ``target_xy``, moved by
        ``stop_offset`` (along +x, lateral +y: the goal's own frame, as it faces +x)."""
        along, lateral = self.stop_offset
        return np.array([target_xy[0] - standoff + along, target_xy[1] + lateral, 0.0])

    def _drive(self, target_xy, standoff, wait: bool = True):
        """Set the base goal once; the stage ends when the base is near it, or at once without ``wait`` (the
        base keeps driving to it under the P-controller while the next stages run)."""
        def go():
            if self.base_goal is None:
                self.base_goal = self.base_pose_for(target_xy(), standoff)
            return self.base_near() or not wait
        return go

    def _wait(self, n):
        return lambda: self.t >= n

    def _plan(self, make, wait_base: bool = True):
        """A stage that builds its waypoint plan once the base has arrived (unless ``wait_base`` is False)
        and finishes when the arm has followed it."""
        def run():
            if self.plan is None:
                if wait_base and not self.base_action()[1]:
                    return False
                if wait_base:  # hold the base where it is; IK below then plans from its true pose
                    self.base_goal = self.qpos()[:3].copy()
                    self._on_final = True
                self.plan = make()
            return self.follow()
        return run

    def _set(self, **kw):
        def run():
            for k, v in kw.items():
                setattr(self, k, v)
            return True
        return run

    def _rest(self):
        self.arm_goal = REST_ARM.copy()
        return self.arm_reached(0.01)

    # pick: top-down grasp with the fingers closing across the object's faces
    def _top_pose(self, xy, z):
        yaw = self.env.obj_yaw()
        closing = min(((np.cos(yaw + k * np.pi / 2), np.sin(yaw + k * np.pi / 2)) for k in range(4)),
                      key=lambda c: abs(np.arctan2(c[1], c[0]) - np.pi / 2))
        return grasp_pose([xy[0], xy[1], z], [0, 0, -1], [closing[0], closing[1], 0])

    def _pick(self):
        env = self.env
        obj = lambda: env.obj.pose.p[0].cpu().numpy()
        grasp_z = lambda: obj()[2] + max(0.0, env.obj_half[2] - 0.02)
        above = lambda: self._top_pose(obj()[:2], TABLE_Z + 0.2)
        return [
            self._drive(lambda: obj()[:2], 0.62),
            self._plan(lambda: [self.ik(above(), REST_ARM)], wait_base=False),
            self._plan(lambda: self.line(above(), self._top_pose(obj()[:2], grasp_z()), self.arm_goal)),
            self._set(gripper=CLOSE), self._wait(8),
            self._plan(lambda: self.line(self._top_pose(obj()[:2], grasp_z()), above(), self.arm_goal)),
            self._rest, self._wait(1000),
        ]

    def _place(self):
        env = self.env
        goal = lambda: env.goal_xyz
        hz = env.obj_half[2]
        down = lambda: self._top_pose(goal()[:2], TABLE_Z + 2 * hz + 0.01 - min(hz, 0.02))
        above = lambda: self._top_pose(goal()[:2], TABLE_Z + 0.22)
        return [
            self._drive(lambda: goal()[:2], 0.62),
            self._plan(lambda: [self.ik(above(), REST_ARM)], wait_base=False),
            self._plan(lambda: self.line(above(), down(), self.arm_goal)),
            self._set(gripper=OPEN), self._wait(6),
            self._plan(lambda: self.line(down(), above(), self.arm_goal)),
            self._rest, self._wait(1000),
        ]

    # open / close: the vertical handle bar, gripper pointing +x with fingers closing along y
    def _handle(self, dx=0.0):
        h = self.env.handle_pose().p
        return grasp_pose([h[0] + dx, h[1], h[2]], [1, 0, 0], [0, 1, 0])

    def _open(self):
        return [
            self._drive(lambda: self.env.handle_pose().p[:2], 0.72, wait=False),
            self._plan(lambda: [self.ik(self._handle(-0.12), REST_ARM)], wait_base=False),
            self._plan(lambda: self.line(self._handle(-0.12), self._handle(0.0), self.arm_goal)),
            self._set(gripper=CLOSE), self._wait(6),
            self._pull(-1), self._wait(1000),
        ]

    def _close(self):
        return [
            self._drive(lambda: self.env.handle_pose().p[:2], 0.72, wait=False),
            self._plan(lambda: [self.ik(self._handle(-0.12), REST_ARM)], wait_base=False),
            self._plan(lambda: self.line(self._handle(-0.12), self._handle(-0.02), self.arm_goal)),
            self._pull(+1), self._wait(1000),
        ]

    def _pull(self, direction: int):
        """Move the base along x (arm held) so the drawer travels with it; done at the task's threshold."""
        def run():
            self.base_goal = None
            frac = self.env.drawer_fraction()
            done = frac >= 0.97 if direction < 0 else frac <= 0.003
            self.base_cmd = np.zeros(2) if done else np.array([0.15 * direction, 0.0])
            return done
        return run


def rollout(env, expert_cls=Expert, seed: int = 0, max_steps: int = 200):
    """Run one expert episode on a raw (gymnasium-wrapped) HAB-lite env; returns (success, steps)."""
    env.reset(seed=seed)
    expert = expert_cls(env.unwrapped)
    for t in range(max_steps):
        _, _, term, trunc, info = env.step(expert.act())
        if bool(info["success"]):
            return True, t + 1
        if bool(term) or bool(trunc):
            break
    return False, max_steps
