"""Scripted waypoint policies for the ALOHA sim tasks: they drive the two mocap (tool-frame) targets.

A plan is, per arm, a list of waypoints (control step, tool position, tool orientation as an
xyzw quaternion, gripper 0 closed ... 1 open); between waypoints the position and gripper are
interpolated linearly and the orientation by slerp. Orientations are absolute, in the mocap
frame: the identity is the gripper horizontal, pointing at the other arm.

transfer-cube: both grippers open first, in place; the right arm, tilted 60 degrees down, stops
8 cm above the cube, descends onto it vertically, grasps it and lifts it to a meeting point in
front of the two arms; the left arm, rolled 90 degrees so its fingers close vertically, takes the
cube there; the right arm lets go and backs away. The opening in place and the stop above the
cube each give the converter's keypose heuristic (gripper changes, arm stops) a keypose, so that
the straight line between consecutive keyposes stays on the demonstrated path (a keypose policy
executes those lines); so does a rest where the lifted cube turns towards the meeting point.
insertion: each arm grasps its object (left the socket, right the peg) from above and lifts
it; at its re-plan steps (`InsertionPolicy.replan_steps`) the policy reads where the objects actually sit in the grippers
and plans the meeting so that the peg's axis lines up with the socket's, then pushes it in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geomola.geometry.rotations import quat_multiply_xyzw, quat_slerp_xyzw, quat_xyzw_to_matrix
from geomola.sim.aloha_env import AlohaSimEnv, pose_compose, pose_inverse

OPEN, CLOSED = 1.0, 0.0


def axis_angle_quat(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    """xyzw quaternion of a rotation by `degrees` about `axis`."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    h = np.deg2rad(degrees) / 2.0
    return np.concatenate([a * np.sin(h), [np.cos(h)]])


@dataclass(frozen=True)
class Waypoint:
    """A tool-frame target at control step t."""

    t: int
    xyz: np.ndarray
    quat: np.ndarray  # xyzw
    gripper: float


class WaypointTrajectory:
    """Piecewise interpolation through waypoints: linear xyz and gripper, slerp orientation."""

    def __init__(self, waypoints: list[Waypoint]) -> None:
        if not waypoints:
            raise ValueError("WaypointTrajectory: needs at least one waypoint")
        ts = [w.t for w in waypoints]
        if any(b <= a for a, b in zip(ts, ts[1:])):
            raise ValueError(f"WaypointTrajectory: waypoint steps must increase strictly, got {ts}")
        self.waypoints = waypoints

    def __call__(self, t: float) -> np.ndarray:
        """(8,) target at step t: xyz, quat xyzw, gripper; held constant outside the waypoints."""
        wps = self.waypoints
        if t <= wps[0].t:
            a = b = wps[0]
            s = 0.0
        elif t >= wps[-1].t:
            a = b = wps[-1]
            s = 0.0
        else:
            i = next(k for k in range(1, len(wps)) if wps[k].t >= t)
            a, b = wps[i - 1], wps[i]
            s = (t - a.t) / (b.t - a.t)
        xyz = (1 - s) * a.xyz + s * b.xyz
        quat = np.asarray(quat_slerp_xyzw(a.quat, b.quat, s))
        grip = (1 - s) * a.gripper + s * b.gripper
        return np.concatenate([xyz, quat, [grip]])

    def truncated(self, t: int) -> WaypointTrajectory:
        """The trajectory up to step t, ending in a waypoint at t (for re-planning from there)."""
        kept = [w for w in self.waypoints if w.t < t]
        x = self(t)
        return WaypointTrajectory(kept + [Waypoint(t, x[:3], x[3:7], float(x[7]))])

    def extended(self, more: list[Waypoint]) -> WaypointTrajectory:
        """A new trajectory with waypoints appended after the last one."""
        return WaypointTrajectory(self.waypoints + list(more))


def _wp(t: int, xyz, quat, gripper: float) -> Waypoint:
    return Waypoint(int(t), np.asarray(xyz, dtype=np.float64), np.asarray(quat, dtype=np.float64), float(gripper))


class ScriptedPolicy:
    """Base: a pair of trajectories (left, right) planned at reset; `act(t)` gives the (2, 8) target."""

    def __init__(self, env: AlohaSimEnv) -> None:
        self.env = env
        start = env.ee_pose()
        self.start = start
        self.left, self.right = self.plan(start)

    @property
    def episode_steps(self) -> int:
        """Control steps of one scripted episode (the task's, `TaskSpec.episode_steps`)."""
        return self.env.spec.episode_steps

    def plan(self, start: np.ndarray) -> tuple[WaypointTrajectory, WaypointTrajectory]:
        """Per-arm trajectories from the tool poses at reset (2, 7)."""
        raise NotImplementedError

    def act(self, t: int) -> np.ndarray:
        """(2, 8) tool targets for control step t (left, right)."""
        self.replan(t)
        return np.stack([self.left(t), self.right(t)])

    def replan(self, t: int) -> None:
        """Hook for policies that re-plan from the physics state at given steps (default: none)."""


