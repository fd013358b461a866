"""Construction of LIBERO's own (robosuite) env with or without cameras, anti-aliasing applied."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from flip_rl.envs.rendering import ensure_mujoco_gl, set_antialias


def make_raw_env(
    bddl_file: str,
    *,
    image_size: int = 64,
    views: Sequence[str] = ("agentview", "robot0_eye_in_hand"),
    camera_obs: bool = True,
    offscreen: bool | None = None,
    depth: bool = False,
    segmentation: bool = False,
    antialias: bool = False,
    horizon: int = 10_000,
    **env_kwargs: Any,
) -> Any:
    """LIBERO's ``ControlEnv`` (OSC_POSE Panda) for a BDDL file.

    ``views=()`` (or ``camera_obs=False`` with ``offscreen=False``) builds no offscreen renderer at all:
    stepping then costs physics only (~16 ms/step on LIBERO-10). ``offscreen`` defaults to "any views".
    The episode horizon is handled by the caller (``ignore_done``); ``horizon`` only bounds robosuite.
    """
    ensure_mujoco_gl()
    from libero.libero.envs.env_wrapper import ControlEnv

    views = list(views)
    if offscreen is None:
        offscreen = bool(views)
    if camera_obs and not views:
        camera_obs = False
    env = ControlEnv(
        bddl_file_name=bddl_file,
        camera_names=views if views else ["agentview"],
        camera_heights=int(image_size),
        camera_widths=int(image_size),
        camera_depths=bool(depth and camera_obs),
        camera_segmentations="element" if (segmentation and camera_obs) else None,
        use_camera_obs=bool(camera_obs),
        has_renderer=False,
        has_offscreen_renderer=bool(offscreen),
        ignore_done=True,
        horizon=int(horizon),
        **env_kwargs,
    )
    if offscreen:
        set_antialias(env.sim, antialias)
    return env
