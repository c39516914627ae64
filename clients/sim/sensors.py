"""Depth sensor models: what the bike's depth sensor reports of the renderer's exact depth (``--depth``).

* ``ideal``: the exact z-depth, as CARLA's depth camera gives it (the paper's set-up, and the default).
* ``stereo``: a stereo pair's block matcher. Depth is ``z = f·B / d`` for disparity ``d``, so a disparity error of
  σ_d pixels gives ``σ_z ≈ z²·σ_d / (f·B)``. The error is drawn on a grid of matching windows (``window_px``) and
  interpolated between them, since neighbouring pixels share most of a window and so most of its error. Matching
  fails, and the pixel has no depth, where the sky is seen, where the image has too little texture in the window
  (a local contrast below ``min_texture``), and beyond ``max_range_m`` (a disparity under ``min_disparity_px``).
* ``none``: no depth sensor at all, as on a bike with one camera: the service gets RGB only.

Presets (``STEREO_PRESETS``). ``zed2``: Stereolabs ZED 2, baseline 0.12 m (its datasheet; depth range up to 20 m),
σ_d = 0.1 px, an assumed sub-pixel matching accuracy. ``automotive``: a roof-rig of the KITTI kind, baseline 0.54 m
(Geiger et al., "Are we ready for autonomous driving? The KITTI vision benchmark suite", CVPR 2012), σ_d = 0.25 px,
an assumed accuracy of semi-global matching on road scenes (Hirschmüller, "Stereo processing by semiglobal matching
and mutual information", TPAMI 2008, reports errors of this order). ``stereo`` alone is ``zed2``. The focal length
is the frame's own (its intrinsics), so the error also depends on the generated camera's resolution and field of view.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

DepthModel = Literal["ideal", "stereo", "stereo-automotive", "none"]
DEPTH_MODELS: tuple[DepthModel, ...] = ("ideal", "stereo", "stereo-automotive", "none")


@dataclass(frozen=True)
class StereoSensor:
    baseline_m: float
    disparity_sigma_px: float
    window_px: int = 9
    min_texture: float = 1.5
    """Grey-level standard deviation in a matching window below which matching fails."""
    min_disparity_px: float = 1.0

    def max_range_m(self, fx: float) -> float:
        return fx * self.baseline_m / self.min_disparity_px

    def measure(self, depth: np.ndarray, image: np.ndarray, fx: float, rng: np.random.Generator) -> np.ndarray:
        """The sensor's depth (metres, 0 = none) of the exact ``depth`` seen in the BGR ``image``."""
        height, width = depth.shape
        grid = (max(2, -(-height // self.window_px) + 1), max(2, -(-width // self.window_px) + 1))
        coarse = rng.standard_normal(grid).astype(np.float32) * self.disparity_sigma_px
        error = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_LINEAR)
        # Bilinear interpolation of independent draws shrinks their spread; scale it back to σ_d.
        error *= self.disparity_sigma_px / max(float(error.std()), 1e-9)
        focal_baseline = fx * self.baseline_m
        seen = depth > 0
        disparity = np.where(seen, focal_baseline / np.where(seen, depth, 1.0), 0.0) + error
        measured = np.where(disparity >= self.min_disparity_px, focal_baseline / np.maximum(disparity, 1e-6), 0.0)
        measured[~seen | (self._texture(image) < self.min_texture)] = 0.0
        return measured.astype(np.float32)

    def _texture(self, image: np.ndarray) -> np.ndarray:
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
        size = (self.window_px, self.window_px)
        mean = cv2.blur(grey, size)
        return np.sqrt(np.maximum(cv2.blur(grey * grey, size) - mean * mean, 0.0))


STEREO_PRESETS = {
    "stereo": StereoSensor(baseline_m=0.12, disparity_sigma_px=0.1),
    "stereo-automotive": StereoSensor(baseline_m=0.54, disparity_sigma_px=0.25),
}


def sensed_depth(
    model: DepthModel, depth: np.ndarray, image: np.ndarray, fx: float, rng: np.random.Generator
) -> np.ndarray | None:
    """What the depth sensor of ``model`` reports (None: there is none)."""
    if model == "none":
        return None
    if model == "ideal":
        return depth
    return STEREO_PRESETS[model].measure(depth, image, fx, rng)
