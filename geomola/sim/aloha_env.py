"""gym-aloha's end-effector (mocap) tasks built directly on MuJoCo, seeded, with one small camera.

gym-aloha ships the XML of its end-effector variants of transfer-cube and insertion but its
`gym.make` exposes only the joint-space tasks, samples object poses from an unseeded generator
and renders three 480x640 cameras with shadows every step. This module loads the same XML with
the MuJoCo bindings and drives the physics itself:

- control step 0.02 s (50 Hz) = 10 physics substeps of 0.002 s;
- the arm targets are the two mocap bodies, welded to each arm's `gripper_link`; the weld's
  relative pose (computed by MuJoCo from the model's reference configuration) puts the mocap
  frame about 13.5 cm ahead of `gripper_link`, between the fingers: it is the tool frame;
- the welds' torque scale is raised to `WELD_TORQUE_SCALE` (MuJoCo 3 fix, see FORMATS.md);
- the mocaps start where the arm's tool frame is at START_ARM_POSE, so nothing jumps at reset,
  and the dropped objects settle (0.5 s) before the episode's first step;
- one camera, rendered without shadows, reflections or multisampling, RGB uint8 and depth float32 in metres
  (0.0 where the ray hits nothing);
- rewards 0-4 from the same contact rules as gym-aloha's tasks (4 = success).

Poses at this module's boundary are (2, 8) arrays, left arm first: xyz, quaternion x, y, z, w
(the toolkit's order; MuJoCo's own is w, x, y, z), gripper 0 closed ... 1 open (ALOHA's
normalised puppet gripper position).
"""

from __future__ import annotations

import atexit
import os
import weakref
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geomola.errors import ConfigError
from geomola.geometry.cameras import intrinsics_from_fov, opengl_to_opencv_c2w
from geomola.geometry.rotations import (
    quat_conjugate_xyzw,
    quat_multiply_xyzw,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_matrix,
    quat_xyzw_to_wxyz,
)

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: EGL (Mesa or NVIDIA); osmesa also works

try:  # optional dependency group `sim`
    import mujoco
    from gym_aloha.constants import (
        ASSETS_DIR,
        PUPPET_GRIPPER_POSITION_CLOSE,
        PUPPET_GRIPPER_POSITION_OPEN,
        START_ARM_POSE,
    )
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    mujoco = None
    _IMPORT_ERROR: ImportError | None = exc
else:
    _IMPORT_ERROR = None

DT = 0.02  # control step (s): 50 Hz
N_SUBSTEPS = 10  # physics steps of 0.002 s per control step
WELD_TORQUE_SCALE = 24.0  # eq_data[:, 10]; 1 in the XML, too weak on MuJoCo 3
ARMS = ("left", "right")


@dataclass(frozen=True)
class TaskSpec:
    """One end-effector task: its XML file, its free objects and its instruction."""

    name: str
    xml: str
    objects: tuple[str, ...]  # free joints, in qpos order
    instruction: str
    episode_steps: int  # control steps of a scripted episode


TASKS: dict[str, TaskSpec] = {
    "transfer-cube": TaskSpec(
        name="transfer-cube",
        xml="bimanual_viperx_end_effector_transfer_cube.xml",
        objects=("red_box_joint",),
        instruction="pick up the red cube with the right arm and hand it over to the left arm",
        episode_steps=540,
    ),
    "insertion": TaskSpec(
        name="insertion",
        xml="bimanual_viperx_end_effector_insertion.xml",
        objects=("red_peg_joint", "blue_socket_joint"),
        instruction="pick up the red peg and the blue socket and insert the peg into the socket",
        episode_steps=400,
    ),
}

# Uniform ranges (x, y) of the objects' initial positions, as gym-aloha samples them; z is 0.05
# (dropped onto the table, which is the plane z = 0).
_OBJECT_RANGES: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "red_box_joint": ((0.0, 0.2), (0.4, 0.6)),
    "red_peg_joint": ((0.1, 0.2), (0.4, 0.6)),
    "blue_socket_joint": ((-0.2, -0.1), (0.4, 0.6)),
}
_DROP_Z = 0.05


def require_sim() -> None:
    """Raise a clear error when the `sim` extra (mujoco, gym-aloha) is not installed."""
    if _IMPORT_ERROR is not None:
        raise ConfigError(f"ALOHA simulation needs the `sim` extra (pip install 'geomola[sim]'): {_IMPORT_ERROR}")


def task_spec(task: str) -> TaskSpec:
    """The TaskSpec of a task name, or a ConfigError listing the known ones."""
    if task not in TASKS:
        raise ConfigError(f"unknown ALOHA sim task {task!r}; expected one of {sorted(TASKS)}")
    return TASKS[task]


