"""The learned segmenter (``ARAS_SEGMENTER=learned``): SegNet (``segnet``), trained on simulated frames only.

The network runs at its small internal size. For each label asked for, the margin of its classes' probability
over the best other class is resized to the frame, and its connected regions where that margin is positive become
Segments, their confidence c_conf the labels' mean probability over the region. With
metric depth, the relief rule's potholes (``relief``) and the network's are merged: a region of their union is one
pothole, with the higher of the two confidences, so a hole both find is never counted twice.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from service.backends.base import MetricDepth, Segment, SegmentRequest
from service.backends.classical import cue_kinds
from service.backends.relief import find_depressions
from service.backends.segnet import CLASSES, fused_for_inference, input_rows, load_weights, model_inputs
from service.core.masks import frame_components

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

    def __init__(self, weights: str | Path = DEFAULT_WEIGHTS, device: str = "cpu") -> None:
        loaded = load_weights(weights)  # a ModelLoadError naming the file fails the worker's load, so /readyz 503
        self.card = loaded.card
        self.input_size, self.input_top = loaded.input_size, loaded.input_top
        self.device = torch.device(device)
        # Channels-last (NHWC) weights and inputs: the same outputs, in about a tenth less time on this CPU (its
        # convolution kernels are laid out for it, as cuDNN's are on a GPU).
        self.model = fused_for_inference(loaded.model).to(self.device, memory_format=torch.channels_last)

    @torch.inference_mode()
    def probabilities(self, frames: Sequence[tuple[np.ndarray, MetricDepth | None]]) -> np.ndarray:
        """(frames, classes, h, w) float32 class probabilities over the input window, in one forward pass."""
        inputs = np.stack(
            [model_inputs(frame, height_above_plane(depth), self.input_size, self.input_top) for frame, depth in frames]
        )
        batch = torch.from_numpy(inputs).to(self.device, memory_format=torch.channels_last)
        return self.model(batch).softmax(1).float().cpu().numpy()

    def segment(self, frame: np.ndarray, labels: Sequence[str], depth: MetricDepth | None = None) -> list[Segment]:
        return self.segment_batch([SegmentRequest(frame, labels, depth)])[0]

    def row_scale(self, frame_shape: tuple[int, int]) -> float:
        """The network's input rows over the frame's rows in its input window."""
        window = input_rows(frame_shape[0], self.input_top)
        return min(1.0, self.input_size[1] / max(window.stop - window.start, 1))

    def segment_batch(self, requests: Sequence[SegmentRequest]) -> list[list[Segment]]:
        wanted = [claim_classes(request.labels) for request in requests]
        asked = [index for index, classes in enumerate(wanted) if classes]
        found: list[list[Segment]] = [[] for _ in requests]
        if asked:
            probs = self.probabilities([(requests[index].frame, requests[index].depth) for index in asked])
            for index, frame_probs in zip(asked, probs):
                found[index] = _segments(requests[index], wanted[index], frame_probs, self.input_top)
        return found


def height_above_plane(depth: MetricDepth | None) -> np.ndarray | None:
    """Metres above the frame's fitted road plane, NaN where unknown; None without depth or a plane."""
    geometry = None if depth is None else depth.geometry
    if geometry is None:
        return None
    height = geometry.height.numpy().copy()
    height[~geometry.valid.numpy()] = np.nan
    return height


def _segments(
    request: SegmentRequest, wanted: dict[str, tuple[int, ...]], probs: np.ndarray, top: float
) -> list[Segment]:
    """One Segment per connected region of each wanted label's classes in a frame's (classes, h, w) ``probs``
    of its input window (``top`` of its rows left out above it)."""
    frame, depth = request.frame, request.depth
    rows = input_rows(frame.shape[0], top)
    size, above = (frame.shape[1], rows.stop - rows.start), ((rows.start, 0), (0, 0))
    segments = []
    for label, indices in wanted.items():
        group = probs[list(indices)].sum(axis=0)
        margin = group - np.delete(probs, indices, axis=0).max(axis=0)
        relief = []
        if POTHOLE in indices and depth is not None:
            relief = [(hole.mask, hole.strength) for hole in find_depressions(depth)]
        if (margin > 0).any():
            # The margin over the best other class is resized, not the labels: region edges then fall between
            # the internal pixels. Only a label the network found anywhere is resized at all.
            mask = np.pad(cv2.resize(margin, size, interpolation=cv2.INTER_LINEAR) > 0, above)
            confidence = np.pad(cv2.resize(group, size, interpolation=cv2.INTER_LINEAR), above)
        elif relief:
            mask, confidence = np.zeros(frame.shape[:2], dtype=bool), np.zeros(frame.shape[:2], np.float32)
        else:
            continue
        segments += [Segment(label, region, score) for region, score in _regions(mask, confidence, relief)]
    return segments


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
