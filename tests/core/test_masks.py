import cv2
import numpy as np
import torch

from service.core.masks import bounding_window, component_window


def test_the_bounding_window_holds_every_pixel_of_a_mask_and_nothing_more():
    mask = np.zeros((10, 20), dtype=bool)
    mask[2, 5] = mask[6, 12] = True
    window = bounding_window(mask)
    assert window == (slice(2, 7), slice(5, 13))
    assert mask[window].sum() == mask.sum()
    assert bounding_window(torch.from_numpy(mask.astype(np.uint8) * 255)) == window
    assert bounding_window(np.zeros((4, 4), dtype=bool)) is None


def test_a_components_window_is_its_bounding_window():
    mask = np.zeros((12, 16), dtype=np.uint8)
    mask[3:5, 2:9] = 1
    mask[8:11, 12:14] = 1
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    for index in range(1, count):
        assert component_window(stats[index]) == bounding_window(labels == index)