def gripper_to_finger(g: np.ndarray | float) -> np.ndarray:
    """Finger joint position (m) of a normalised gripper value (0 closed, 1 open)."""
    return PUPPET_GRIPPER_POSITION_CLOSE + np.asarray(g, dtype=np.float64) * (
        PUPPET_GRIPPER_POSITION_OPEN - PUPPET_GRIPPER_POSITION_CLOSE
    )


def finger_to_gripper(x: np.ndarray | float) -> np.ndarray:
    """Normalised gripper value of a finger joint position (m); inverse of gripper_to_finger."""
    return (np.asarray(x, dtype=np.float64) - PUPPET_GRIPPER_POSITION_CLOSE) / (
        PUPPET_GRIPPER_POSITION_OPEN - PUPPET_GRIPPER_POSITION_CLOSE
    )


def sample_object_poses(task: str, seed: int) -> dict[str, np.ndarray]:
    """Seeded initial poses (xyz + quaternion w, x, y, z, MuJoCo's qpos order) of a task's objects."""
    rng = np.random.default_rng(seed)
    poses = {}
    for joint in task_spec(task).objects:
        (x0, x1), (y0, y1) = _OBJECT_RANGES[joint]
        xyz = [rng.uniform(x0, x1), rng.uniform(y0, y1), _DROP_Z]
        poses[joint] = np.array(xyz + [1.0, 0.0, 0.0, 0.0])
    return poses


def pose_compose(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p1, q1) * (p2, q2) for xyzw quaternions: frame 2 expressed in frame 1, then in world."""
    return p1 + quat_xyzw_to_matrix(q1) @ p2, quat_multiply_xyzw(q1, q2)


def pose_inverse(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of a rigid pose (p, q), xyzw quaternion."""
    qi = quat_conjugate_xyzw(q)
    return -(quat_xyzw_to_matrix(qi) @ p), qi


