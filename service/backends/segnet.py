"""The learned hazard segmenter's network, its inputs and its weights file (a small encoder–decoder in torch).

Why this shape: the budget is ~10 ms a frame on one CPU core, which rules out any pretrained backbone (none can be
downloaded here anyway) and leaves about 155 M multiply-adds at 224×128. A three-level U-Net-like encoder–decoder
(strided convs down to 1/8, skip connections back up to 1/2, then bilinear to the input) keeps the thin, distant
hazards that a plain 1/8-stride head would blur away, at ~0.1 M parameters (about 0.2 MB of float16 weights).

Inputs, (5, H, W) at the model's internal size, of the frame's rows below its top quarter (``INPUT_TOP``): RGB in
[-0.5, 0.5]; the height above the fitted road plane in decimetres, clipped to [-2, 3] (a pothole's few centimetres
below the plane matter, a cone's metre does not); and a 0/1 channel saying where that height is known. Without
depth both depth channels are 0, so one model serves ideal, stereo and RGB-only frames (it is trained with the
depth dropped at random).
"""

from __future__ import annotations

import copy
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from service.backends.local_models import ModelLoadError

CLASSES = ("background", "pothole", "water-filled pothole", "puddle", "gravel", "traffic cone", "roadwork sign")
"""Per-pixel classes, in the order of the network's outputs."""
IGNORE = 255
"""A label-image value that no loss is computed on."""
IN_CHANNELS = 5
INPUT_SIZE = (224, 128)
"""(width, height) the input window is resized to."""
INPUT_TOP = 0.25
"""Share of the frame's rows above the input window, left out. At a level camera half the frame lies above the
horizon, sky where no road hazard lies; the rows the window gives the network instead lie along the horizon,
where a hazard 20 m ahead is a few pixels tall. Signs and cones 20 m ahead stand well below the window's top (a
bike leaned far over tilts the horizon, and the window's top corner on the low side then cuts the ground far off
on that side). Measured on held-out seeds 10000-10009 against the whole frame at 192×112: IoU at 20 m or nearer
up for every class (docs/SEGMENTER.md)."""
FAR_WINDOW = (INPUT_TOP, 0.625, 0.25, 0.75)
"""(top, bottom, left, right) of the far window, as shares of the frame's rows and columns: the middle half of the
columns, from the input window's top to 5/8 of the rows. It is seen by the network as a second input of
``INPUT_SIZE``, so at twice the input window's scale. A surface hazard 20 m ahead spans about ``f·h·L/d²`` rows,
one or two at the generator's cameras, half that at the input window's scale: too few to segment. Every camera the
generator draws (60-100° wide, pitched 2-10° down) has its horizon and the road beyond about 5 m in this box
straight ahead; a bend's far side or a leaned horizon can leave it, and is then seen at the input window's scale
alone. On tuning seeds 9000-9011 it raised the recall at 20 m from 0.62 to 0.77 (ideal depth) and from 0.42 to
0.73 (RGB only); docs/SEGMENTER.md has the held-out figures."""
HEIGHT_SCALE_M = 0.1
HEIGHT_CLIP = (-2.0, 3.0)
FORMAT = "aras-segnet-1"


