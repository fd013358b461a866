"""Motion primitives as generators of 7-D OSC_POSE actions: move to a pose, open/close, wait.

A skill is a generator that ``yield``s one action per env step and reads the scene live, so targets
that depend on moving objects are recomputed every step. Skills compose with ``yield from``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from flip_rl.envs.experts.controller import (
    EndEffectorController,
    gripper_down_rotation,
    reachable_yaw,
)
from flip_rl.envs.experts.params import GRIPPER
from flip_rl.envs.experts.scene import Scene

OPEN, CLOSE = -1.0, 1.0
Actions = Iterator[np.ndarray]
Target = np.ndarray | Callable[[], np.ndarray]


class Motion:
    """Drives the end-effector of one episode: the controller, the yaw target and the gripper command."""

    def __init__(self, scene: Scene, controller: EndEffectorController | None = None):
        self.scene = scene
        self.controller = controller or EndEffectorController()
        self.controller.reset()
        hand_yaw = scene.eef_yaw()
        self.yaw = reachable_yaw(hand_yaw, near=hand_yaw)  # the hand's own yaw, where reachable
        self.grip = OPEN
        self.steps = 0
        self.tilt: np.ndarray | None = None  # optional extra rotation (3, 3) applied after the down pose
        self.trace: list[tuple[int, str, str]] | None = None  # (step, primitive, detail) when debugging

    def note(self, what: str, detail: str = "") -> None:
        if self.trace is not None:
            self.trace.append((self.steps, what, detail))

    def target_rotation(self) -> np.ndarray:
        rot = gripper_down_rotation(self.yaw)
        return rot if self.tilt is None else self.tilt @ rot

    def action(self, target_pos: np.ndarray, speed: float | None = None, rotate: bool = True) -> np.ndarray:
        """One action towards ``target_pos`` with the current yaw and gripper command."""
        s = self.scene
        arm = self.controller(
            s.eef_pos(), s.eef_rot(), target_pos, self.target_rotation() if rotate else None, speed
        )
        self.steps += 1
        return np.concatenate([arm, [self.grip]])

    def idle(self) -> np.ndarray:
        """Hold the current pose and gripper command."""
        return self.action(self.scene.eef_pos(), speed=0.0)

    def move(
        self,
        target: Target,
        yaw: float | None = None,
        tol: float = 0.006,
        rot_tol: float = 0.08,
        max_steps: int = 120,
        speed: float | None = None,
        grip: float | None = None,
        stall: int = 0,
    ) -> Actions:
        """Go to ``target`` (array (3,) or a function returning one, m) until within ``tol`` (and yaw).

        ``stall > 0`` also stops once the end-effector has moved less than 1.5 mm in ``stall`` steps
        (blocked by contact, or the P-I controller's last millimetres).
        """
        if yaw is not None:
            self.yaw = yaw
        if grip is not None:
            self.grip = grip
        self.note("move", f"yaw={self.yaw:.2f} tol={tol}")
        history: list[np.ndarray] = []
        for _ in range(max_steps):
            goal = target() if callable(target) else target
            s = self.scene
            eef = s.eef_pos()
            history.append(eef)
            if stall and len(history) > stall and np.linalg.norm(eef - history[-stall - 1]) < 0.0015:
                self.note("stalled", f"err={np.linalg.norm(goal - eef):.4f}")
                return
            pos_err = float(np.linalg.norm(goal - eef))
            rot = s.eef_rot()
            cos = np.clip((np.trace(self.target_rotation() @ rot.T) - 1) / 2, -1, 1)
            if pos_err < tol and float(np.arccos(cos)) < rot_tol:
                self.note("reached", f"err={pos_err:.4f}")
                return
            yield self.action(goal, speed)
        self.note("timeout", f"err={pos_err:.4f} rot={float(np.arccos(cos)):.3f} goal={np.round(goal, 3)}")

    def hold(self, steps: int, target: Target | None = None) -> Actions:
        """Stay at ``target`` (default: where the end-effector is now) for ``steps`` steps."""
        anchor = self.scene.eef_pos() if target is None else None
        for _ in range(steps):
            goal = anchor if target is None else (target() if callable(target) else target)
            yield self.action(goal)

    def close_gripper(self, steps: int = GRIPPER.close_steps) -> Actions:
        self.grip = CLOSE
        yield from self.hold(steps)

    def preshape(self, width: float, max_steps: int = 10) -> Actions:
        """From open, close the fingers to about ``width`` (m) and hold them there (gripper action 0).

        robosuite's Panda gripper integrates ``sign(action)`` by 0.01 per substep into a command
        ``c`` in [-1, 1] (0.25 per env step); the opening width is ``0.04·(1 − c)``.
        """
        target = 1.0 - min(max(width, 0.0), GRIPPER.max_opening) / 0.04
        self.grip = CLOSE
        for _ in range(max_steps):
            if self.scene.gripper_command() >= target - 0.125:
                break
            yield self.action(self.scene.eef_pos())
        self.grip = 0.0

    def finish_closing(self) -> Actions:
        """Hold still with the gripper closing until its command is fully closed (none if it is already):
        robosuite's command moves 0.25 per env step (``preshape``)."""
        command = self.scene.gripper_command()
        self.grip = CLOSE
        yield from self.hold(int(np.ceil(max(1.0 - command, 0.0) / 0.25 - 1e-6)))

    def open_gripper(self, steps: int = GRIPPER.open_steps) -> Actions:
        self.grip = OPEN
        yield from self.hold(steps)

    def lift_to(self, z: float, max_steps: int = 80, speed: float | None = None) -> Actions:
        """Straight up (or down) to height ``z`` at the current xy."""
        xy = self.scene.eef_pos()[:2].copy()
        yield from self.move(
            np.array([xy[0], xy[1], z]), tol=0.01, rot_tol=np.pi, max_steps=max_steps, speed=speed
        )
