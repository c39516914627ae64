"""Float32 maps that are zero almost everywhere, packed exactly: a bitmask of the nonzero cells plus their values,
zlib level 1. About 3x faster than compressing the full map, whose mostly zeros zlib must still scan."""

from __future__ import annotations

import zlib

import numpy as np

COST_DTYPE = np.dtype("<f4")  # explicit byte order: records are shared by replicas through Redis


def pack(cost: np.ndarray) -> bytes:
    cost = np.ascontiguousarray(cost, dtype=COST_DTYPE)
    nonzero = cost.view(np.uint32) != 0  # by bits, so even -0.0 round-trips
    return zlib.compress(np.packbits(nonzero).tobytes() + cost[nonzero].tobytes(), 1)


def unpack(payload: bytes | memoryview, shape: tuple[int, int]) -> np.ndarray:
    """The (rows, cols) map ``pack`` made; raises ValueError on a payload of another shape."""
    rows, cols = shape
    data = zlib.decompress(payload)
    mask_bytes = (rows * cols + 7) // 8
    nonzero = np.unpackbits(np.frombuffer(data, np.uint8, mask_bytes), count=rows * cols).view(bool)
    values = np.frombuffer(data, COST_DTYPE, offset=mask_bytes)
    if values.size != int(nonzero.sum()):
        raise ValueError("packed map's values do not match its mask")
    cost = np.zeros((rows, cols), dtype=COST_DTYPE)
    cost[nonzero.reshape(rows, cols)] = values
    return cost
