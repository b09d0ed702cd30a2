"""The ALOHA sim tasks as gymnasium environments, so that other policies run on the same benchmark.

    import gymnasium, geomola.sim.gym_env
    env = gymnasium.make("geomola/AlohaTransferCube-v0")     # or geomola/AlohaInsertion-v0
    obs, info = env.reset(seed=100000)

Importing this module registers the ids (gymnasium 1.x has no plugin entry points; the
"geomola.sim.gym_env:geomola/AlohaTransferCube-v0" form imports it for you). One step is one
50 Hz control step of `AlohaSimEnv`. The action is the (2, 8) end-effector target of both arms,
left first: xyz (m), quaternion x, y, z, w, gripper 0 closed ... 1 open. The observation is what
a converted dataset frame holds for the rendered camera: `rgb`, `pointmap` (world xyz, NaN
where nothing was hit), `intrinsics`, `extrinsics` (OpenCV, camera-to-world) per camera name,
plus `ee_state` (2, 8, gripper as the command in effect) and `joints` (14). The reward is
gym-aloha's stage 0-4; reaching 4 (success) terminates, 600 steps truncate.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from geomola.geometry import RayCache
from geomola.sim.aloha_env import AlohaSimEnv, task_spec
from geomola.sim.rollout import DEFAULT_MAX_STEPS, observe
from geomola.sim.stages import SUCCESS_REWARD

ENV_IDS = {"geomola/AlohaTransferCube-v0": "transfer-cube", "geomola/AlohaInsertion-v0": "insertion"}
# Reach of the two ViperX arms over the table (metres, world frame); quaternions in [-1, 1].
ACTION_LOW = np.array([-0.8, -0.2, -0.05, -1.0, -1.0, -1.0, -1.0, 0.0], np.float32)
ACTION_HIGH = np.array([0.8, 1.2, 0.8, 1.0, 1.0, 1.0, 1.0, 1.0], np.float32)


class PointmapBox(spaces.Box):
    """A Box of world points where NaN marks a pixel without depth (the dataset contract's pointmaps)."""

    def contains(self, x: Any) -> bool:
        arr = np.asarray(x)
        return arr.shape == self.shape and arr.dtype == self.dtype and super().contains(np.nan_to_num(arr, nan=0.0))


class AlohaGymEnv(gymnasium.Env):
    """A gymnasium view of `AlohaSimEnv` (see the module doc)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task: str = "transfer-cube",
        camera: str = "top",
        height: int = 240,
        width: int = 320,
        render_mode: str | None = None,
        instruction: str | None = None,
    ):
        self.spec_task = task_spec(task)
        self.render_mode = render_mode
        self.instruction = instruction or self.spec_task.instruction
        self.sim = AlohaSimEnv(task=task, camera=camera, height=height, width=width)
        self.camera = camera
        self._rays = RayCache()
        img = (height, width, 3)

        def per_cam(space: spaces.Space) -> spaces.Dict:
            return spaces.Dict({camera: space})

        inf = np.float32(np.inf)
        self.observation_space = spaces.Dict(
            {
                "rgb": per_cam(spaces.Box(0, 255, img, np.uint8)),
                "pointmap": per_cam(PointmapBox(-inf, inf, img, np.float32)),
                "intrinsics": per_cam(spaces.Box(-inf, inf, (3, 3), np.float32)),
                "extrinsics": per_cam(spaces.Box(-inf, inf, (4, 4), np.float32)),
                "ee_state": spaces.Box(-inf, inf, (2, 8), np.float32),
                "joints": spaces.Box(-inf, inf, (14,), np.float32),
            }
        )
        self.action_space = spaces.Box(np.tile(ACTION_LOW, (2, 1)), np.tile(ACTION_HIGH, (2, 1)), (2, 8), np.float32)

    def _observation(self) -> dict[str, Any]:
        full = observe(self.sim, self.instruction, self._rays)
        return {k: full[k] for k in self.observation_space.spaces}

    def _info(self, reward: int) -> dict[str, Any]:
        return {
            "instruction": self.instruction,
            "stage": int(reward),
            "is_success": reward >= SUCCESS_REWARD,
            "step": int(self.sim.steps),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Objects at the poses of `seed` (the recorder's and rollout's seeding); a drawn seed when None."""
        super().reset(seed=seed)
        self.sim.reset(int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1)))
        return self._observation(), self._info(self.sim.reward())

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        """One control step towards the (2, 8) target, clipped to the action space."""
        target = np.clip(np.asarray(action, np.float64).reshape(2, 8), self.action_space.low, self.action_space.high)
        reward = self.sim.step(target)
        return self._observation(), float(reward), reward >= SUCCESS_REWARD, False, self._info(reward)

    def render(self) -> np.ndarray | None:
        """The camera's RGB frame (render_mode 'rgb_array')."""
        return self.sim.render()[0] if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self.sim.close()


def register_envs() -> None:
    """Register the geomola/* ids with gymnasium (idempotent)."""
    for env_id, task in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=f"{__name__}:AlohaGymEnv",
                kwargs={"task": task},
                max_episode_steps=DEFAULT_MAX_STEPS,
            )


register_envs()
