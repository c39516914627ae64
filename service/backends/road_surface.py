"""Where the road ends: the embedded default's road surface, from classical computer vision (a colour rule; not a
learned model and not a VLM).

Asphalt is grey, and what lies beside a road mostly is not: a shoulder of dirt or stone is brown, a verge green.
On a frame blurred and analysed at ``_WORK_WIDTH`` px wide, a pixel is asphalt-grey when its Lab chroma is at most
``MAX_ASPHALT_CHROMA``. In the simulator's frames (every shipped scenario, JPEG at 62–94 % quality, sensor noise and
tree shadows), asphalt's chroma is at most 3.2 at its 95th percentile, a shoulder's at least 5.0 at its 5th and
grass's at least 15. Lane paint and a pothole's dark bowl are grey too.

The road is the grey region with the most pixels along the bottom of the frame, the ground just ahead of the bike.
Each image row across a road is one stretch of it, so the road is filled in from the region's first to its last
pixel on every row: a puddle's sky-blue reflection, a cone or a gravel patch inside the road stays road (the
hazards are costed on their own). Off the road is every other pixel on the rows the road reaches; above its
farthest row nothing is known, and nothing is marked.

Known blind spots: a colour cast (a camera's white balance, low sun) makes asphalt look coloured, and grey concrete
shoulders, kerbs and pavements look like asphalt.
"""

from __future__ import annotations

import cv2
import numpy as np

from service.backends.cues import chroma_squared

SOURCE = "classical-cv"
"""How the road was found, as the API reports it."""
MAX_ASPHALT_CHROMA = 4.0
_WORK_WIDTH = 320
_BLUR_SIGMA = 1.5
"""At the working width: enough to average sensor noise and JPEG's chroma blocks out of the asphalt."""
_BOTTOM_ROWS = 0.1
"""Fraction of the frame's height, at its bottom, where the road must be seen."""
_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))


def off_road_mask(frame: np.ndarray) -> np.ndarray | None:
    """(H, W) bool: the pixels of an (H, W, 3) uint8 BGR frame known to lie off the road surface; None when no road
    is seen just ahead of the bike (then nothing is known)."""
    height, width = frame.shape[:2]
    work = frame
    if width > _WORK_WIDTH:
        size = (_WORK_WIDTH, max(1, round(height * _WORK_WIDTH / width)))
        work = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
    lab = cv2.cvtColor(cv2.GaussianBlur(work, (0, 0), _BLUR_SIGMA), cv2.COLOR_BGR2Lab)
    grey = (chroma_squared(lab) <= MAX_ASPHALT_CHROMA**2).astype(np.uint8)
    grey = cv2.morphologyEx(grey, cv2.MORPH_OPEN, _KERNEL)  # isolated grey specks in a verge are not road
    count, labels = cv2.connectedComponents(grey, connectivity=4)
    bottom = labels[-max(1, round(_BOTTOM_ROWS * labels.shape[0])) :]
    seen = np.bincount(bottom.ravel(), minlength=count)[1:]
    if count < 2 or seen.max() == 0:
        return None
    road = labels == 1 + int(seen.argmax())
    rows = np.flatnonzero(road.any(axis=1))
    first = road.argmax(axis=1)
    last = road.shape[1] - 1 - road[:, ::-1].argmax(axis=1)
    columns = np.arange(road.shape[1])
    filled = (columns >= first[:, None]) & (columns <= last[:, None])
    off = ~filled
    off[: rows[0]] = False  # above the road's farthest row nothing is known
    if off.shape != (height, width):
        off = cv2.resize(off.view(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST).astype(bool)
    return off