class AlohaSimEnv:
    """A seeded bimanual ViperX end-effector task with one camera rendered small (RGB + depth)."""

    def __init__(
        self,
        task: str = "transfer-cube",
        camera: str = "top",
        height: int = 240,
        width: int = 320,
        render: bool = True,
        settle_steps: int = 25,
    ) -> None:
        require_sim()
        self.settle_steps = int(settle_steps)
        self.spec = task_spec(task)
        self.model = mujoco.MjModel.from_xml_path(str(ASSETS_DIR / self.spec.xml))
        self.model.eq_data[:, 10] = WELD_TORQUE_SCALE
        self.data = mujoco.MjData(self.model)
        self.camera = camera
        self.height, self.width = int(height), int(width)
        self._cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self._cam_id < 0:
            names = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise ConfigError(f"{self.spec.xml}: no camera {camera!r}; cameras are {names}")
        self._init_ids()
        self._renderer = OffscreenCamera(self.model, self._cam_id, self.height, self.width) if render else None
        self.gripper_command = np.zeros(2)
        self.reset(0)

    # ------------------------------------------------------------------ set-up
    def _init_ids(self) -> None:
        m = self.model
        geom = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
        self._geom = geom
        self._grip_body = [m.body(f"vx300s_{a}/gripper_link").id for a in ARMS]
        self._mocap_id = [m.body_mocapid[m.body(f"mocap_{a}").id] for a in ARMS]
        # Weld relative pose: gripper_link expressed in the mocap frame (eq_data[3:6], [6:10] wxyz).
        self._weld_rel = []
        for a in ARMS:
            eq = next(i for i in range(m.neq) if m.eq_obj2id[i] == m.body(f"vx300s_{a}/gripper_link").id)
            rel_p = m.eq_data[eq, 3:6].copy()
            rel_q = quat_wxyz_to_xyzw(m.eq_data[eq, 6:10].copy())
            self._weld_rel.append(pose_inverse(rel_p, rel_q))  # tool (mocap) frame in gripper_link
        self._arm_qpos = np.r_[0:6, 6, 8:14, 14]  # 6 joints + left finger, per arm
        self._obj_adr = {j: int(m.jnt_qposadr[m.joint(j).id]) for j in self.spec.objects}
        self._reward_fn = _REWARDS[self.spec.name](geom)

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int) -> None:
        """Start an episode: arms at START_ARM_POSE, grippers closed, objects dropped at seeded poses.

        The objects start 5 cm up (as in gym-aloha); `settle_steps` control steps with the arms
        held let them come to rest on the table, so an episode's first frame is a scene at rest.
        """
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:16] = START_ARM_POSE
        for joint, pose in sample_object_poses(self.spec.name, seed).items():
            d.qpos[self._obj_adr[joint] : self._obj_adr[joint] + 7] = pose
        mujoco.mj_forward(m, d)
        tool = self.ee_pose()
        for i, mid in enumerate(self._mocap_id):
            d.mocap_pos[mid] = tool[i, :3]
            d.mocap_quat[mid] = quat_xyzw_to_wxyz(tool[i, 3:7])
        self.gripper_command = np.zeros(2)
        self._set_grippers(self.gripper_command)
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, nstep=N_SUBSTEPS * self.settle_steps)
        mujoco.mj_forward(m, d)
        self.steps = 0

    def _set_grippers(self, g: np.ndarray) -> None:
        fingers = gripper_to_finger(g)
        self.data.ctrl[:] = [fingers[0], -fingers[0], fingers[1], -fingers[1]]

    def step(self, target: np.ndarray) -> int:
        """One 50 Hz control step towards a (2, 8) target (xyz, quat xyzw, gripper); returns the reward."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (2, 8):
            raise ValueError(f"step: target must be (2, 8) = (arm, xyz + quat xyzw + gripper), got {target.shape}")
        d = self.data
        for i, mid in enumerate(self._mocap_id):
            d.mocap_pos[mid] = target[i, :3]
            q = target[i, 3:7] / np.linalg.norm(target[i, 3:7])
            d.mocap_quat[mid] = quat_xyzw_to_wxyz(q)
        self.gripper_command = np.clip(target[:, 7], 0.0, 1.0)
        self._set_grippers(self.gripper_command)
        mujoco.mj_step(self.model, d, nstep=N_SUBSTEPS)
        self.steps += 1
        return self.reward()

    # ------------------------------------------------------------------ state
    def qpos(self) -> np.ndarray:
        """(14,) ALOHA layout: 6 left joints, left gripper (normalised), 6 right joints, right gripper."""
        q = self.data.qpos[self._arm_qpos].copy()
        q[[6, 13]] = finger_to_gripper(q[[6, 13]])
        return q

    def qvel(self) -> np.ndarray:
        """(14,) joint velocities in the ALOHA layout; grippers in normalised units per second."""
        v = self.data.qvel[self._arm_qpos].copy()
        v[[6, 13]] = v[[6, 13]] / (PUPPET_GRIPPER_POSITION_OPEN - PUPPET_GRIPPER_POSITION_CLOSE)
        return v

    def ee_pose(self) -> np.ndarray:
        """(2, 7) tool-frame poses (xyz + quat xyzw), left first: where each mocap would sit for zero weld error."""
        out = np.zeros((2, 7))
        for i, body in enumerate(self._grip_body):
            p = self.data.xpos[body].copy()
            q = quat_wxyz_to_xyzw(self.data.xquat[body].copy())
            tp, tq = pose_compose(p, q, *self._weld_rel[i])
            out[i, :3], out[i, 3:] = tp, tq / np.linalg.norm(tq)
        return out

    def ee_state(self) -> np.ndarray:
        """(2, 8) tool-frame poses plus the measured normalised gripper opening."""
        return np.concatenate([self.ee_pose(), self.qpos()[[6, 13], None]], axis=1)

    def mocap_target(self) -> np.ndarray:
        """(2, 8) current mocap targets plus gripper commands (the end-effector action being applied)."""
        out = np.zeros((2, 8))
        for i, mid in enumerate(self._mocap_id):
            out[i, :3] = self.data.mocap_pos[mid]
            out[i, 3:7] = quat_wxyz_to_xyzw(self.data.mocap_quat[mid].copy())
        out[:, 7] = self.gripper_command
        return out

    def object_pose(self, joint: str) -> np.ndarray:
        """(7,) pose of a free object: xyz + quaternion x, y, z, w."""
        a = self._obj_adr[joint]
        pose = self.data.qpos[a : a + 7].copy()
        return np.concatenate([pose[:3], quat_wxyz_to_xyzw(pose[3:])])

    def reward(self) -> int:
        """Task reward 0-4 from the current contacts (4 = success)."""
        c = self.data.contact
        n = self.data.ncon
        pairs = {frozenset(p) for p in zip(c.geom1[:n].tolist(), c.geom2[:n].tolist())}
        return self._reward_fn(pairs)

    # ------------------------------------------------------------------ camera
    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and depth (H, W) float32 metres (0 = no surface) of the camera."""
        if self._renderer is None:
            raise ConfigError("render: this AlohaSimEnv was built with render=False")
        return self._renderer.render(self.data)

    def intrinsics(self) -> np.ndarray:
        """3x3 OpenCV intrinsics of the camera at the render size (integer pixel indices as coordinates)."""
        fovy = float(self.model.cam_fovy[self._cam_id])
        return intrinsics_from_fov(fovy, self.height, self.width, centre="middle")

    def camera_to_world(self) -> np.ndarray:
        """4x4 OpenCV camera-to-world (x right, y down, z forward) of the camera now."""
        c2w_gl = np.eye(4)
        c2w_gl[:3, :3] = self.data.cam_xmat[self._cam_id].reshape(3, 3)
        c2w_gl[:3, 3] = self.data.cam_xpos[self._cam_id]
        return np.asarray(opengl_to_opencv_c2w(c2w_gl))

    def camera_is_static(self) -> bool:
        """Whether the camera's pose is the same in every frame (fixed in the world, aiming at a static body)."""
        m, c = self.model, self._cam_id
        on_world = m.body_weldid[m.cam_bodyid[c]] == 0
        targeting = m.cam_mode[c] in (
            mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY,
            mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODYCOM,
        )
        return bool(on_world and (not targeting or m.body_weldid[m.cam_targetbodyid[c]] == 0))

    def geom_half_size(self, geom: str) -> np.ndarray:
        """(3,) half-sizes of a box geom from the model."""
        return self.model.geom_size[self._geom(geom)].copy()

    def close(self) -> None:
        """Free the renderer's GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass

    def __enter__(self) -> AlohaSimEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class OffscreenCamera:
    """One fixed MuJoCo camera rendered offscreen in a single pass: RGB and linear depth together.

    Shadows, reflections and multisampling are off: on a software GL (Mesa llvmpipe) they cost
    two thirds of a frame (18 -> 6 ms at 240x320), and without multisampling every depth pixel is
    a real surface sample rather than a resolve across an edge.
    """

    def __init__(self, model: mujoco.MjModel, cam_id: int, height: int, width: int) -> None:
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.model, self.height, self.width = model, height, width
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._opt, self._pert = mujoco.MjvOption(), mujoco.MjvPerturb()
        self._opt.sitegroup[:] = 0  # hide sites: the red mocap-target crosses would show the action
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = cam_id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._depth = np.empty((height, width), np.float32)
        extent = model.stat.extent
        self.near, self.far = float(model.vis.map.znear * extent), float(model.vis.map.zfar * extent)
        # Free before EGL's own exit hook (registered earlier, so run later) terminates the display.
        ref = weakref.ref(self)
        atexit.register(lambda: (c := ref()) is not None and c.close())

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and depth (H, W) float32 metres along the optical axis, 0 = nothing hit."""
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model, data, self._opt, self._pert, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._ctx)
        rgb = np.flipud(self._rgb).copy()  # OpenGL rows run bottom-up
        z = np.flipud(self._depth).astype(np.float64)
        depth = self.near / (1.0 - z * (1.0 - self.near / self.far))  # depth buffer -> metres
        depth[z >= 1.0 - 1e-7] = 0.0  # the far plane: no surface
        return rgb, depth.astype(np.float32)

    def close(self) -> None:
        """Free the GL context and its MuJoCo render context."""
        if self._gl is not None:
            self._ctx.free()
            self._gl.free()
            self._gl = None


