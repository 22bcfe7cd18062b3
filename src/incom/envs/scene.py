"""The embedded "HAB-lite" Fetch task suite: one small room built from primitive shapes, four MS-HAB subtasks.

World layout (metres): a table centred at the origin (top at ``TABLE_Z``), a counter with one prismatic drawer
at ``CABINET_XY`` whose front faces -x, the Fetch robot spawned 1-2 m from the task's target on the -x side.
Success checks follow MS-HAB's ``SequentialTaskEnv`` (grasp + lifted + ee at rest + static for pick, goal
distance 0.15 m + released + ee at rest + static for place, open/close as a fraction of the drawer's range).
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import Fetch
from mani_skill.agents.robots.fetch.fetch import FETCH_WHEELS_COLLISION_BIT
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building.ground import build_ground
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose

TABLE_Z = 0.62
TABLE_HALF = (0.3, 0.45)
CABINET_XY = (0.05, 1.25)
CABINET_HALF = (0.3, 0.35, 0.45)  # x (depth), y (width), z (height)
DRAWER_RANGE = 0.28
DRAWER_Z = 0.75  # drawer centre height
HANDLE_OFFSET = 0.045  # handle bar ahead of the drawer front
# Start/rest arm posture: arm raised to the robot's left so the head camera (tilted down) sees the workspace.
# Joint order: shoulder_pan, shoulder_lift, upperarm_roll, elbow, forearm_roll, wrist_flex, wrist_roll.
REST_ARM = np.array([1.32, -0.5, -0.2, 1.72, 0.0, 1.2, 0.0])
REST_BODY = np.array([0.0, 0.75, 0.386])  # head_pan, head_tilt, torso
ARM_QIDX = np.array([5, 7, 8, 9, 10, 11, 12])
BODY_QIDX = np.array([4, 6, 3])  # head_pan, head_tilt, torso (action order 8:11)
EE_REST_THRESH = 0.05  # MS-HAB's ee_rest_thresh
GOAL_THRESH = 0.15  # MS-HAB's place goal distance
# place_wide: the goal's range on the table (x: near half, y: across); the base starts around the point
WIDE_GOAL_X, WIDE_GOAL_Y, WIDE_TARGET_XY = (-0.2, 0.05), 0.35, (-0.075, 0.0)


def rest_qpos(gripper: float = 0.04) -> np.ndarray:
    """The 15-D start posture (base at the origin), fingers opened to ``gripper``/2 each."""
    q = np.zeros(15)
    q[ARM_QIDX] = REST_ARM
    q[BODY_QIDX] = REST_BODY
    q[13:] = gripper / 2
    return q


def yaw_quat(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


class HabLiteEnv(BaseEnv):
    """Shared scene; subclasses set ``subtask`` and place the robot/objects in ``_initialize_episode``."""

    SUPPORTED_ROBOTS = ("fetch",)
    agent: Fetch
    subtask = "pick"
    spread_goal = False  # place_wide: goal anywhere on the table's near half, base started from its centre

    def __init__(self, *args, robot_uids="fetch", **kwargs):
        # Objects get a new size and colour every episode, so a rebuild each time (cheap: primitives only).
        kwargs.setdefault("reconfiguration_freq", 1)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sensor_configs(self):
        return []  # only Fetch's own head and hand cameras

    @property
    def _default_human_render_camera_configs(self):
        if self.render_mode is None:  # no extra camera unless someone asked for renders
            return []
        pose = sapien_utils.look_at(eye=[-2.2, -1.6, 2.0], target=[0.0, 0.5, 0.4])
        return CameraConfig("render_camera", pose=pose, width=256, height=256, fov=1.0, near=0.01, far=100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-1.5, 0, 0]))

    # ---------------------------------------------------------------- scene
    def _load_scene(self, options: dict):
        rng = self._batched_episode_rng[0]
        self.ground = build_ground(self.scene)
        self.ground.set_collision_group_bit(group=2, bit_idx=FETCH_WHEELS_COLLISION_BIT, bit=1)
        self.table = self._box("table", [TABLE_HALF[0], TABLE_HALF[1], TABLE_Z / 2],
                               [0.55, 0.42, 0.3], [0, 0, TABLE_Z / 2], static=True)
        self.cabinet = self._build_cabinet()
        self.obj_half, colour = self._sample_object_shape(rng)
        self.obj_is_cyl = bool(rng.random() < 0.5)
        self.obj = (self._cylinder("obj", self.obj_half[0], self.obj_half[2], colour) if self.obj_is_cyl
                    else self._box("obj", self.obj_half, colour, [0.0, 0.0, 2.0]))
        d_half, d_colour = self._sample_object_shape(rng)
        self.distractor = self._box("distractor", d_half, d_colour, [0.5, 0.5, 2.0])
        self.goal_marker = self._goal_marker()

    def _sample_object_shape(self, rng):
        side = rng.uniform(0.018, 0.024)  # half-width: Fetch's gripper opens to 0.1 m
        height = rng.uniform(0.025, 0.04)
        return np.array([side, side, height]), np.append(rng.uniform(0.1, 0.95, 3), 1.0)

    def _box(self, name, half, colour, p, static=False):
        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=half)
        b.add_box_visual(half_size=half,
                         material=sapien.render.RenderMaterial(base_color=list(colour)[:3] + [1]))
        b.initial_pose = sapien.Pose(p=p)
        return b.build_static(name=name) if static else b.build(name=name)

    def _cylinder(self, name, radius, half_len, colour):
        b = self.scene.create_actor_builder()
        # SAPIEN cylinders run along x; rotate so the axis is vertical.
        up = sapien.Pose(q=[np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
        b.add_cylinder_collision(pose=up, radius=radius, half_length=half_len)
        b.add_cylinder_visual(pose=up, radius=radius, half_length=half_len,
                              material=sapien.render.RenderMaterial(base_color=list(colour)))
        b.initial_pose = sapien.Pose(p=[0, 0, 2.0])
        return b.build(name=name)

    def _goal_marker(self):
        """Place's goal, shown to the policy as a visible red disc (no collision), as in MS-HAB's renders."""
        b = self.scene.create_actor_builder()
        up = sapien.Pose(q=[np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
        b.add_cylinder_visual(pose=up, radius=0.05, half_length=0.002,
                              material=sapien.render.RenderMaterial(base_color=[0.9, 0.05, 0.05, 1]))
        b.initial_pose = sapien.Pose(p=[0, 0, -1.0])
        return b.build_kinematic(name="goal_marker")

    def _build_cabinet(self):
        hx, hy, hz = CABINET_HALF
        wood = sapien.render.RenderMaterial(base_color=[0.35, 0.25, 0.18, 1])
        front = sapien.render.RenderMaterial(base_color=[0.8, 0.78, 0.7, 1])
        metal = sapien.render.RenderMaterial(base_color=[0.15, 0.15, 0.15, 1])
        ab = self.scene.create_articulation_builder()
        root = ab.create_link_builder()
        root.set_name("counter")
        t = 0.02  # wall thickness
        slot_lo, slot_hi = DRAWER_Z - 0.09, DRAWER_Z + 0.09
        walls = [  # (centre, half size) in the counter frame (origin on the floor below its centre)
            ([0, 0, 2 * hz - t], [hx, hy, t]),  # top
            ([0, 0, slot_lo / 2], [hx, hy, slot_lo / 2]),  # solid base below the drawer slot
            ([0, hy - t, hz], [hx, t, hz]), ([0, -hy + t, hz], [hx, t, hz]),  # sides
            ([hx - t, 0, hz], [t, hy, hz]),  # back
            ([-hx + t, 0, (slot_hi + 2 * hz) / 2], [t, hy, (2 * hz - slot_hi) / 2]),  # front panel above slot
        ]
        for c, h in walls:
            root.add_box_collision(sapien.Pose(c), h)
            root.add_box_visual(sapien.Pose(c), h, material=wood)
        drawer = ab.create_link_builder(root)
        drawer.set_name("drawer")
        # Joint frame rotated 180 deg about z so positive travel moves the drawer out along world -x.
        drawer.set_joint_properties("prismatic", limits=[[0.0, DRAWER_RANGE]],
                                    pose_in_parent=sapien.Pose([0, 0, DRAWER_Z], [0, 0, 0, 1]),
                                    pose_in_child=sapien.Pose(), friction=0.0, damping=5.0)
        dx, dy, dz = hx - 2 * t, hy - 2 * t - 0.005, 0.08
        parts = [([0, 0, -dz + 0.01], [dx, dy, 0.01]), ([0, dy - 0.01, 0], [dx, 0.01, dz]),
                 ([0, -dy + 0.01, 0], [dx, 0.01, dz]), ([-dx + 0.01, 0, 0], [0.01, dy, dz])]
        for c, h in parts:
            drawer.add_box_collision(sapien.Pose(c), h)
            drawer.add_box_visual(sapien.Pose(c), h, material=wood)
        face = ([dx + 0.01, 0, 0.0], [0.012, hy - t, 0.088])  # the visible front (local +x = world -x)
        drawer.add_box_collision(sapien.Pose(face[0]), face[1])
        drawer.add_box_visual(sapien.Pose(face[0]), face[1], material=front)
        # A vertical bar handle, so the gripper grasps it in its default (fingers horizontal) orientation.
        bar = ([dx + 0.022 + HANDLE_OFFSET, 0, 0], [0.008, 0.008, 0.05])
        drawer.add_box_collision(sapien.Pose(bar[0]), bar[1])
        drawer.add_box_visual(sapien.Pose(bar[0]), bar[1], material=metal)
        for y in (-0.042, 0.042):  # posts connecting the bar to the front
            post = ([dx + 0.022 + HANDLE_OFFSET / 2, 0, y], [HANDLE_OFFSET / 2, 0.006, 0.006])
            drawer.add_box_collision(sapien.Pose(post[0]), post[1])
            drawer.add_box_visual(sapien.Pose(post[0]), post[1], material=metal)
        self.handle_local = np.array([dx + 0.022 + HANDLE_OFFSET, 0.0, 0.0])
        ab.initial_pose = sapien.Pose([CABINET_XY[0] + hx, CABINET_XY[1], 0])
        cab = ab.build(name="cabinet", fix_root_link=True)
        self.drawer_link = cab.links_map["drawer"]
        return cab

    # ---------------------------------------------------------------- episode
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        rng = self._batched_episode_rng[0]
        with torch.device(self.device):
            self._place_objects(rng)
            drawer_q = DRAWER_RANGE if self.subtask == "close" else 0.0
            self.cabinet.set_qpos(torch.tensor([[drawer_q]], dtype=torch.float32))
            self.cabinet.set_qvel(torch.zeros(1, 1))
            target = self.target_xy()
            r, ang = rng.uniform(1.0, 2.0), np.pi + rng.uniform(-np.pi / 4, np.pi / 4)
            base_xy = target + r * np.array([np.cos(ang), np.sin(ang)])
            # Heading within +-90 deg of facing the target: base and arm motion needed, but no U-turns.
            yaw = np.arctan2(*(target - base_xy)[::-1]) + rng.uniform(-np.pi / 2, np.pi / 2)
            q = rest_qpos()
            q[:3] = [base_xy[0], base_xy[1], yaw]
            self.agent.robot.set_pose(sapien.Pose())
            self.agent.robot.set_qpos(torch.tensor(q[None], dtype=torch.float32))
            self.agent.robot.set_qvel(torch.zeros(1, 15))

    def _place_objects(self, rng):
        hz = self.obj_half[2]
        obj_xy = np.array([rng.uniform(-0.12, 0.02), rng.uniform(-0.2, 0.2)])
        yaw = rng.uniform(-np.pi / 4, np.pi / 4)
        self.obj.set_pose(Pose.create_from_pq([*obj_xy, TABLE_Z + hz + 1e-3], yaw_quat(yaw)))
        # Distractor and goal on the other half of the table so the expert's path stays clear.
        side = -np.sign(obj_xy[1]) if abs(obj_xy[1]) > 1e-3 else 1.0
        self.distractor.set_pose(Pose.create_from_pq(
            [rng.uniform(0.1, 0.2), side * rng.uniform(0.25, 0.35), TABLE_Z + 0.045],
            yaw_quat(rng.uniform(-1, 1))))
        goal_xy = np.array([rng.uniform(-0.15, 0.0), obj_xy[1] + side * rng.uniform(0.12, 0.22)])
        if self.spread_goal:
            goal_xy = np.array([rng.uniform(*WIDE_GOAL_X), rng.uniform(-WIDE_GOAL_Y, WIDE_GOAL_Y)])
            self.distractor.set_pose(Pose.create_from_pq(  # the far half, on the goal's other side
                [rng.uniform(0.12, 0.22), -np.sign(goal_xy[1]) * rng.uniform(0.2, 0.35), TABLE_Z + 0.045],
                yaw_quat(rng.uniform(-1, 1))))
        self.goal_xyz = np.array([*goal_xy, TABLE_Z + 0.0025])
        shown = self.subtask == "place"
        self.goal_marker.set_pose(Pose.create_from_pq(self.goal_xyz if shown else [0, 0, -1.0], [1, 0, 0, 0]))
        self.obj_start_z = TABLE_Z + hz

    def reset(self, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        # BaseEnv.__init__ resets once before the action space exists; nothing to settle then.
        if self.subtask == "place" and hasattr(self, "_orig_single_action_space"):
            obs, settled = self._settle_in_hand()
            info = {**settled, "reconfigure": info["reconfigure"]}  # RecordEpisode reads reset's keys
        return obs, info

    def _settle_in_hand(self):
        """Place starts with the object squeezed in the closed gripper at rest; let the grasp settle for a few
        steps (not counted as episode steps), as MS-HAB's place episodes start from a finished pick."""
        tcp = self.agent.tcp.pose.sp
        # object z along -gripper x (so a top-down gripper holds it upright), object y along the closing axis
        self.obj.set_pose(Pose.create(tcp * sapien.Pose(q=[np.cos(np.pi / 4), 0, -np.sin(np.pi / 4), 0])))
        q = self.agent.robot.get_qpos().clone()
        q[0, 13:] = float(self.obj_half[1]) - 0.002
        self.agent.robot.set_qpos(q)
        self.agent.controller.reset()
        hold = np.zeros(13)
        hold[7] = -1.0
        for _ in range(5):
            obs, _, _, _, info = super().step(hold)
        self._elapsed_steps[:] = 0
        return obs, info

    def target_xy(self) -> np.ndarray:
        """Where the task happens: the object (pick/place) or the drawer handle (open/close), world xy."""
        if self.spread_goal:
            return np.array(WIDE_TARGET_XY)
        if self.subtask in ("open", "close"):
            return self.handle_pose().p[:2]
        return self.obj.pose.p[0, :2].cpu().numpy()

    # ---------------------------------------------------------------- privileged state (experts, extra)
    def base_pose(self) -> sapien.Pose:
        q = self.agent.robot.get_qpos()[0].cpu().numpy()
        return sapien.Pose([q[0], q[1], 0.0], yaw_quat(q[2]))

    def handle_pose(self) -> sapien.Pose:
        return self.drawer_link.pose.sp * sapien.Pose(self.handle_local)

    def obj_yaw(self) -> float:
        q = self.obj.pose.q[0].cpu().numpy()
        return float(2 * np.arctan2(q[3], q[0]))

    def drawer_fraction(self) -> float:
        return float(self.cabinet.get_qpos()[0, 0]) / DRAWER_RANGE

    def tcp_wrt_base(self) -> sapien.Pose:
        return self.base_pose().inv() * self.agent.tcp.pose.sp

    def _get_obs_extra(self, info: dict):
        base_inv = self.base_pose().inv()
        tcp = base_inv * self.agent.tcp.pose.sp
        obj = base_inv * (self.handle_pose() if self.subtask in ("open", "close") else self.obj.pose.sp)
        goal = base_inv * sapien.Pose(self.goal_xyz)
        t = lambda a: torch.tensor(np.asarray(a, dtype=np.float32)[None], device=self.device)
        # MS-HAB's key names; obj/goal/is_grasped are privileged and dropped by incom.data.obs.convert_obs.
        return {"tcp_pose_wrt_base": t(np.r_[tcp.p, tcp.q]), "obj_pose_wrt_base": t(np.r_[obj.p, obj.q]),
                    "goal_pos_wrt_base": t(goal.p), "is_grasped": info["is_grasped"].reshape(1, 1).float()}

    def evaluate(self):
        """Success plus the terms it is made of, per step (``incom.evaluate`` reads them to say why an episode
        failed): ``tcp_obj_dist`` is tcp to the object centre (pick/place) or the handle (open/close), metres,
        and place's ``obj_goal_dist`` the object's centre to its goal resting place (``at_goal``: within it);
        ``is_grasped`` is always the table object's (the observation's privileged flag)."""
        grasped = self.agent.is_grasping(self.obj, max_angle=30)
        qvel = self.agent.robot.get_qvel()
        static = bool((qvel[0, 3:-2].abs() <= 0.2).all() and (qvel[0, :3].abs() <= 0.05).all())
        rest_tcp = self.rest_tcp_wrt_base()
        ee_rest = float(np.linalg.norm(self.tcp_wrt_base().p - rest_tcp)) <= EE_REST_THRESH
        obj_p = self.obj.pose.p[0].cpu().numpy()
        frac = self.drawer_fraction()
        target = self.handle_pose().p if self.subtask in ("open", "close") else obj_p
        terms = {"tcp_obj_dist": float(np.linalg.norm(self.agent.tcp.pose.p[0].cpu().numpy() - target))}
        if self.subtask == "pick":
            lifted = bool(obj_p[2] >= self.obj_start_z + 0.05)
            ok = bool(grasped[0]) and lifted and ee_rest and static
            terms["lifted"] = lifted
        elif self.subtask == "place":
            goal_dist = float(np.linalg.norm(obj_p - (self.goal_xyz + [0, 0, self.obj_half[2]])))
            at_goal = goal_dist <= GOAL_THRESH
            ok = bool(at_goal and not grasped[0] and ee_rest and static)  # MS-HAB also wants the arm back
            terms |= {"at_goal": at_goal, "obj_goal_dist": goal_dist}
        elif self.subtask == "open":
            ok = frac >= 0.9
            terms["articulation_open"] = ok  # MS-HAB's name for this term
        else:
            ok = frac <= 0.01
            terms["articulation_closed"] = ok
        return {"success": torch.tensor([ok]), "is_grasped": grasped, "drawer_fraction": torch.tensor([frac]),
                "ee_rest": torch.tensor([ee_rest]), "is_robot_static": torch.tensor([static]),
                **{k: torch.tensor([v]) for k, v in terms.items()}}

    def rest_tcp_wrt_base(self) -> np.ndarray:
        """The tcp position (base frame) at the rest posture, from forward kinematics (cached per process)."""
        if getattr(HabLiteEnv, "_rest_tcp", None) is None:
            pin = self.agent.robot._objs[0].create_pinocchio_model()
            q = rest_qpos()
            pin.compute_forward_kinematics(q)
            HabLiteEnv._rest_tcp = np.array(pin.get_link_pose(self.agent.tcp._objs[0].index).p)
        return HabLiteEnv._rest_tcp

    def compute_dense_reward(self, obs, action, info):
        return info["success"].float()

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info)


