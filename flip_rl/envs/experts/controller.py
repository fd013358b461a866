"""End-effector waypoint controller: P-I on position (capped integral), P on orientation, for OSC_POSE.

Orientation targets are "gripper pointing down, rotated by yaw ψ about world z":
``R(ψ) = Rz(ψ) · diag(1, -1, -1)`` for the frame of the ``gripper0_grip_site`` site (the one OSC
controls; ``robot0_eef_quat`` is turned 90° from it). The fingers close along the site's x axis,
``(cos ψ, sin ψ, 0)``; at the robot's home pose ψ ≈ 90°.
OSC_POSE rotation deltas are in the world frame, so the rotation action is the world-frame
axis-angle error ``log(R_target · R_current^T)`` times a gain.
"""

from __future__ import annotations

import numpy as np

from flip_rl.envs.experts.params import GAINS, ControllerGains

DOWN = np.diag([1.0, -1.0, -1.0])
HOME_YAW = np.pi / 2  # grip-site yaw of LIBERO's home pose; yaws are chosen within ±90° of it
YAW_MARGIN = 0.25  # rad past ±90° from home that a turn may end at, rather than turning the hand by ~π


def rot_z(yaw: float) -> np.ndarray:
    """Rotation about world z by ``yaw`` radians, (3, 3)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def gripper_down_rotation(yaw: float) -> np.ndarray:
    """End-effector rotation matrix (3, 3) pointing down with yaw ``yaw`` (radians)."""
    return rot_z(yaw) @ DOWN


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle vector (3,) rotating ``current`` onto ``target`` (both (3, 3))."""
    delta = target @ current.T
    cos = np.clip((np.trace(delta) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    axis = np.array([delta[2, 1] - delta[1, 2], delta[0, 2] - delta[2, 0], delta[1, 0] - delta[0, 1]])
    norm = np.linalg.norm(axis)
    if angle < 1e-6:
        return np.zeros(3)
    if norm < 1e-6:  # angle ≈ π: axis from the symmetric part
        sym = (delta + np.eye(3)) / 2.0
        axis = sym[:, int(np.argmax(np.diag(sym)))]
        return axis / np.linalg.norm(axis) * angle
    return axis / norm * angle


def quat_xyzw_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion in robosuite's (x, y, z, w) order."""
    x, y, z, w = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def nearest_symmetric_yaw(yaw: float, reference: float = HOME_YAW) -> float:
    """The yaw equivalent to ``yaw`` modulo π (the gripper is symmetric) closest to ``reference``."""
    return reference + (yaw - reference + np.pi / 2) % np.pi - np.pi / 2


def yaw_gap(a: float, b: float) -> float:
    """|a − b| modulo π (rad, 0 .. π/2): how far the symmetric gripper must turn from yaw ``b`` to ``a``."""
    return float(abs(nearest_symmetric_yaw(a - b, reference=0.0)))


def reachable_yaw(yaw: float, near: float, margin: float = YAW_MARGIN) -> float:
    """The yaw equivalent to ``yaw`` modulo π nearest ``near`` (the smallest turn from there), if it lies
    within 90° + ``margin`` of ``HOME_YAW``; else :func:`nearest_symmetric_yaw` of ``yaw``."""
    turned = nearest_symmetric_yaw(yaw, reference=near)
    if abs(turned - HOME_YAW) <= np.pi / 2 + margin:
        return float(turned)
    return float(nearest_symmetric_yaw(yaw))


class EndEffectorController:
    """Turns an end-effector target (position, m; rotation) into a 6-D OSC_POSE delta action.

    Position: ``a = kp·e + clip(ki·Σe, ±cap)`` per axis (pure P stops 6–11 mm short under OSC);
    the integral is reset whenever the target changes by more than 1 cm. Output clipped to ±max.
    """

    def __init__(self, gains: ControllerGains = GAINS):
        self.gains = gains
        self.integral = np.zeros(3)
        self._last_target: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the integral (call at the start of every episode)."""
        self.integral = np.zeros(3)
        self._last_target = None

    def __call__(
        self,
        pos: np.ndarray,
        rot: np.ndarray,
        target_pos: np.ndarray,
        target_rot: np.ndarray | None,
        max_speed: float | None = None,
    ) -> np.ndarray:
        """Action (6,) from the current pose (pos (3,), rot (3, 3)) towards the target pose.

        ``target_rot=None`` holds no orientation (zero rotation action). ``max_speed`` caps the
        position action's largest component (default the gains' ``max_pos_action``).
        """
        g = self.gains
        target_pos = np.asarray(target_pos, dtype=np.float64)
        if self._last_target is None or np.linalg.norm(target_pos - self._last_target) > 0.01:
            self.integral = np.zeros(3)
        self._last_target = target_pos.copy()
        err = target_pos - np.asarray(pos, dtype=np.float64)
        self.integral = np.clip(self.integral + g.ki_pos * err, -g.integral_cap, g.integral_cap)
        cap = g.max_pos_action if max_speed is None else min(max_speed, g.max_pos_action)
        lin = g.kp_pos * err + self.integral
        peak = np.max(np.abs(lin))
        if peak > cap:  # scale, not clip, so the motion stays on the straight line to the target
            lin = lin * (cap / peak)
        if target_rot is None:
            ang = np.zeros(3)
        else:
            ang = np.clip(g.kp_rot * rotation_error(target_rot, rot), -g.max_rot_action, g.max_rot_action)
        return np.concatenate([lin, ang])
