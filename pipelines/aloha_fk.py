"""Forward kinematics of ALOHA's two ViperX 300s arms, on the MuJoCo model that gym-aloha ships.

The tool frame is the one gym-aloha's end-effector tasks weld their mocap bodies to: each arm's
`gripper_link` composed with the weld's relative pose (about 13.5 cm ahead of gripper_link,
between the fingers), so FK of recorded joints matches poses an end-effector recorder stores.
Poses are in the MuJoCo scene's world frame (table centre at the origin, arm bases at
x = -0.469 (left) and +0.469 (right), y = 0.5). mujoco and gym-aloha are imported lazily.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from geomola.errors import GeomolaError
from geomola.geometry import matrix_to_quat_xyzw, quat_xyzw_to_matrix

ARMS = ("left", "right")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
MODEL_XML = "bimanual_viperx_end_effector_transfer_cube.xml"
_MODEL_CACHE: dict[str, ViperXForwardKinematics] = {}


def _import_mujoco():
    """mujoco and gym-aloha's assets folder, or a GeomolaError saying how to install them."""
    try:
        import mujoco

        spec = importlib.util.find_spec("gym_aloha")  # its assets only: importing it pulls in gymnasium
        if spec is None or not spec.submodule_search_locations:
            raise ImportError("gym_aloha", name="gym_aloha")
    except ImportError as exc:
        raise GeomolaError(
            f"forward kinematics of the ViperX arms needs mujoco and gym-aloha ({exc.name} is not installed): "
            "pip install 'geomola[sim]', or store /observations/ee_pose (T, 2, 7) in the HDF5 files"
        ) from None
    return mujoco, Path(list(spec.submodule_search_locations)[0]) / "assets"


def _kinematic_model(mujoco, path: Path):
    """The model without its meshes: kinematics only, compiled in milliseconds instead of seconds."""
    spec = mujoco.MjSpec.from_file(str(path))
    for geom in list(spec.geoms):
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            spec.delete(geom)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    return spec.compile()


class ViperXForwardKinematics:
    """Tool-frame poses of both arms from ALOHA's 14-D qpos (6 joints + gripper per arm)."""

    def __init__(self, xml: str = MODEL_XML):
        mujoco, assets = _import_mujoco()
        self._mujoco = mujoco
        self.model = _kinematic_model(mujoco, assets / xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = [[int(m.jnt_qposadr[m.joint(f"vx300s_{a}/{j}").id]) for j in ARM_JOINTS] for a in ARMS]
        self._body = [m.body(f"vx300s_{a}/gripper_link").id for a in ARMS]
        self._tool = [self._tool_offset(b) for b in self._body]

    def _tool_offset(self, body: int) -> np.ndarray:
        """4x4 tool frame in gripper_link: the inverse of the weld's relative pose (gripper_link in the mocap frame)."""
        m = self.model
        eq = next((i for i in range(m.neq) if int(m.eq_obj2id[i]) == body), None)
        if eq is None:  # a model without welds: the tool frame is gripper_link itself
            return np.eye(4)
        rel = np.eye(4)
        w, x, y, z = m.eq_data[eq, 6:10]
        rel[:3, :3] = quat_xyzw_to_matrix(np.array([x, y, z, w]))
        rel[:3, 3] = m.eq_data[eq, 3:6]
        inv = np.eye(4)
        inv[:3, :3] = rel[:3, :3].T
        inv[:3, 3] = -rel[:3, :3].T @ rel[:3, 3]
        return inv

    def poses(self, qpos: np.ndarray) -> np.ndarray:
        """(T, 2, 7) tool poses (xyz + quaternion xyzw) of the left and right arm for qpos (T, 14)."""
        q = np.asarray(qpos, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 14:
            raise ValueError(f"qpos must be (T, 14) in ALOHA's layout, got {q.shape}")
        links = np.zeros((len(q), 2, 4, 4))  # gripper_link poses; the rest of the math batched over frames
        links[..., 3, 3] = 1.0
        for t in range(len(q)):
            for a in range(2):
                self.data.qpos[self._qadr[a]] = q[t, 7 * a : 7 * a + 6]
            self._mujoco.mj_kinematics(self.model, self.data)
            for a, body in enumerate(self._body):
                links[t, a, :3, :3] = self.data.xmat[body].reshape(3, 3)
                links[t, a, :3, 3] = self.data.xpos[body]
        tools = links @ np.stack(self._tool)
        out = np.zeros((len(q), 2, 7))
        out[..., :3] = tools[..., :3, 3]
        out[..., 3:] = matrix_to_quat_xyzw(tools[..., :3, :3])
        return out


def forward_kinematics(qpos: np.ndarray) -> np.ndarray:
    """(T, 2, 7) tool poses in the MuJoCo scene's world frame; the model is built once per process."""
    if MODEL_XML not in _MODEL_CACHE:
        _MODEL_CACHE[MODEL_XML] = ViperXForwardKinematics()
    return _MODEL_CACHE[MODEL_XML].poses(qpos)