# ---------------------------------------------------------------------- rewards
RewardFn = Callable[[set], int]


def _transfer_cube_reward(geom: Callable[[str], int]) -> RewardFn:
    """gym-aloha's transfer-cube stages: right touch, lifted, left touch, lifted by left."""
    box, table = geom("red_box"), geom("table")
    left = frozenset((box, geom("vx300s_left/10_left_gripper_finger")))
    right = frozenset((box, geom("vx300s_right/10_right_gripper_finger")))
    on_table = frozenset((box, table))

    def reward(pairs: set) -> int:
        touch_l, touch_r, touch_t = left in pairs, right in pairs, on_table in pairs
        if touch_l:
            return 4 if not touch_t else 3
        if touch_r:
            return 2 if not touch_t else 1
        return 0

    return reward


def _insertion_reward(geom: Callable[[str], int]) -> RewardFn:
    """gym-aloha's insertion stages: both touched, both lifted, peg in socket, peg touches pin."""
    peg, table, pin = geom("red_peg"), geom("table"), geom("pin")
    walls = [geom(f"socket-{i}") for i in range(1, 5)]
    left_finger = geom("vx300s_left/10_left_gripper_finger")
    right = frozenset((peg, geom("vx300s_right/10_right_gripper_finger")))

    def reward(pairs: set) -> int:
        if frozenset((peg, pin)) in pairs:
            return 4
        touch_l = any(frozenset((w, left_finger)) in pairs for w in walls)
        touch_r = right in pairs
        peg_table = frozenset((peg, table)) in pairs
        socket_table = any(frozenset((w, table)) in pairs for w in walls)
        in_socket = any(frozenset((peg, w)) in pairs for w in walls)
        if in_socket and not peg_table and not socket_table:
            return 3
        if touch_l and touch_r:
            return 2 if not (peg_table or socket_table) else 1
        return 0

    return reward


_REWARDS: dict[str, Callable[[Callable[[str], int]], RewardFn]] = {
    "transfer-cube": _transfer_cube_reward,
    "insertion": _insertion_reward,
}