@register_env("HabLitePick-v0", max_episode_steps=200)
class HabLitePickEnv(HabLiteEnv):
    """Pick the object from the table, lift it and return the arm to rest (MS-HAB PickSubtaskTrain)."""

    subtask = "pick"


@register_env("HabLitePlace-v0", max_episode_steps=200)
class HabLitePlaceEnv(HabLiteEnv):
    """Start holding the object at rest; release it within 0.15 m of the red goal disc
    (MS-HAB PlaceSubtaskTrain)."""

    subtask = "place"


@register_env("HabLitePlaceWide-v0", max_episode_steps=200)
class HabLitePlaceWideEnv(HabLitePlaceEnv):
    """Place with the goal disc drawn anywhere on the table's near half (x in ``WIDE_GOAL_X``, y within
    ``WIDE_GOAL_Y``) and the base started around a fixed point instead of the object: neither the base's
    start nor the object in hand tells where the goal is, so only a policy that sees the disc places it in
    every scene (a blind release at the goals' mean lands within 0.15 m of it in about half). Not an MS-HAB
    subtask."""

    spread_goal = True


@register_env("HabLiteOpen-v0", max_episode_steps=200)
class HabLiteOpenEnv(HabLiteEnv):
    """Pull the drawer open to >= 90 % of its range (MS-HAB OpenSubtaskTrain)."""

    subtask = "open"


@register_env("HabLiteClose-v0", max_episode_steps=200)
class HabLiteCloseEnv(HabLiteEnv):
    """Push the fully open drawer closed to <= 1 % of its range (MS-HAB CloseSubtaskTrain)."""

    subtask = "close"

