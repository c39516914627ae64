import cv2
import numpy as np
import pytest
import torch

from service.core.masks import bounding_window, component_window, frame_components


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


@pytest.mark.parametrize("seed", range(6))
def test_labelling_a_masks_window_numbers_components_as_labelling_the_whole_frame(seed):
    rng = np.random.default_rng(seed)
    mask = np.zeros((37, 53), dtype=bool)
    top, left = rng.integers(1, 12, 2)  # odd and even offsets both
    mask[top : top + 20, left : left + 30] = rng.random((20, 30)) < 0.3
    count, labels, stats = frame_components(mask)
    whole_count, whole_labels, whole_stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    assert count == whole_count > 2
    np.testing.assert_array_equal(labels, whole_labels)
    np.testing.assert_array_equal(stats[1:], whole_stats[1:])


def test_a_mask_with_no_pixels_has_only_the_background():
    count, labels, stats = frame_components(np.zeros((5, 7), dtype=bool))
    assert count == 1 and not labels.any() and stats.shape == (1, 5)