def _conv(inputs: int, outputs: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(inputs, outputs, 3, stride, dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(outputs),
        nn.ReLU(inplace=True),
    )


class SegNet(nn.Module):
    """(N, 5, H, W) inputs -> (N, len(CLASSES), H, W) logits; H and W multiples of 8."""

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        self.width = width
        self.down1 = _conv(IN_CHANNELS, width, 2)
        self.down2 = nn.Sequential(_conv(width, 2 * width, 2), _conv(2 * width, 2 * width))
        # Dilation widens the deepest features' view (a puddle's edge against the road around it) at no cost.
        self.down3 = nn.Sequential(_conv(2 * width, 4 * width, 2), _conv(4 * width, 4 * width, dilation=2))
        self.up2 = _conv(6 * width, 2 * width)
        self.up1 = _conv(3 * width, width)
        self.head = nn.Conv2d(width, len(CLASSES), 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d1 = self.down1(x)
        d2 = self.down2(d1)
        d3 = self.down3(d2)
        u2 = self.up2(torch.cat([_resize(d3, d2).to(d2.dtype), d2], 1))
        u1 = self.up1(torch.cat([_resize(u2, d1).to(d1.dtype), d1], 1))
        return _resize(self.head(u1), x)


def fused_for_inference(model: SegNet) -> SegNet:
    """An eval-mode copy with each batch norm folded into the conv before it (its scale and shift become the
    conv's weights and bias): the same outputs, one op fewer a layer."""
    fused = copy.deepcopy(model).eval()
    for layer in fused.modules():
        if isinstance(layer, nn.Sequential) and len(layer) == 3 and isinstance(layer[1], nn.BatchNorm2d):
            layer[0], layer[1] = fuse_conv_bn_eval(layer[0], layer[1]), nn.Identity()
    return fused


def _resize(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``x`` upsampled bilinearly to ``like``'s size, in float32 whatever ``x``'s precision: on this CPU the
    bfloat16 kernel takes twice the float32 one's time, and the logits leave the network in float32."""
    return nn.functional.interpolate(x.float(), size=like.shape[-2:], mode="bilinear")


def input_rows(height: int, top: float = INPUT_TOP) -> slice:
    """The rows of an image ``height`` rows tall that make the network's input window."""
    return slice(round(top * height), height)


def far_box(shape: tuple[int, int], window: tuple[float, float, float, float]) -> tuple[slice, slice]:
    """The rows and columns of an image of ``shape`` (height, width) inside a far ``window`` (``FAR_WINDOW``)."""
    height, width = shape
    top, bottom, left, right = window
    return slice(round(top * height), round(bottom * height)), slice(round(left * width), round(right * width))


def model_labels(labels: np.ndarray, size: tuple[int, int] = INPUT_SIZE, top: float = INPUT_TOP) -> np.ndarray:
    """An (H, W) label image's input window at the network's size (nearest label, no blending of classes)."""
    return cv2.resize(labels[input_rows(labels.shape[0], top)], size, interpolation=cv2.INTER_NEAREST)


def window_inputs(
    frame: np.ndarray,
    height_m: np.ndarray | None,
    size: tuple[int, int] = INPUT_SIZE,
    top: float = INPUT_TOP,
    far_window: tuple[float, float, float, float] | None = FAR_WINDOW,
) -> list[np.ndarray]:
    """The (5, h, w) float32 network inputs of an (H, W, 3) uint8 BGR frame and, where known, its (H, W) height
    above the road plane in metres (NaN = unknown): its input window below ``top``, and with a ``far_window`` that
    window's box too (at a larger scale). Training and serving both make the inputs here."""
    channels = _PixelChannels.of(frame, height_m)
    views = [channels.resized((input_rows(frame.shape[0], top), slice(None)), size)]
    if far_window is not None:
        views.append(channels.resized(far_box(frame.shape[:2], far_window), size))
    return views


@dataclass(frozen=True)
class _PixelChannels:
    """A frame's input channels at its own size, made once for both windows; each window is area-resized from
    them in float32 (about 0.6× the time of resizing the uint8 frame, and no rounding)."""

    bgr: np.ndarray
    """(H, W, 3) float32 in [0, 255]."""
    height: np.ndarray | None
    """(H, W, 2) float32: the height above the plane in ``HEIGHT_SCALE_M``, clipped to ``HEIGHT_CLIP`` and 0 where
    unknown, and 1 where known; None without depth."""

    @classmethod
    def of(cls, frame: np.ndarray, height_m: np.ndarray | None) -> _PixelChannels:
        bgr = frame.astype(np.float32)
        if height_m is None:
            return cls(bgr, None)
        known = np.isfinite(height_m)
        scaled = np.clip(np.where(known, height_m, 0.0) / HEIGHT_SCALE_M, *HEIGHT_CLIP).astype(np.float32)
        return cls(bgr, cv2.merge([scaled, known.astype(np.float32)]))

    def resized(self, box: tuple[slice, slice], size: tuple[int, int]) -> np.ndarray:
        """(5, h, w) network input of the channels' ``box`` (rows, columns) at the network's ``size``."""
        width, height = size
        small = cv2.resize(self.bgr[box], size, interpolation=cv2.INTER_AREA)
        out = np.zeros((IN_CHANNELS, height, width), dtype=np.float32)
        out[:3] = small[:, :, ::-1].transpose(2, 0, 1) / np.float32(255.0) - np.float32(0.5)
        if self.height is not None:
            summed, weight = cv2.split(cv2.resize(self.height[box], size, interpolation=cv2.INTER_AREA))
            # The mean height of the known pixels under each input pixel, not diluted by the unknown ones.
            out[3] = np.where(weight > 0, summed / np.maximum(weight, 1e-6), 0.0)
            out[4] = weight > 0.5
        return out


@dataclass(frozen=True)
class Weights:
    model: SegNet
    card: dict[str, Any]
    """The model card (``model_card`` of the training run): classes, input size, data, held-out IoU."""

    @property
    def input_size(self) -> tuple[int, int]:
        width, height = self.card["input_size"]
        return int(width), int(height)

    @property
    def input_top(self) -> float:
        """``INPUT_TOP`` of the run that made the weights (0, the whole frame, for a card that has none)."""
        return float(self.card.get("input_top", 0.0))

    @property
    def far_window(self) -> tuple[float, float, float, float] | None:
        """``FAR_WINDOW`` as the card gives it; None (the input window alone) for a card that has none."""
        window = self.card.get("far_window")
        return None if window is None else (float(window[0]), float(window[1]), float(window[2]), float(window[3]))


def save_weights(path: Path, model: SegNet, card: dict[str, Any]) -> None:
    """The weights (float16, half the file) with their card inside, written whole or not at all."""
    state = {key: value.half() if value.is_floating_point() else value for key, value in model.state_dict().items()}
    payload = {"format": FORMAT, "width": model.width, "card": card, "state": state}
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", delete=False) as handle:
        torch.save(payload, handle)
    os.replace(handle.name, path)


def load_weights(path: str | Path, setting: str = "ARAS_SEGMENTER_WEIGHTS") -> Weights:
    """The network in eval mode on the CPU; a ModelLoadError naming ``setting`` and the file when it is missing,
    unreadable, of another format or for other classes."""
    where = f"{setting}={str(path)!r}"
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as error:
        raise ModelLoadError(f"{where}: no such file") from error
    except Exception as error:  # torch.load raises many kinds for a file that is not a weights file
        raise ModelLoadError(f"{where} could not be read as segmenter weights: {error}") from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ModelLoadError(f"{where} is not an ARAS segmenter weights file (format {FORMAT})")
    card = payload.get("card") or {}
    if tuple(card.get("classes", ())) != CLASSES:
        raise ModelLoadError(f"{where} has classes {card.get('classes')}, the service needs {list(CLASSES)}")
    window = card.get("far_window")
    if window is not None and not _is_window(window):
        raise ModelLoadError(f"{where} has far_window {window}, not [top, bottom, left, right] shares of the frame")
    model = SegNet(int(payload["width"]))
    try:
        model.load_state_dict({key: value.float() for key, value in payload["state"].items()})
    except (RuntimeError, KeyError, AttributeError) as error:
        raise ModelLoadError(f"{where} does not fit the network: {error}") from error
    return Weights(model.eval(), card)


def _is_window(window: object) -> bool:
    """Whether ``window`` is a far window: [top, bottom, left, right], each pair ordered within [0, 1]."""
    if not isinstance(window, list | tuple) or len(window) != 4:
        return False
    if not all(isinstance(share, int | float) and not isinstance(share, bool) for share in window):
        return False
    top, bottom, left, right = window
    return 0 <= top < bottom <= 1 and 0 <= left < right <= 1
