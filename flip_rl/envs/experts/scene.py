"""Read-only privileged view of a LIBERO scene: object poses, boxes, regions, joints, the end-effector.

Everything is read from ``env.env.sim`` on every call, because ``env.reset()`` rebuilds the simulator.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flip_rl.envs.experts.geometry import Box, object_box

EEF_SITE = "gripper0_grip_site"


class Scene:
    """Privileged state of a LIBERO ``OffScreenRenderEnv``/``ControlEnv`` (``env.env`` is robosuite's)."""

    def __init__(self, env: Any):
        self.env = env

    @property
    def task_env(self) -> Any:
        """The robosuite/LIBERO problem env."""
        return self.env.env

    @property
    def sim(self) -> Any:
        return self.env.env.sim

    # --- objects -------------------------------------------------------------------------------------
    def body_id(self, name: str) -> int:
        ids = self.task_env.obj_body_id
        if name not in ids:
            raise KeyError(f"object {name!r} not in scene; have {sorted(ids)}")
        return int(ids[name])

    def pos(self, name: str) -> np.ndarray:
        """Body origin (3,) of object ``name`` (what LIBERO's predicates test), m."""
        return np.array(self.sim.data.body_xpos[self.body_id(name)], dtype=np.float64)

    def rot(self, name: str) -> np.ndarray:
        """Body rotation (3, 3) of object ``name``."""
        return np.array(self.sim.data.body_xmat[self.body_id(name)], dtype=np.float64).reshape(3, 3)

    def box(self, name: str) -> Box:
        """Oriented collision-geom box of object ``name``."""
        return object_box(self.sim, self.body_id(name))

    def objects(self) -> list[str]:
        return list(self.task_env.obj_body_id)

    # --- regions (sites) ------------------------------------------------------------------------------
    def has_site(self, name: str) -> bool:
        return name in self.task_env.object_sites_dict

    def site_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.get_site_xpos(name), dtype=np.float64)

    def site_rot(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.get_site_xmat(name), dtype=np.float64).reshape(3, 3)

    def site_half(self, name: str) -> np.ndarray:
        """Half sizes (3,) of region ``name`` in its own frame (LIBERO's ``SiteObject.size``)."""
        return np.abs(np.asarray(self.task_env.object_sites_dict[name].size, dtype=np.float64))

    def region_box(self, name: str) -> Box:
        """Region ``name`` as an oriented box."""
        return Box(center=self.site_pos(name), rotation=self.site_rot(name), half=self.site_half(name))

    def site_parent(self, name: str) -> str | None:
        return getattr(self.task_env.object_sites_dict[name], "parent_name", None)

    # --- joints ---------------------------------------------------------------------------------------
    def joint_qpos(self, joint: str) -> float:
        model = self.sim.model
        return float(self.sim.data.qpos[model.get_joint_qpos_addr(joint)])

    def object_joints(self, name: str) -> list[str]:
        obj = self.task_env.get_object(name)
        return list(getattr(obj, "joints", []))

    def body_named(self, name: str) -> int:
        """Id of the MuJoCo body called exactly ``name``."""
        return int(self.sim.model.body_name2id(name))

    def body_pos_named(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.body_named(name)], dtype=np.float64)

    # --- robot ----------------------------------------------------------------------------------------
    def eef_pos(self) -> np.ndarray:
        return np.array(self.sim.data.get_site_xpos(EEF_SITE), dtype=np.float64)

    def eef_rot(self) -> np.ndarray:
        return np.array(self.sim.data.get_site_xmat(EEF_SITE), dtype=np.float64).reshape(3, 3)

    def eef_yaw(self) -> float:
        """Yaw (rad) of the end-effector's x axis about world z."""
        rot = self.eef_rot()
        return float(np.arctan2(rot[1, 0], rot[0, 0]))

    def gripper_width(self) -> float:
        """Distance between the two finger joints' openings (m); ~0.08 open, ~0 closed on nothing."""
        robot = self.task_env.robots[0]
        q = self.sim.data.qpos[robot._ref_gripper_joint_pos_indexes]
        return float(q[0] - q[1])

    def gripper_command(self) -> float:
        """robosuite's integrated gripper command, -1 (open) .. +1 (closed); it moves 0.25 per env step (0 after
        a reset, before the first step makes it two-sided)."""
        return float(self.task_env.robots[0].gripper.current_action[-1])

    def holds(self, name: str) -> bool:
        """True if both finger pads touch object ``name`` (robosuite's grasp test)."""
        env = self.task_env
        return bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=env.get_object(name)))

    def goal_met(self, name: str) -> bool:
        """True if the task has goal predicates about object ``name`` (LIBERO's ``goal_state`` entries whose
        first argument it is) and all of them hold now."""
        env = self.task_env
        goals = [g for g in env.parsed_problem["goal_state"] if len(g) > 1 and g[1] == name]
        return bool(goals) and all(env._eval_predicate(g) for g in goals)

    def success(self) -> bool:
        return bool(self.task_env._check_success())
