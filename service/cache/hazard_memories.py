"""Each stream's hazard memory (service/core/hazard_memory.py) in the store, under ``memory:<stream_id>``, so
that every replica fusing a stream's frames reads and writes the same one.

A stream sends its frames one after another, so a memory is read, fused and written back without a lock; two
replicas fusing one stream's frames at the same moment keep the later write (the other frame's view is lost, not
corrupted). A record that does not decode, or whose grid is not this version's, is dropped and started afresh.
"""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np

import service.cache.sparse as sparse
from service.cache.stores import Store
from service.core.ground_grid import GroundGrid
from service.core.hazard_memory import MEMORY_RESOLUTION_M, HazardMemory, memory_cells

_HEADER_LENGTH = struct.Struct(">I")
_FORMAT = 1


def serialize_memory(memory: HazardMemory) -> bytes:
    grid = memory.grid
    payload = sparse.pack(grid.cost)
    header = json.dumps(
        {
            "format": _FORMAT,
            "shape": list(grid.cost.shape),
            "origin": list(grid.origin),
            "resolution": grid.resolution,
            "frames": memory.frames,
        },
        separators=(",", ":"),
    ).encode()
    return _HEADER_LENGTH.pack(len(header)) + header + payload


def deserialize_memory(blob: bytes | memoryview) -> HazardMemory:
    """The inverse of serialize_memory; raises ValueError on a record of another format, size or resolution."""
    view = memoryview(blob)
    try:
        (length,) = _HEADER_LENGTH.unpack_from(view)
        header = json.loads(view[_HEADER_LENGTH.size : _HEADER_LENGTH.size + length].tobytes())
        shape = tuple(header["shape"])
        if header["format"] != _FORMAT or shape != (memory_cells(),) * 2:
            raise ValueError(f"a hazard memory of format {header['format']!r} and shape {shape}")
        if header["resolution"] != MEMORY_RESOLUTION_M:
            raise ValueError(f"a hazard memory of resolution {header['resolution']!r}")
        cost = sparse.unpack(view[_HEADER_LENGTH.size + length :], shape)  # type: ignore[arg-type]
        origin = (float(header["origin"][0]), float(header["origin"][1]))
        frames = int(header["frames"])
    except (ValueError, struct.error, zlib.error, KeyError, TypeError, IndexError) as error:
        raise ValueError(f"malformed hazard memory record: {error}") from None
    if not np.isfinite(cost).all() or not all(np.isfinite(origin)):
        raise ValueError("a hazard memory with non-finite values")
    return HazardMemory(GroundGrid(cost, origin, 0.0, MEMORY_RESOLUTION_M), frames)


class HazardMemoryStore:
    def __init__(self, store: Store, ttl_s: float) -> None:
        self._store = store
        self._ttl_s = ttl_s

    async def get(self, stream_id: str) -> HazardMemory | None:
        """The stream's memory, or None when it has none (never had, expired, or unreadable)."""
        blob = await self._store.get(_key(stream_id))
        if blob is None:
            return None
        try:
            return deserialize_memory(blob)
        except ValueError:
            return None

    async def put(self, stream_id: str, memory: HazardMemory) -> None:
        await self._store.set(_key(stream_id), serialize_memory(memory), self._ttl_s)


def _key(stream_id: str) -> str:
    return "memory:" + stream_id
