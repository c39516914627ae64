"""User datasets in the two documented formats, and malformed files named in a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from clients.train.datasets import DatasetError, load_dataset
from service.backends.segnet import CLASSES, FAR_WINDOW, IGNORE, INPUT_SIZE, far_box, input_rows
from service.cli import main

SHAPE = (72, 128)
"""(H, W) of the test images: the internal size's aspect, so a box keeps its shape when resized."""


def _image(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((*SHAPE, 3), 110, np.uint8))


def _label_pngs(root: Path, labels: np.ndarray) -> Path:
    _image(root / "images" / "a.png")
    (root / "labels").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "labels" / "a.png"), labels)
    return root


def _labels() -> np.ndarray:
    labels = np.zeros(SHAPE, np.uint8)
    labels[40:60, 20:60] = CLASSES.index("puddle")
    labels[10:20, 100:110] = IGNORE
    return labels


def test_label_png_pairs_give_the_classes_at_the_internal_size(tmp_path):
    sample, far = load_dataset(_label_pngs(tmp_path, _labels()))  # each image's input window and far window
    assert sample.labels.shape == far.labels.shape == (INPUT_SIZE[1], INPUT_SIZE[0])
    assert set(np.unique(sample.labels)) == {0, CLASSES.index("puddle"), IGNORE}
    assert not sample.inputs[3:].any()  # a user image has no depth
    rows, cols = far_box(SHAPE, FAR_WINDOW)
    assert set(np.unique(far.labels)) == set(np.unique(_labels()[rows, cols]))


def test_a_classes_json_maps_a_datasets_own_ids(tmp_path):
    labels = np.full(SHAPE, 7, np.uint8)  # e.g. Cityscapes' road
    labels[30:50, 30:70] = 42
    root = _label_pngs(tmp_path, labels)
    (root / "classes.json").write_text(json.dumps({"7": "background", "42": "gravel", "9": None}))
    sample, _ = load_dataset(root)
    assert set(np.unique(sample.labels)) == {0, CLASSES.index("gravel")}


@pytest.mark.parametrize(
    ("damage", "named"),
    [
        (lambda root: (root / "labels" / "a.png").unlink(), "labels/a.png"),
        (lambda root: cv2.imwrite(str(root / "labels" / "a.png"), np.zeros((10, 10), np.uint8)), "labels/a.png"),
        (lambda root: cv2.imwrite(str(root / "labels" / "a.png"), np.full(SHAPE, 9, np.uint8)), "labels/a.png"),
        (lambda root: (root / "images" / "a.png").write_bytes(b"not a png"), "images/a.png"),
        (lambda root: (root / "classes.json").write_text('{"3": "unicorn"}'), "classes.json"),
    ],
)
def test_a_malformed_label_png_dataset_names_the_file(tmp_path, damage, named):
    root = _label_pngs(tmp_path, _labels())
    damage(root)
    with pytest.raises(DatasetError, match=named):
        load_dataset(root)


def _coco(root: Path, annotations: list[dict]) -> Path:
    _image(root / "frames" / "a.jpg")
    document = {
        "images": [{"id": 1, "file_name": "frames/a.jpg", "width": SHAPE[1], "height": SHAPE[0]}],
        "categories": [{"id": 3, "name": "pothole"}, {"id": 4, "name": "cone"}, {"id": 9, "name": "car"}],
        "annotations": annotations,
    }
    path = root / "annotations.json"
    path.write_text(json.dumps(document))
    return path


def test_coco_polygons_and_uncompressed_rle_give_their_classes(tmp_path):
    rle = np.zeros(SHAPE, bool)
    rle[25:35, 5:25] = True
    column_major = rle.T.ravel()
    changes = np.flatnonzero(np.diff(np.concatenate([[0], column_major.astype(int), [0]])))
    runs = np.diff(np.concatenate([[0], changes, [column_major.size]])).tolist()
    annotations = [
        {"id": 1, "image_id": 1, "category_id": 3, "segmentation": [[60, 40, 100, 40, 100, 64, 60, 64]]},
        {"id": 2, "image_id": 1, "category_id": 4, "segmentation": {"counts": runs, "size": list(SHAPE)}},
        {"id": 3, "image_id": 1, "category_id": 9, "segmentation": [[0, 60, 20, 60, 20, 70]]},
    ]
    sample, _ = load_dataset(_coco(tmp_path, annotations))
    assert set(np.unique(sample.labels)) == {0, CLASSES.index("pothole"), CLASSES.index("traffic cone")}

    top = input_rows(SHAPE[0]).start

    def at(row: int, col: int) -> int:  # a pixel of the test image, in the sample's input window and size
        scale = INPUT_SIZE[1] / (SHAPE[0] - top), INPUT_SIZE[0] / SHAPE[1]
        return int(sample.labels[int((row - top) * scale[0]), int(col * scale[1])])

    assert at(30, 15) == CLASSES.index("traffic cone")  # inside the RLE box
    assert at(52, 80) == CLASSES.index("pothole")  # inside the polygon


@pytest.mark.parametrize(
    "annotation",
    [
        {"id": 7, "image_id": 1, "category_id": 3},
        {"id": 7, "image_id": 1, "category_id": 3, "segmentation": [[1, 2, 3, 4]]},
        {"id": 7, "image_id": 1, "category_id": 3, "segmentation": {"counts": [5, 5], "size": list(SHAPE)}},
        {"id": 7, "image_id": 1, "category_id": 99, "segmentation": [[0, 0, 9, 0, 9, 9]]},
    ],
)
def test_a_malformed_coco_annotation_names_the_file_and_the_annotation(tmp_path, annotation):
    with pytest.raises(DatasetError, match=r"annotations\.json: annotation 7"):
        load_dataset(_coco(tmp_path, [annotation]))


def test_a_coco_file_that_is_no_coco_or_misses_an_image_names_the_file(tmp_path):
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(DatasetError, match=r"broken\.json"):
        load_dataset(broken)
    path = _coco(tmp_path, [])
    (tmp_path / "frames" / "a.jpg").unlink()
    with pytest.raises(DatasetError, match=r"frames/a\.jpg"):
        load_dataset(path)


def test_the_cli_refuses_a_malformed_dataset_before_training_and_writes_nothing(tmp_path, capsys):
    broken = tmp_path / "broken.json"
    broken.write_text("[]")
    out = tmp_path / "weights" / "segnet.pt"
    code = main(["train", "segmenter", "--dataset", str(broken), "--out", str(out), "--scenario-count", "1"])
    assert code == 2
    assert "broken.json" in capsys.readouterr().err
    assert not out.parent.exists()
