"""The proprioception vector and its correspondence with LIBERO's HDF5 low-dimensional observations.

``("obs","proprio")`` is 15 float32 values, the concatenation LIBERO's demo files store per step:

    [0:7]   joint_states    robot0_joint_pos (rad)
    [7:9]   gripper_states  robot0_gripper_qpos (m)
    [9:12]  ee_pos          robot0_eef_pos (m, world)
    [12:15] ee_ori          robot0_eef_quat as an axis-angle vector (rad)

so ``proprio == concat(joint_states, gripper_states, ee_states)`` for LIBERO's files.
Quaternions follow robosuite's (x, y, z, w) order.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

PROPRIO_LAYOUT: tuple[tuple[str, int], ...] = (
    ("joint_states", 7),
    ("gripper_states", 2),
    ("ee_pos", 3),
    ("ee_ori", 3),
)
PROPRIO_DIM = sum(n for _, n in PROPRIO_LAYOUT)


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """(…, 4) xyzw unit quaternions → (…, 3) axis-angle vectors, as robosuite computes them (angle = 2·acos w)."""
    q = np.asarray(quat, dtype=np.float64)
    w = np.clip(q[..., 3], -1.0, 1.0)
    angle = 2.0 * np.arccos(w)
    s = np.sqrt(np.maximum(1.0 - w * w, 0.0))
    safe = s > 1e-12
    scale = np.where(safe, angle / np.where(safe, s, 1.0), 2.0)  # small angle: axis·angle ≈ 2·xyz
    return q[..., :3] * scale[..., None]


def axisangle2quat(vec: np.ndarray) -> np.ndarray:
    """(…, 3) axis-angle vectors → (…, 4) xyzw unit quaternions."""
    v = np.asarray(vec, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    safe = angle > 1e-12
    axis = v / np.where(safe, angle, 1.0)
    half = angle / 2.0
    xyz = np.where(safe, axis * np.sin(half), v / 2.0)
    return np.concatenate([xyz, np.cos(half)], axis=-1)


def proprio_from_raw_obs(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """LIBERO's observation dict (one step) → the 15-D float32 proprio vector above."""
    return np.concatenate(
        [
            np.asarray(obs["robot0_joint_pos"], dtype=np.float64).reshape(7),
            np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64).reshape(2),
            np.asarray(obs["robot0_eef_pos"], dtype=np.float64).reshape(3),
            quat2axisangle(np.asarray(obs["robot0_eef_quat"], dtype=np.float64).reshape(4)),
        ]
    ).astype(np.float32)


def lowdim_from_proprio(proprio: np.ndarray) -> dict[str, np.ndarray]:
    """``T×15`` proprio → LIBERO's HDF5 low-dim datasets (float64): the obs/ keys and ``robot_states``.

    ``robot_states`` is LIBERO's ``get_robot_state_vector``: gripper qpos (2), eef pos (3), eef quat (4).
    """
    p = np.asarray(proprio, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != PROPRIO_DIM:
        raise ValueError(f"proprio must be T×{PROPRIO_DIM}, got shape {p.shape}")
    out: dict[str, np.ndarray] = {}
    start = 0
    for name, n in PROPRIO_LAYOUT:
        out[name] = p[:, start : start + n]
        start += n
    out["ee_states"] = np.concatenate([out["ee_pos"], out["ee_ori"]], axis=1)
    out["robot_states"] = np.concatenate(
        [out["gripper_states"], out["ee_pos"], axisangle2quat(out["ee_ori"])], axis=1
    )
    return out


def proprio_from_lowdim(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """LIBERO's HDF5 obs/ datasets (``T×…``) → ``T×15`` float32 proprio."""
    return np.concatenate(
        [np.asarray(obs[name], dtype=np.float64).reshape(-1, n) for name, n in PROPRIO_LAYOUT], axis=1
    ).astype(np.float32)