class TransferCubePolicy(ScriptedPolicy):
    """Right arm picks the cube and hands it to the left arm at a meeting point.

    Every turn of the path is a rest of `pause_steps`, so that the converter's keypose heuristic
    (gripper changes, arm stops) puts a keypose there and the straight line between consecutive
    keyposes is the demonstrated path. The cube is lifted to a point `lift_offset` to the right of
    the meeting point and only then brought in sideways, after the left arm has stopped clear of
    it: with a cube near the middle of the table, a straight line from the grasp to the meeting
    point came up under the waiting left fingers and knocked the cube off (the recorded keyposes
    executed by the rollout failed on 5 of 20 seeds, all with the cube at x < 4.5 cm).
    """

    meet = np.array([0.0, 0.5, 0.25])
    open_steps = 20  # both grippers open in place at the start
    pause_steps = 40  # each rest at a turn of the path (10 steps did not bring the arm to rest)
    lift_offset = np.array([0.08, 0.0, 0.0])  # where the lifted cube rests before going to the meeting point

    def plan(self, start: np.ndarray) -> tuple[WaypointTrajectory, WaypointTrajectory]:
        """Waypoints from the cube's position at reset (it then drops onto the table)."""
        env = self.env
        cube = env.object_pose("red_box_joint")[:3].copy()
        cube[2] = env.geom_half_size("red_box")[2]  # resting on the table (z = 0)
        grasp = cube + [0.0, 0.0, 0.015]
        above = grasp + [0.0, 0.0, 0.08]
        m, rest = self.meet, self.pause_steps
        q_r = axis_angle_quat((0, 1, 0), -60.0)
        q_l = axis_angle_quat((1, 0, 0), 90.0)
        at_meet = 300  # the right arm holds the cube at the meeting point from here
        left_in = at_meet + rest + 40  # the left arm has come in around the cube
        closed = left_in + 30
        right = WaypointTrajectory(
            [
                _wp(0, start[1, :3], start[1, 3:], CLOSED),
                _wp(self.open_steps, start[1, :3], start[1, 3:], OPEN),
                _wp(70, above, q_r, OPEN),
                _wp(70 + rest, above, q_r, OPEN),
                _wp(140, grasp, q_r, OPEN),
                _wp(175, grasp, q_r, CLOSED),
                _wp(220, m + self.lift_offset, q_r, CLOSED),
                _wp(220 + rest, m + self.lift_offset, q_r, CLOSED),
                _wp(at_meet, m, q_r, CLOSED),
                _wp(closed + rest // 2, m, q_r, CLOSED),
                _wp(closed + rest // 2 + 20, m, q_r, OPEN),
                _wp(closed + rest // 2 + 70, m + [0.1, 0, 0], q_r, OPEN),
                _wp(self.episode_steps, m + [0.1, 0, 0], q_r, OPEN),
            ]
        )
        left_wait, left_at = m + [-0.1, 0, -0.02], m + [0.02, 0, -0.02]
        left = WaypointTrajectory(
            [
                _wp(0, start[0, :3], start[0, 3:], CLOSED),
                _wp(self.open_steps, start[0, :3], start[0, 3:], OPEN),
                _wp(100, left_wait, q_l, OPEN),
                _wp(at_meet + rest, left_wait, q_l, OPEN),  # until the right arm rests at the meeting point
                _wp(left_in, left_at, q_l, OPEN),
                _wp(closed, left_at, q_l, CLOSED),
                _wp(closed + rest // 2 + 20, left_at, q_l, CLOSED),
                _wp(closed + rest // 2 + 70, left_wait, q_l, CLOSED),
                _wp(self.episode_steps, left_wait, q_l, CLOSED),
            ]
        )
        return left, right


def _shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """xyzw quaternion of the smallest rotation taking unit vector a to unit vector b."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-9:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return axis_angle_quat(tuple(axis / s), np.rad2deg(np.arctan2(s, c)))


class InsertionPolicy(ScriptedPolicy):
    """Left arm lifts the socket, right arm the peg; the peg is aligned with the socket and pushed in."""

    socket_at = np.array([-0.07, 0.5, 0.2])  # where the socket's centre is brought
    pre_insert = 0.15  # peg centre this far from the socket centre along its axis before pushing
    inserted = 0.09  # ... and at the end: 1 cm past touching the pin, so the weld presses it on
    replan_steps = (200, 280)

    def plan(self, start: np.ndarray) -> tuple[WaypointTrajectory, WaypointTrajectory]:
        """Grasp-and-lift waypoints from the objects' positions at reset."""
        env = self.env
        peg = env.object_pose("red_peg_joint")[:3].copy()
        peg[2] = env.geom_half_size("red_peg")[2]
        sock = env.object_pose("blue_socket_joint")[:3].copy()
        sock[2] = 0.022  # the socket body rests on its bottom plate (centre 2 cm up, 2 mm thick)
        self.q_l, self.q_r = axis_angle_quat((0, 1, 0), 60.0), axis_angle_quat((0, 1, 0), -60.0)
        g_l, g_r = sock + [0, 0, 0.0], peg + [0, 0, 0.01]
        left = WaypointTrajectory(
            [
                _wp(0, start[0, :3], start[0, 3:], CLOSED),
                _wp(100, g_l + [0, 0, 0.08], self.q_l, OPEN),
                _wp(140, g_l, self.q_l, OPEN),
                _wp(170, g_l, self.q_l, CLOSED),
                _wp(200, g_l + [0, 0, 0.1], self.q_l, CLOSED),
            ]
        )
        right = WaypointTrajectory(
            [
                _wp(0, start[1, :3], start[1, 3:], CLOSED),
                _wp(100, g_r + [0, 0, 0.08], self.q_r, OPEN),
                _wp(140, g_r, self.q_r, OPEN),
                _wp(170, g_r, self.q_r, CLOSED),
                _wp(200, g_r + [0, 0, 0.1], self.q_r, CLOSED),
            ]
        )
        return left, right

    def _held(self, arm: int, joint: str) -> tuple[np.ndarray, np.ndarray]:
        """Pose of a grasped object in its arm's mocap frame (weld sag included)."""
        mocap = self.env.mocap_target()[arm]
        obj = self.env.object_pose(joint)
        return pose_compose(*pose_inverse(mocap[:3], mocap[3:7]), obj[:3], obj[3:])

    def replan(self, t: int) -> None:
        """Re-plan from the physics: first bring the socket to `socket_at` and the peg in front of it,
        then (both arms at rest) re-measure and push the peg in along the socket's axis."""
        if t not in self.replan_steps:
            return
        env = self.env
        s_rel = self._held(0, "blue_socket_joint")
        p_rel = self._held(1, "red_peg_joint")
        sock = env.object_pose("blue_socket_joint")
        if t == self.replan_steps[0]:  # predicted socket pose once the left arm is there
            m_l = env.mocap_target()[0]
            sock_q = sock[3:]
            sock_p = self.socket_at
            left_p = sock_p - quat_xyzw_to_matrix(m_l[3:7]) @ s_rel[0]
            self.left = self.left.truncated(t).extended(
                [_wp(t + 50, left_p, m_l[3:7], CLOSED), _wp(self.episode_steps, left_p, m_l[3:7], CLOSED)]
            )
            legs = [(t + 50, self.pre_insert)]
        else:
            sock_p, sock_q = sock[:3], sock[3:]
            legs = [(t + 15, self.pre_insert), (t + 75, self.inserted), (self.episode_steps, self.inserted)]
        axis = quat_xyzw_to_matrix(sock_q)[:, 0]
        axis = axis if axis[0] > 0 else -axis  # the opening that faces the peg (+x side)
        peg = env.object_pose("red_peg_joint")
        peg_axis = quat_xyzw_to_matrix(peg[3:])[:, 0]
        peg_axis = peg_axis if np.dot(peg_axis, axis) > 0 else -peg_axis
        peg_q = quat_multiply_xyzw(_shortest_arc(peg_axis, axis), peg[3:])
        inv_p, inv_q = pose_inverse(*p_rel)
        tool = [pose_compose(sock_p + dist * axis, peg_q, inv_p, inv_q) for _, dist in legs]
        self.right = self.right.truncated(t).extended(
            [_wp(step, p, q, CLOSED) for (step, _), (p, q) in zip(legs, tool)]
        )


_POLICIES: dict[str, type[ScriptedPolicy]] = {
    "transfer-cube": TransferCubePolicy,
    "insertion": InsertionPolicy,
}


def scripted_policy(env: AlohaSimEnv) -> ScriptedPolicy:
    """The scripted policy of the env's task, planned from its current (just reset) state."""
    return _POLICIES[env.spec.name](env)
