"""The annotated-clip schema: TensorDict keys, and the per-sample layout the learned modules consume.

Store rows (one per demo step, see docs/design.md):
    ("obs", "pixels")      V×3×H×W uint8, upright
    ("obs", "proprio")     P float32
    ("obs", "sim_state")   S float64, flattened MuJoCo state (absent for plain videos)
    ("flow", "points")     V×L×K×2 float32, pixel units (u right, v down), points[:, 0] = grid
    ("flow", "visible")    V×L×K bool
    "language_instruction" str (NonTensor), "task_index" int64, "language_embedding" E float32
    "action" 7 float32, "action_mask" bool (False for action-free videos)
    "episode", "step" int64, ("next", "done"), "success" bool

Model samples (one per current frame t, built from a clip by ``flip_rl.data.clips``):
    ("history", "pixels")  B×h×V×3×H×W uint8    frames t-h+1 .. t (padded with frame 0 at the start)
    ("history", "proprio") B×h×P float32
    ("flow", "points")     B×V×L×K×2 float32    tracks of frame t's grid over frames t .. t+L-1
    ("flow", "visible")    B×V×L×K bool
    ("future", "pixels")   B×F×V×3×H×W uint8    frames t+1 .. t+F (padded with the last frame), F >= L
    "language_embedding"   B×E float32
    "action"               B×Ta×7 float32       actions at t .. t+Ta-1, "action_mask" B×Ta bool
    "task_index"           B int64
"""

from __future__ import annotations

import torch

PIXELS = ("obs", "pixels")
PROPRIO = ("obs", "proprio")
SIM_STATE = ("obs", "sim_state")
PIXELS_RENDERED = ("obs", "rendered")  # 1 bool: PIXELS holds this state's frames (False: zeros)
RENDER = "render"  # env input, 1 bool: render the cameras at the state this step reaches (envs.libero)
FIXTURE_POSE = ("obs", "fixture_pose")  # K×7 float64, the scene's jointless bodies (flip_rl.envs.fixtures)
FLOW_POINTS = ("flow", "points")
FLOW_VISIBLE = ("flow", "visible")
LANGUAGE = "language_instruction"
LANGUAGE_EMBEDDING = "language_embedding"
TASK_INDEX = "task_index"
ACTION = "action"
EXPERT_ACTION = "expert_action"  # 7 float32, a scripted expert's action at this state (the demo's label)
EXPERT_EXECUTED_ACTION = "expert_executed_action"  # 7 float32, that action with exploration noise added
ACTION_MASK = "action_mask"
EPISODE = "episode"
STEP = "step"
DONE = ("next", "done")
SUCCESS = "success"
INIT_STATE_ID = "init_state_id"  # 1 int64, the env's init state of this episode (flip_rl.envs.libero)
STEP_COUNT = "step_count"  # 1 int64, steps since the episode's reset (TorchRL's StepCounter; 0 at the reset)
TRAJ_IDS = ("collector", "traj_ids")  # int64, the TorchRL collector's trajectory id of each step

HISTORY_PIXELS = ("history", "pixels")
HISTORY_PROPRIO = ("history", "proprio")
FUTURE_PIXELS = ("future", "pixels")
HISTORY_LATENTS = ("history", "latents")  # B×h×V×C×h'×w' scaled autoencoder latents of the history
FUTURE_LATENTS = ("future", "latents")  # B×L×V×C×h'×w'

# Value (LIV) training samples (flip_rl.data.value_samples)
LIV_START = ("liv", "start")  # B×c×3×H×W uint8, state at the sub-trajectory start
LIV_GOAL = ("liv", "goal")  # B×c×3×H×W uint8, state at the episode's last step
LIV_PAIR = ("liv", "pair")  # B×(c+k)×3×H×W uint8, adjacent states s_i = [:c], s_i+k = [k:]
LIV_EPISODE = ("liv", "episode")  # B int64
LIV_STEP = ("liv", "step")  # B int64, the current step i
LIV_START_STEP = ("liv", "start_step")  # B int64

# What the learned modules write (their default out_keys; every module takes in_keys / out_keys)
PRED_FLOW_POINTS = ("pred_flow", "points")  # B×V×L×K×2 px, action module
PRED_FLOW_SCALE = ("pred_flow", "scale")  # B×V×(L-1)×K px per step
PRED_FLOW_DIRECTION = ("pred_flow", "direction")  # B×V×(L-1)×K×2 unit vectors
PRED_FLOW_VISIBLE = ("pred_flow", "visible")  # B×V×L×K bool: the predicted point lies inside the image
PRED_FUTURE_PIXELS = ("pred_future", "pixels")  # B×L×V×3×H×W uint8, dynamics module
PRED_FUTURE_LATENTS = ("pred_future", "latents")  # B×L×V×C×h'×w'
STATE_VALUE = "state_value"  # B×1, value module

# The world-model env and the planners (per env row)
QUERY_POINTS = ("query", "points")  # V×K×2 px, the points the flows start from
CLIP_PIXELS = ("clip", "pixels")  # L×V×3×H×W uint8, the clip the last step generated
CLIP_LATENTS = ("clip", "latents")  # L×V×C×h'×w', a lazily stepped clip
PLANNER_SEED = ("planner", "seed")  # int64 seed of a row's dynamics noise
REWARD = "reward"
FLOW_PRIOR = ("prior", "flow")  # V×L×K×2 px, the proposal flow a sampling planner perturbs
PLAN_FLOW = ("plan", "flow")  # V×L×K×2, first flow of the plan
PLAN_FLOWS = ("plan", "flows")  # H×V×L×K×2
PLAN_VIDEO = ("plan", "video")  # L×V×3×H×W uint8, first clip of the plan
PLAN_VIDEOS = ("plan", "videos")  # H×L×V×3×H×W
PLAN_VALUES = ("plan", "values")  # H
PLAN_RETURN = ("plan", "return")  # scalar

ACTION_DIM = 7


def grid_points(grid: int, height: int, width: int) -> torch.Tensor:
    """Uniform grid×grid query points at cell centres, pixel units (u, v) → (grid·grid)×2, row-major."""
    us = (torch.arange(grid, dtype=torch.float32) + 0.5) * (width / grid)
    vs = (torch.arange(grid, dtype=torch.float32) + 0.5) * (height / grid)
    v, u = torch.meshgrid(vs, us, indexing="ij")
    return torch.stack([u.flatten(), v.flatten()], dim=-1)
