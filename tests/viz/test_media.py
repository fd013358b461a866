"""viz.media: a tensor's 3×H×W frame becomes the H×W×3 uint8 array the writers take."""

from __future__ import annotations

import numpy as np
import torch

from flip_rl.viz.media import frame_to_hwc, write_png


def test_frame_to_hwc_is_channel_last_and_upscales_by_blocks(tmp_path):
    frame = torch.arange(3 * 2 * 4, dtype=torch.uint8).view(3, 2, 4)
    img = frame_to_hwc(frame)
    assert img.shape == (2, 4, 3) and img.dtype == np.uint8 and img.flags.c_contiguous
    assert np.array_equal(img, frame.permute(1, 2, 0).numpy())
    big = frame_to_hwc(frame, scale=3)
    assert big.shape == (6, 12, 3)
    assert np.array_equal(big, np.repeat(np.repeat(img, 3, axis=0), 3, axis=1))
    assert write_png(tmp_path / "f.png", big).is_file()
