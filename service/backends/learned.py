"""The learned segmenter (``ARAS_SEGMENTER=learned``): SegNet (``segnet``), trained on simulated frames only.

The network runs at its small internal size, on the input window and, where the weights' card names one, on the
far window too, at twice the scale (``segnet.FAR_WINDOW``); inside the far window its view replaces the input
window's. For each label asked for, the margin of its classes' probability over the best other class is resized to
the frame, and its connected regions where that margin is positive become Segments, their confidence c_conf the
labels' mean probability over the region. With
metric depth, the relief rule's potholes (``relief``) and the network's are merged: a region of their union is one
pothole, with the higher of the two confidences, so a hole both find is never counted twice.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import torch

from service.backends.base import MetricDepth, Segment, SegmentRequest
from service.backends.classical import cue_kinds
from service.backends.relief import find_depressions
from service.backends.segnet import (
    CLASSES,
    far_box,
    fused_for_inference,
    input_rows,
    load_weights,
    window_inputs,
)
from service.core.masks import frame_components
from service.settings import Precision

DEFAULT_WEIGHTS = Path(__file__).with_name("weights") / "segnet.pt"
"""The shipped weights, trained on simulated frames only; their model card is ``segnet.json`` beside them."""
POTHOLE, WATER_FILLED, PUDDLE, GRAVEL, CONE, SIGN = range(1, len(CLASSES))
_KIND_CLASSES = {"pothole": (POTHOLE, WATER_FILLED), "puddle": (PUDDLE,), "gravel": (GRAVEL,), "traffic cone": (CONE,)}
_MIN_PIXELS = 4


def label_classes(label: str) -> tuple[int, ...]:
    """The network's classes a label asks for: those of its cue kinds (``cue_kinds``), a water-filled pothole's
    own class for that label, and the sign class for any sign; () when it names none."""
    kinds = cue_kinds(label)
    if set(kinds) == {"pothole", "puddle"}:
        return (WATER_FILLED,)
    classes = [index for kind in kinds for index in _KIND_CLASSES.get(kind, ())]
    if "sign" in (word.removesuffix("s") for word in label.lower().split()):
        classes.append(SIGN)
    return tuple(classes)


def claim_classes(labels: Sequence[str]) -> dict[str, tuple[int, ...]]:
    """Each class for one label only, the most specific one asking for it ("water-filled pothole" before
    "pothole"), so that no pixel is reported twice; labels left with no class are left out."""
    claimed: set[int] = set()
    answer: dict[str, tuple[int, ...]] = {}
    for label in sorted(dict.fromkeys(labels), key=lambda name: len(label_classes(name))):
        mine = tuple(index for index in label_classes(label) if index not in claimed)
        if mine:
            answer[label] = mine
            claimed.update(mine)
    return answer


class LearnedSegmenter:
    """BatchSegmenter protocol on the trained network; one Segment per connected region of a requested label's
    classes. A batch of frames goes through the network in one forward pass (what a GPU worker gains from)."""

    name = "segnet (trained on simulated frames only)"

    def __init__(
        self, weights: str | Path = DEFAULT_WEIGHTS, device: str = "cpu", precision: Precision = "auto"
    ) -> None:
        loaded = load_weights(weights)  # a ModelLoadError naming the file fails the worker's load, so /readyz 503
        self.card = loaded.card
        self.input_size, self.input_top, self.far_window = loaded.input_size, loaded.input_top, loaded.far_window
        self.device = torch.device(device)
        self.dtype = inference_dtype(self.device, precision)
        # Channels-last (NHWC) weights and inputs: the same outputs, in about a tenth less time on this CPU (its
        # convolution kernels are laid out for it, as cuDNN's are on a GPU).
        model = fused_for_inference(loaded.model)
        self.model = model.to(self.device, self.dtype, memory_format=torch.channels_last)

    @torch.inference_mode()
    def probabilities(self, frames: Sequence[tuple[np.ndarray, MetricDepth | None]]) -> list[Views]:
        """Each frame's class probabilities over its input window and far window, in one forward pass."""
        inputs, boxes = [], []
        for frame, depth in frames:
            height = height_above_plane(depth)
            inputs += window_inputs(frame, height, self.input_size, self.input_top, self.far_window)
            if self.far_window is not None:
                boxes.append(far_box(frame.shape[:2], self.far_window))
        batch = torch.from_numpy(np.stack(inputs)).to(self.device, self.dtype, memory_format=torch.channels_last)
        probs = self.model(batch).softmax(1).cpu().numpy()  # the logits come out in float32 at any precision
        if self.far_window is None:
            return [Views(window) for window in probs]
        return [Views(probs[2 * index], (probs[2 * index + 1], box)) for index, box in enumerate(boxes)]

    def segment(self, frame: np.ndarray, labels: Sequence[str], depth: MetricDepth | None = None) -> list[Segment]:
        return self.segment_batch([SegmentRequest(frame, labels, depth)])[0]

    def row_scale(self, frame_shape: tuple[int, int]) -> float:
        """The network's input rows over the frame's rows in its input window. The far window has twice as many;
        the sight limit (``service/core/sight.py``) reads the coarser, so it holds the bike's speed to a range the
        input window alone resolves: conservative where the road ahead lies in the far window."""
        window = input_rows(frame_shape[0], self.input_top)
        return min(1.0, self.input_size[1] / max(window.stop - window.start, 1))

    def segment_batch(self, requests: Sequence[SegmentRequest]) -> list[list[Segment]]:
        wanted = [claim_classes(request.labels) for request in requests]
        asked = [index for index, classes in enumerate(wanted) if classes]
        found: list[list[Segment]] = [[] for _ in requests]
        if asked:
            probs = self.probabilities([(requests[index].frame, requests[index].depth) for index in asked])
            for index, views in zip(asked, probs):
                found[index] = _segments(requests[index], wanted[index], views, self.input_top)
        return found


