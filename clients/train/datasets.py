"""User datasets for ``aras train segmenter --dataset PATH``, in two standard formats, read whole before training.

* **Label-PNG pairs** (Cityscapes / Mapillary-like): a directory with ``images/`` (``.png``/``.jpg``) and
  ``labels/``, where ``labels/<stem>.png`` is a single-channel 8-bit image of the image's size whose values are
  class ids. Without a ``classes.json`` the ids are the indices of ``segnet.CLASSES`` (0 background … 6 roadwork
  sign) and 255 is ignored; with one, ``{"<id>": "<class name>" | null}`` maps a dataset's own ids (null or an id
  not listed: ignored, so a Cityscapes ``road`` id can be mapped to background and the rest left out).
* **COCO instance segmentation**: a ``.json`` file (``images``, ``annotations``, ``categories``), image
  ``file_name`` relative to the JSON's directory; polygons or uncompressed RLE. A category whose name is a class
  of ``segnet.CLASSES`` (or "cone", "sign") gives that class; others are background. Pixels of ``iscrowd``
  annotations are ignored.

User images carry no depth: their depth channels are 0, as for an RGB-only frame. Any file that cannot be used
raises DatasetError naming it, before any training starts.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from clients.train.samples import Sample, window_samples
from service.backends.segnet import CLASSES, IGNORE, INPUT_SIZE

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_COCO_NAMES = {**{name: index for index, name in enumerate(CLASSES)}, "cone": 5, "sign": 6}


class DatasetError(ValueError):
    """A dataset file that cannot be used; the message names it."""


def load_dataset(path: Path, size: tuple[int, int] = INPUT_SIZE) -> list[Sample]:
    """Every sample of a dataset at ``path`` (two an image, ``window_samples``): a COCO ``.json`` file or a label-PNG
    directory."""
    if path.is_file() and path.suffix == ".json":
        return load_coco(path, size)
    if path.is_dir():
        return load_label_pngs(path, size)
    raise DatasetError(f"{path}: neither a COCO .json file nor a directory with images/ and labels/")


def _read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
    if image is None:
        raise DatasetError(f"{path}: missing or not a readable image")
    return image


def _id_lookup(root: Path) -> np.ndarray:
    """Dataset id -> class index (IGNORE where unmapped), from ``classes.json`` or the identity."""
    lookup = np.full(256, IGNORE, dtype=np.uint8)
    mapping_path = root / "classes.json"
    if not mapping_path.exists():
        lookup[: len(CLASSES)] = np.arange(len(CLASSES))
        return lookup
    try:
        mapping = json.loads(mapping_path.read_text())
        for key, name in mapping.items():
            if name is not None:
                lookup[int(key)] = CLASSES.index(name)
    except (ValueError, AttributeError, IndexError, TypeError) as error:
        raise DatasetError(f"{mapping_path}: not a map of ids 0-255 to {list(CLASSES)} or null ({error})") from error
    return lookup


def load_label_pngs(root: Path, size: tuple[int, int] = INPUT_SIZE) -> list[Sample]:
    images = sorted(path for path in (root / "images").glob("*") if path.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise DatasetError(f"{root / 'images'}: no .png or .jpg images")
    lookup = _id_lookup(root)
    samples = []
    for image_path in images:
        image = _read_image(image_path)
        label_path = root / "labels" / f"{image_path.stem}.png"
        labels = cv2.imread(str(label_path), cv2.IMREAD_UNCHANGED) if label_path.is_file() else None
        if labels is None or labels.ndim != 2 or labels.dtype != np.uint8:
            raise DatasetError(f"{label_path}: missing, or not a single-channel 8-bit label PNG")
        if labels.shape != image.shape[:2]:
            raise DatasetError(
                f"{label_path}: {labels.shape[1]}x{labels.shape[0]}, its image is {image.shape[1]}x{image.shape[0]}"
            )
        classes = lookup[labels]
        if not (root / "classes.json").exists() and np.any((classes == IGNORE) & (labels != IGNORE)):
            raise DatasetError(f"{label_path}: ids outside 0-{len(CLASSES) - 1} and 255 (add a classes.json)")
        samples += window_samples(image, None, classes, size)
    return samples


def load_coco(path: Path, size: tuple[int, int] = INPUT_SIZE) -> list[Sample]:
    try:
        document = json.loads(path.read_text())
        categories = {int(c["id"]): _COCO_NAMES.get(str(c["name"]).lower(), 0) for c in document["categories"]}
        images = {int(image["id"]): image for image in document["images"]}
        annotations: dict[int, list[dict[str, Any]]] = {}
        for annotation in document["annotations"]:
            annotations.setdefault(int(annotation["image_id"]), []).append(annotation)
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise DatasetError(f"{path}: not COCO instance-segmentation JSON ({type(error).__name__}: {error})") from error
    samples = []
    for image_id, entry in sorted(images.items()):
        image = _read_image(path.parent / str(entry.get("file_name")))
        labels = np.zeros(image.shape[:2], dtype=np.uint8)
        for annotation in annotations.get(image_id, []):
            try:
                mask = _coco_mask(annotation["segmentation"], image.shape[:2])
                value = IGNORE if annotation.get("iscrowd") else categories[int(annotation["category_id"])]
            except (KeyError, ValueError, TypeError, IndexError) as error:
                raise DatasetError(
                    f"{path}: annotation {annotation.get('id')} of image {image_id} is malformed ({error!r})"
                ) from error
            labels[mask] = value
        samples += window_samples(image, None, labels, size)
    if not samples:
        raise DatasetError(f"{path}: no images")
    return samples


def _coco_mask(segmentation: Any, shape: tuple[int, int]) -> np.ndarray:
    """An (H, W) bool mask of a COCO segmentation: a list of polygons, or uncompressed RLE (column-major runs)."""
    if isinstance(segmentation, list):
        canvas = np.zeros(shape, dtype=np.uint8)
        polygons = [np.asarray(polygon, dtype=np.float64).reshape(-1, 2) for polygon in segmentation]
        if any(len(polygon) < 3 for polygon in polygons):
            raise ValueError("a polygon has fewer than 3 points")
        cv2.fillPoly(canvas, [np.round(polygon).astype(np.int32) for polygon in polygons], 1)
        return canvas.astype(bool)
    counts, rle_size = segmentation["counts"], segmentation["size"]
    if isinstance(counts, str):
        raise ValueError("compressed RLE strings are not supported; write uncompressed counts or polygons")
    if list(rle_size) != list(shape):
        raise ValueError(f"RLE size {rle_size} is not the image's {list(shape)}")
    flat = np.repeat(np.arange(len(counts)) % 2 == 1, np.asarray(counts, dtype=np.int64))
    if flat.size != shape[0] * shape[1]:
        raise ValueError(f"RLE counts sum to {flat.size}, not {shape[0] * shape[1]}")
    return flat.reshape(shape[1], shape[0]).T
