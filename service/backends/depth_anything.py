"""Depth Anything: monocular depth from the frame, metric or relative as the checkpoint was trained."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from transformers import AutoImageProcessor, AutoModelForDepthEstimation

from service.backends.base import DepthMap
from service.backends.local_models import load_local, load_model

_SETTING = "ARAS_DEPTH_MODEL_PATH"
_MIN_DISPARITY = 1e-3
"""Disparity floor as a fraction of the frame's largest: relative depth is capped at 1000× the nearest pixel's, so
the sky and other zero-disparity pixels get a large finite depth instead of infinity."""


def relative_depth(disparity: np.ndarray) -> np.ndarray:
    """Relative depth (larger = farther) from a relative model's output, which is inverse depth up to scale.

    Depth is taken as 1 / disparity after scaling the frame's largest disparity to 1, so the nearest pixel is at
    depth 1 and the others in multiples of it, up to 1 / ``_MIN_DISPARITY``. Strictly decreasing in the disparity
    above the floor; the unknown shift of an affine-invariant disparity is ignored.
    """
    peak = max(float(disparity.max()), float(np.finfo(np.float32).tiny))
    return (1.0 / np.maximum(disparity / peak, _MIN_DISPARITY)).astype(np.float32)


class DepthAnythingEstimator:
    """DepthEstimator protocol on a local Depth Anything checkpoint.

    ``metric`` comes from the checkpoint's config (``depth_estimation_type``): metric models give metres as they are,
    relative models give inverse depth, turned into relative depth by ``relative_depth``. A config without the field
    (DPT-style checkpoints) is taken as relative, as DPT's output is inverse depth too.
    """

    name = "depth-anything"

    def __init__(self, model_path: str, device: str) -> None:
        self._processor = load_local(AutoImageProcessor.from_pretrained, model_path, _SETTING)
        self._model = load_model(AutoModelForDepthEstimation.from_pretrained, model_path, _SETTING, device)
        self.metric = getattr(self._model.config, "depth_estimation_type", "relative") == "metric"

    @torch.inference_mode()
    def estimate(self, frame: np.ndarray) -> DepthMap:
        height, width = frame.shape[:2]
        inputs = self._processor(images=cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), return_tensors="pt")
        outputs = self._model(**inputs.to(self._model.device, self._model.dtype))
        # Bicubic resize of the prediction to the frame; its squeeze() would also drop a 1-pixel side, hence reshape.
        predicted = self._processor.post_process_depth_estimation(outputs, target_sizes=[(height, width)])[0]
        raw = predicted["predicted_depth"].float().cpu().numpy().reshape(height, width)
        depth = raw if self.metric else relative_depth(raw)
        return DepthMap(depth=depth, metric=self.metric)
