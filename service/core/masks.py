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


def frame_components(mask: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """``cv2.connectedComponentsWithStats(mask, connectivity=8)`` of an (H, W) bool mask: the same count, (H, W)
    labels and stats of every component, but labelled on the window that holds the mask's pixels (the
    background's row 0 of the stats covers that window only). OpenCV's stats cost as much for a background pixel
    as for a component's: labelled whole, a sparse 640x360 mask costs about a millisecond."""
    labels = np.zeros(mask.shape, dtype=np.int32)
    window = bounding_window(mask)
    if window is None:
        return 1, labels, np.zeros((1, 5), dtype=np.int32)
    # From an even row and column: OpenCV numbers components in the scan order of 2x2 blocks, so they keep theirs.
    rows, cols = (slice(part.start & ~1, part.stop) for part in window)
    count, window_labels, stats, _ = cv2.connectedComponentsWithStats(mask[rows, cols].view(np.uint8), connectivity=8)
    labels[rows, cols] = window_labels
    stats[:, cv2.CC_STAT_LEFT] += cols.start
    stats[:, cv2.CC_STAT_TOP] += rows.start
    return count, labels, stats
