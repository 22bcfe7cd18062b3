"""ManiSkill env (HAB-lite or MS-HAB) -> one observation in our batch schema (numpy, no batch dim)."""

from __future__ import annotations

import numpy as np
import torch

from incom.data.obs import DEFAULT_CAMERAS, convert_obs, flatten_extra

ACTION_DIM = 13  # Fetch pd_joint_delta_pos (incom.layout.FETCH)


def _to_numpy(x):
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


class IncomEnv:
    """Gymnasium-like wrapper shared by the lite tasks and MS-HAB, with the datasets' observation processing.

    With ``render=False`` (state-only, for expert measurements) ``obs`` holds only ``proprio``.
    Point subsampling uses a torch generator re-seeded from the episode seed at every reset (determinism).
    """

    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    blind_steps = True  # step(action, observe=False) skips rendering (evaluate.step_env)

    def __init__(self, env, *, n_points: int = 1024, render: bool = True, max_episode_steps: int = 200,
                 sampling=None):
        self.env = env
        self.n_points, self.sampling = n_points, sampling
        self.render = render
        self.max_episode_steps = max_episode_steps
        self.generator = torch.Generator()
        self._proprio_dim: int | None = None

    @property
    def unwrapped(self):
        return self.env.unwrapped

    @property
    def proprio_dim(self) -> int:
        """S of ``proprio`` (qpos + qvel + non-privileged extra), known before the first reset."""
        if self._proprio_dim is None:
            self._proprio_dim = self._proprio(self.unwrapped.get_obs()).shape[0]
        return self._proprio_dim

    @staticmethod
    def _proprio(raw: dict) -> np.ndarray:
        """Same concatenation as ``convert_obs``'s proprio, without touching the cameras."""
        agent = raw["agent"]
        parts = [_to_numpy(agent["qpos"]).reshape(-1), _to_numpy(agent["qvel"]).reshape(-1)]
        parts += [a for _, a in flatten_extra(raw.get("extra", {}))]
        return np.concatenate(parts).astype(np.float32)

    def convert(self, raw: dict) -> dict[str, np.ndarray]:
        if not self.render:
            return {"proprio": self._proprio(raw)}
        # The articulation root's world pose places the cameras in the base frame (MS-HAB's scenes move it).
        root = self.unwrapped.agent.robot.pose.raw_pose[0].cpu().numpy()
        return convert_obs(raw, n_points=self.n_points, generator=self.generator, cameras=self.cameras,
                           root_pose=root, sampling=self.sampling)

    def reset(self, seed: int | None = None, options: dict | None = None):
        raw, info = self.env.reset(seed=seed, options=options)
        episode_seed = int(np.asarray(self.unwrapped._episode_seed).reshape(-1)[0])
        self.generator.manual_seed(episode_seed)
        obs = self.convert(raw)
        self._proprio_dim = obs["proprio"].shape[0]
        return obs, self._info(info)

    def step(self, action, observe: bool = True):
        """``observe=False``: physics and task state only, no camera rendering or point fusion (the control
        ticks between re-plans, whose observation nobody reads); ``obs`` is then None and ``reward`` 0."""
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"action has shape {a.shape}, expected ({ACTION_DIM},) Fetch pd_joint_delta_pos")
        if not np.isfinite(a).all():
            raise ValueError("action contains NaN or Inf")
        if not observe:
            return self._step_blind(np.clip(a, -1.0, 1.0))
        raw, reward, terminated, truncated, info = self.env.step(np.clip(a, -1.0, 1.0))
        return (self.convert(raw), float(_to_numpy(reward).reshape(-1)[0]),
                bool(_to_numpy(terminated).reshape(-1)[0]), bool(_to_numpy(truncated).reshape(-1)[0]),
                self._info(info))

    def observe(self) -> dict[str, np.ndarray]:
        """The observation of the current state (what the last step would have returned): renders the cameras
        on demand, for callers that step blind and look only when a policy asks
        (``examples/sim_robot_loop.py``)."""
        return self.convert(self.unwrapped.get_obs())

    def _step_blind(self, a: np.ndarray):
        # ManiSkill's BaseEnv.step without get_obs/get_reward: the same control and physics steps, then info.
        u = self.unwrapped
        u._step_action(a)
        u._elapsed_steps += 1
        info = self._info(u.get_info())
        return None, 0.0, bool(info["success"] or info.get("fail", False)), False, info

    @staticmethod
    def _info(info: dict) -> dict:
        """Scalars out of ManiSkill's batch-of-one tensors; ``success`` always present as a bool."""
        out = {k: (_to_numpy(v).reshape(-1)[0].item() if isinstance(v, torch.Tensor) and v.numel() == 1
                   else v)
               for k, v in info.items()}
        out["success"] = bool(out.get("success", False))
        return out

    def close(self):
        self.env.close()