def inference_dtype(device: torch.device, precision: Precision) -> torch.dtype:
    """The network's precision on ``device``. ``auto`` is bfloat16 on a CPU that computes it natively (AVX512-BF16
    or AMX), where the convolutions take about 0.6× their float32 time at the same labels (docs/SEGMENTER.md), and
    float32 elsewhere: a CPU without it only emulates bfloat16, slower than float32, and a GPU runs the float32 the
    weights were scored in."""
    if precision != "auto":
        return getattr(torch, precision)
    # torch's own CPU checks, private: a torch build without them counts as no native bfloat16.
    checks = (getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"))
    native = device.type == "cpu" and any(check is not None and check() for check in checks)
    return torch.bfloat16 if native else torch.float32


@dataclass(frozen=True)
class Views:
    """One frame's values (class probabilities, or what is derived from them) over its input window and, with a far
    window, over that."""

    window: np.ndarray
    far: tuple[np.ndarray, tuple[slice, slice]] | None = None
    """The far window's values and its rows and columns in the frame."""

    def map(self, values: Callable[[np.ndarray], np.ndarray]) -> Views:
        """Each view's values mapped by ``values``, in the same views."""
        return Views(values(self.window), None if self.far is None else (values(self.far[0]), self.far[1]))

    def any_positive(self) -> bool:
        return bool((self.window > 0).any() or (self.far is not None and (self.far[0] > 0).any()))

    def at_frame(self, shape: tuple[int, int], top: float) -> np.ndarray:
        """The views resized to a frame of ``shape``: the input window's below its ``top`` (0 above), the far
        window's inside it."""
        rows = input_rows(shape[0], top)
        size = (shape[1], rows.stop - rows.start)
        frame = np.pad(cv2.resize(self.window, size, interpolation=cv2.INTER_LINEAR), ((rows.start, 0), (0, 0)))
        if self.far is not None:
            values, (far_rows, far_cols) = self.far
            far_size = (far_cols.stop - far_cols.start, far_rows.stop - far_rows.start)
            frame[far_rows, far_cols] = cv2.resize(values, far_size, interpolation=cv2.INTER_LINEAR)
        return frame


def height_above_plane(depth: MetricDepth | None) -> np.ndarray | None:
    """Metres above the frame's fitted road plane, NaN where unknown; None without depth or a plane."""
    geometry = None if depth is None else depth.geometry
    if geometry is None:
        return None
    height = geometry.height.numpy().copy()
    height[~geometry.valid.numpy()] = np.nan
    return height


def _segments(request: SegmentRequest, wanted: dict[str, tuple[int, ...]], views: Views, top: float) -> list[Segment]:
    """One Segment per connected region of each wanted label's classes in a frame's probabilities ``views``
    (``top`` of its rows left out above the input window)."""
    frame, depth = request.frame, request.depth
    segments = []
    for label, indices in wanted.items():
        margin = views.map(partial(_margin, indices=indices))
        relief = []
        if POTHOLE in indices and depth is not None:
            relief = [(hole.mask, hole.strength) for hole in find_depressions(depth)]
        if margin.any_positive():
            # The margin over the best other class is resized, not the labels: region edges then fall between
            # the internal pixels. Only a label the network found anywhere is resized at all.
            mask = margin.at_frame(frame.shape[:2], top) > 0
            confidence = views.map(partial(_group, indices=indices)).at_frame(frame.shape[:2], top)
        elif relief:
            mask, confidence = np.zeros(frame.shape[:2], dtype=bool), np.zeros(frame.shape[:2], np.float32)
        else:
            continue
        segments += [Segment(label, region, score) for region, score in _regions(mask, confidence, relief)]
    return segments


def _group(probs: np.ndarray, indices: tuple[int, ...]) -> np.ndarray:
    """The probability of any of a label's classes, per pixel of (classes, h, w) ``probs``."""
    return probs[list(indices)].sum(axis=0)


def _margin(probs: np.ndarray, indices: tuple[int, ...]) -> np.ndarray:
    """How far the label's classes' probability is above the best other class's: positive where the label wins."""
    return _group(probs, indices) - np.delete(probs, indices, axis=0).max(axis=0)


def _regions(
    mask: np.ndarray, confidence: np.ndarray, extra: Sequence[tuple[np.ndarray, float]]
) -> list[tuple[np.ndarray, float]]:
    """The connected regions of ``mask`` united with ``extra`` regions, each with the higher of the network's mean
    confidence over its pixels of ``mask`` and the strengths of the ``extra`` regions in it."""
    union = mask.copy()
    for region, _ in extra:
        union |= region
    count, components, stats = frame_components(union)
    regions = []
    for index in range(1, count):
        if stats[index, cv2.CC_STAT_AREA] < _MIN_PIXELS:
            continue
        region = components == index
        found = region & mask
        score = float(confidence[found].mean()) if found.any() else 0.0
        score = max([score, *(strength for other, strength in extra if (other & region).any())])
        regions.append((region, score))
    return regions
