"""Cache keys: a perceptual hash of the frame (so re-encoded or slightly noisy frames of one scene collide) and
the bucketed ride state the reasoner's answer depends on."""

from __future__ import annotations

import math

import cv2
import numpy as np

HASH_BITS = 64


def perceptual_hash(frame: np.ndarray) -> int:
    """The 64-bit DCT pHash of an (H, W, 3) uint8 BGR frame: the sign pattern of its lowest 8×8 frequencies
    against their median, which JPEG re-encoding and mild noise barely move."""
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 BGR frame, got {frame.shape} {frame.dtype}")
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    small = cv2.resize(gray, (32, 32), interpolation=cv2.INTER_AREA).astype(np.float32)
    low = cv2.dct(small)[:8, :8]
    bits = (low > np.median(low)).ravel()
    return int.from_bytes(np.packbits(bits).tobytes(), "big")


def hamming(a: int, b: int) -> int:
    """Number of differing bits."""
    return (a ^ b).bit_count()


def bucket(value: float, width: float) -> int:
    """floor(value / width): the index of the width-sized bin holding value (negative values get negative bins)."""
    if not width > 0:
        raise ValueError(f"bucket width must be positive, got {width}")
    if not math.isfinite(value):
        raise ValueError(f"cannot bucket a non-finite value: {value}")
    return math.floor(value / width)


def scene_key(model: str, prompt_version: str, scene: str, speed_bucket: int | str, lean_bucket: int | str) -> str:
    """The cache key of one reasoner answer: it changes with the model, the prompt, the scene and the ride state."""
    return f"{model}|{prompt_version}|{scene}|v{speed_bucket}|l{lean_bucket}"
