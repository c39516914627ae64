"""Grounded-SAM: Grounding DINO finds boxes for the text labels, SAM turns each box into a mask."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor, SamModel, SamProcessor

from service.backends.base import MetricDepth, Segment
from service.backends.local_models import load_local, load_model

GDINO_SHORT_SIDE = 800
"""Grounding DINO's image processor's default size (its short side, px)."""
_SPECIAL_TOKEN = re.compile(r"\[[^\]]*\]")
"""WordPiece specials such as [SEP], which a detected phrase can carry; never words of a label."""
_WORD = re.compile(r"[a-z0-9]+")


def _words(text: str) -> frozenset[str]:
    return frozenset(_WORD.findall(_SPECIAL_TOKEN.sub(" ", text.lower())))


def phrase_labels(phrase: str, labels: Sequence[str]) -> list[str]:
    """The labels a detected phrase stands for, in the order of ``labels``.

    Grounding DINO names a box by the prompt tokens that passed ``text_threshold``, so a phrase can merge labels
    ("pothole puddle") or keep only part of one ("traffic"). Compared as sets of lower-case words, a label matches
    when all its words are in the phrase (a merge) or all the phrase's words are in the label (a part).
    """
    found = _words(phrase)
    if not found:
        return []
    return [label for label in labels if (words := _words(label)) and (words <= found or found <= words)]


def prompt(labels: Sequence[str]) -> str:
    """The text Grounding DINO was trained on: lower-case phrases, each ended by a dot ("pothole. traffic cone.")."""
    return " ".join(f"{' '.join(label.lower().split())}." for label in labels)


@dataclass(frozen=True)
class _Detection:
    score: float
    box: list[float]
    """(x0, y0, x1, y1) in frame pixels."""
    labels: list[str]


class GroundedSamSegmenter:
    """Segmenter protocol on Grounding DINO + SAM from local checkpoints.

    One Segment per requested label: the union of the masks of the boxes found for it, with the best box's score as
    confidence; a label found nowhere gets an empty mask and confidence 0.
    """

    name = "grounded-sam"

    def __init__(
        self, gdino_path: str, sam_path: str, device: str, box_threshold: float = 0.3, text_threshold: float = 0.25
    ) -> None:
        self.box_threshold = box_threshold
        self.text_threshold = text_threshold
        self._gdino_processor = load_local(AutoProcessor.from_pretrained, gdino_path, "ARAS_GDINO_PATH")
        self._gdino = load_model(
            AutoModelForZeroShotObjectDetection.from_pretrained, gdino_path, "ARAS_GDINO_PATH", device
        )
        self._sam_processor = load_local(SamProcessor.from_pretrained, sam_path, "ARAS_SAM_PATH")
        self._sam = load_model(SamModel.from_pretrained, sam_path, "ARAS_SAM_PATH", device)

    def segment(self, frame: np.ndarray, labels: Sequence[str], depth: MetricDepth | None = None) -> list[Segment]:
        """Grounding DINO boxes for ``labels``, SAM masks in them; from appearance alone (``depth`` unused)."""
        wanted = list(dict.fromkeys(labels))
        if not wanted:
            return []
        image = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        detections = self._detect(image, wanted)
        if detections:
            masks = self._masks(image, [detection.box for detection in detections])
        else:
            masks = np.zeros((0, *image.shape[:2]), dtype=bool)
        segments = []
        for label in wanted:
            hits = [index for index, detection in enumerate(detections) if label in detection.labels]
            confidence = max((detections[index].score for index in hits), default=0.0)
            segments.append(Segment(label=label, mask=masks[hits].any(axis=0), confidence=confidence))
        return segments

    def row_scale(self, frame_shape: tuple[int, int]) -> float:
        """Grounding DINO's processor brings a frame's short side to 800 px: frames up to that are seen whole."""
        return min(1.0, GDINO_SHORT_SIDE / min(frame_shape))

    @torch.inference_mode()
    def _detect(self, image: np.ndarray, labels: list[str]) -> list[_Detection]:
        """Grounding DINO's boxes above the thresholds whose phrase names at least one of ``labels``."""
        inputs = self._gdino_processor(images=image, text=prompt(labels), return_tensors="pt")
        inputs = inputs.to(self._gdino.device, self._gdino.dtype)
        result = self._gdino_processor.post_process_grounded_object_detection(
            self._gdino(**inputs),
            inputs["input_ids"],
            threshold=self.box_threshold,
            text_threshold=self.text_threshold,
            target_sizes=[image.shape[:2]],
        )[0]
        scores, boxes = result["scores"].float().cpu(), result["boxes"].float().cpu()
        return [
            _Detection(score=float(score), box=box.tolist(), labels=matched)
            for score, box, phrase in zip(scores, boxes, result["text_labels"])
            if (matched := phrase_labels(phrase, labels))
        ]

    @torch.inference_mode()
    def _masks(self, image: np.ndarray, boxes: list[list[float]]) -> np.ndarray:
        """(len(boxes), H, W) bool: per box, the one of SAM's multimask outputs with the highest predicted IoU."""
        inputs = self._sam_processor(images=image, input_boxes=[boxes], return_tensors="pt")
        inputs = inputs.to(self._sam.device, self._sam.dtype)
        outputs = self._sam(
            pixel_values=inputs["pixel_values"], input_boxes=inputs["input_boxes"], multimask_output=True
        )
        best = outputs.iou_scores[0].argmax(dim=-1)
        # Only the chosen low-resolution mask of each box is upsampled to the frame.
        chosen = outputs.pred_masks[0, torch.arange(len(boxes), device=best.device), best]
        masks = self._sam_processor.post_process_masks(
            [chosen[:, None]], inputs["original_sizes"], inputs["reshaped_input_sizes"]
        )[0]
        return masks[:, 0].cpu().numpy()
