"""A CoTracker adapter for users who have CoTracker locally (nothing is ever downloaded).

    tracker = CoTrackerAdapter("/path/to/co-tracker")                 # a torch.hub dir (has hubconf.py)
    tracker = CoTrackerAdapter("/path/to/scaled_offline.pth")         # a checkpoint (needs `cotracker` importable)
    tracker = CoTrackerAdapter(model=my_predictor)                    # any callable with CoTracker's contract

CoTracker's predictor contract: ``tracks, visibility = model(video, queries=queries)`` with ``video``
B×T×3×H×W float in [0, 255], ``queries`` B×N×3 rows of ``(frame, x, y)``, ``tracks`` B×T×N×2 and
``visibility`` B×T×N. CoTracker puts pixel centres at integer coordinates; flip_rl at +0.5 (converted here).
Each frame's grid is tracked in its own window of L frames (the last frame repeated past the end, where the
track is then held still exactly), windows batched ``window_batch`` at a time.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from flip_rl.annotate.grid import query_grid
from flip_rl.annotate.tracks import check_frames, check_horizon, future_index, tracks_td
from flip_rl.errors import InputError


def load_cotracker(path: str | os.PathLike, model_name: str = "cotracker3_offline") -> Callable:
    """A CoTracker predictor from a local torch.hub directory (its ``hubconf.py``; weights from a ``*.pth``
    inside it, never from the network) or from a checkpoint file (with the ``cotracker`` package installed,
    or a whole pickled model)."""
    path = Path(path)
    if path.is_dir():
        if not (path / "hubconf.py").exists():
            raise InputError(
                f"CoTracker path {str(path)!r}: a directory must be a torch.hub dir with hubconf.py"
            )
        model = torch.hub.load(str(path), model_name, source="local", pretrained=False)
        ckpts = sorted(path.rglob("*.pth"))
        if not ckpts:
            raise InputError(f"CoTracker path {str(path)!r}: no *.pth weights inside (nothing is downloaded)")
        state = torch.load(ckpts[0], map_location="cpu")
        state = state.get("model", state) if isinstance(state, dict) else state
        inner = getattr(model, "model", model)
        inner.load_state_dict(state)
        return model.eval()
    if not path.is_file():
        raise InputError(
            f"CoTracker path {str(path)!r} does not exist (expected a torch.hub dir or a .pth file)"
        )
    obj = torch.load(path, map_location="cpu", weights_only=False)
    if isinstance(obj, torch.nn.Module):
        return obj.eval()
    try:
        from cotracker.predictor import CoTrackerPredictor
    except ImportError as e:
        raise InputError(
            f"CoTracker checkpoint {str(path)!r} needs the `cotracker` package (or pass its torch.hub dir)"
        ) from e
    return CoTrackerPredictor(checkpoint=str(path)).eval()


class CoTrackerAdapter:
    """The :class:`~flip_rl.annotate.tracker.Tracker` interface over a CoTracker predictor (module docstring)."""

    name = "cotracker"
    needs_states = False

    def __init__(
        self,
        path: str | os.PathLike | None = None,
        *,
        model: Callable | None = None,
        model_name: str = "cotracker3_offline",
        device: str = "cpu",
        window_batch: int = 8,
    ) -> None:
        if model is None:
            if path is None:
                raise InputError(
                    "the cotracker tracker needs --cotracker-path (a local torch.hub dir or checkpoint)"
                )
            model = load_cotracker(path, model_name)
        self.model = model.to(device) if isinstance(model, torch.nn.Module) else model
        self.device = device
        self.window_batch = int(window_batch)

    @torch.no_grad()
    def track_view(
        self, video: torch.Tensor, grid_uv: torch.Tensor, horizon: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """One view's frames T×3×H×W uint8 → points T×L×K×2, visible T×L×K."""
        t_len = video.shape[0]
        k = grid_uv.shape[0]
        fut = torch.from_numpy(future_index(t_len, horizon))  # T×L
        queries = torch.cat([torch.zeros(k, 1), grid_uv - 0.5], -1)  # (frame 0, x, y), CoTracker pixels
        points = np.empty((t_len, horizon, k, 2), np.float32)
        visible = np.empty((t_len, horizon, k), bool)
        for a in range(0, t_len, self.window_batch):
            ts = torch.arange(a, min(a + self.window_batch, t_len))
            clip = video[fut[ts]].float().to(self.device)  # B×L×3×H×W
            q = queries[None].expand(len(ts), k, 3).to(self.device)
            tracks, vis = self.model(clip, queries=q)
            tracks = tracks.float().cpu() + 0.5
            vis = vis.cpu()
            vis = vis > 0.5 if vis.dtype.is_floating_point else vis.bool()
            if tracks.shape != (len(ts), horizon, k, 2):
                raise InputError(
                    f"CoTracker returned tracks of shape {tuple(tracks.shape)}, expected B×L×K×2"
                )
            points[ts.numpy()], visible[ts.numpy()] = tracks.numpy(), vis.reshape(len(ts), horizon, k).numpy()
        # exact conventions: step 0 is the grid; past the last frame the track holds still
        points[:, 0], visible[:, 0] = grid_uv.numpy(), True
        last = np.minimum(np.arange(horizon)[None], (t_len - 1 - np.arange(t_len))[:, None])  # T×L
        rows = np.arange(t_len)[:, None]
        points, visible = points[rows, last], visible[rows, last]
        return points, visible

    def track(
        self,
        frames: torch.Tensor | np.ndarray,
        *,
        grid: int,
        horizon: int,
        states: Any = None,
    ) -> TensorDict:
        """``frames`` T×V×3×H×W uint8 → TensorDict[T] of FLOW_POINTS / FLOW_VISIBLE (``states`` ignored)."""
        check_horizon(horizon, grid)
        f = check_frames(frames)
        t_len, v_len, _, h, w = f.shape
        grid_uv = query_grid(grid, h, w)
        points = np.empty((t_len, v_len, horizon, grid * grid, 2), np.float32)
        visible = np.empty((t_len, v_len, horizon, grid * grid), bool)
        for v in range(v_len):
            points[:, v], visible[:, v] = self.track_view(f[:, v], grid_uv, horizon)
        return tracks_td(points, visible)
