"""Boolean image masks: the window that holds one, so that work on a hazard touches its pixels and not the frame."""

from __future__ import annotations

import cv2
import numpy as np
import torch

Window = tuple[slice, slice]
"""``(rows, cols)`` of an (H, W) image."""


def bounding_window(mask: np.ndarray | torch.Tensor) -> Window | None:
    """The smallest window holding every nonzero pixel of an (H, W) mask; None when it has none."""
    if isinstance(mask, torch.Tensor) and mask.device.type != "cpu":
        as_bytes = (mask != 0).view(torch.uint8)  # byte reductions: bool ones are slow
        rows, cols = (torch.nonzero(as_bytes.amax(dim=axis)).flatten().tolist() for axis in (1, 0))
    else:  # numpy's reductions are many times faster than torch's on a CPU tensor (shared memory, no copy)
        array = mask.numpy() if isinstance(mask, torch.Tensor) else mask
        rows, cols = (np.flatnonzero(array.any(axis=axis)).tolist() for axis in (1, 0))
    if not rows:
        return None
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def component_window(stats: np.ndarray) -> Window:
    """The window of a connected component from its row of ``cv2.connectedComponentsWithStats`` stats."""
    left, top, width, height = (
        int(stats[key]) for key in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT)
    )
    return slice(top, top + height), slice(left, left + width)
