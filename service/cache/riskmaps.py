"""Computed risk maps kept for a while under an opaque id, so clients can fetch views of one without resending
the frame."""

from __future__ import annotations

import json
import re
import struct
import uuid
from collections import OrderedDict
from dataclasses import asdict, dataclass

import numpy as np

import service.cache.sparse as sparse
from service.cache.hazard_memories import deserialize_memory, serialize_memory
from service.cache.stores import Store
from service.core.hazard_memory import HazardMemory
from service.core.standing import StandingObstacle
from service.observability import Metrics, cache_counters

_ID = re.compile(r"[0-9a-f]{32}")
_HEADER_LENGTH = struct.Struct(">I")
_FORMAT = 3
"""3: the perception's row scale in the header."""


@dataclass(frozen=True)
class StoredRiskMap:
    cost: np.ndarray
    """(H, W) float32 fused cost."""
    max_cost: float
    frame_image: bytes
    """The frame the map was computed on, for the colour view."""
    meta: dict[str, object]
    """JSON-serialisable details: hazard breakdown, reasoning, intrinsics..."""
    obstacles: tuple[StandingObstacle, ...] = ()
    """Standing hazards in the frame's camera frame, which /plan turns into obstacles."""
    memory: HazardMemory | None = None
    """The stream's hazard memory with this frame fused in, which /plan reads beside the frame's map."""
    row_scale: float = 1.0
    """The perception's rows per frame row, for the range the map resolves (``service/core/sight.py``)."""


def serialize(record: StoredRiskMap) -> bytes:
    """A length-prefixed JSON header, the cost (``sparse``: fused costs are zero off the hazards), the hazard
    memory where there is one, then the JPEG as is (already compressed)."""
    if record.cost.ndim != 2:
        raise ValueError(f"cost must be (H, W), got shape {record.cost.shape}")
    payload = sparse.pack(record.cost)
    memory = b"" if record.memory is None else serialize_memory(record.memory)
    header = json.dumps(
        {
            "format": _FORMAT,
            "shape": list(record.cost.shape),
            "max_cost": float(record.max_cost),
            "meta": record.meta,
            "obstacles": [asdict(obstacle) for obstacle in record.obstacles],
            "row_scale": record.row_scale,
            "cost_bytes": len(payload),
            "memory_bytes": len(memory),
            "image_bytes": len(record.frame_image),
        },
        separators=(",", ":"),
    ).encode()
    return b"".join((_HEADER_LENGTH.pack(len(header)), header, payload, memory, record.frame_image))


def deserialize(blob: bytes) -> StoredRiskMap:
    """The inverse of serialize; raises on a record of another format or a truncated one."""
    view = memoryview(blob)
    (header_bytes,) = _HEADER_LENGTH.unpack_from(view)
    start = _HEADER_LENGTH.size + header_bytes
    header = json.loads(view[_HEADER_LENGTH.size : start].tobytes())
    if header.get("format") != _FORMAT:
        raise ValueError(f"unknown risk map record format {header.get('format')!r}")
    cost_end = start + header["cost_bytes"]
    memory_end = cost_end + header["memory_bytes"]
    if len(view) != memory_end + header["image_bytes"]:
        raise ValueError("truncated risk map record")
    return StoredRiskMap(
        cost=sparse.unpack(view[start:cost_end], tuple(header["shape"])),
        max_cost=header["max_cost"],
        frame_image=view[memory_end:].tobytes(),
        meta=header["meta"],
        obstacles=tuple(StandingObstacle(**obstacle) for obstacle in header["obstacles"]),
        memory=deserialize_memory(view[cost_end:memory_end]) if header["memory_bytes"] else None,
        row_scale=header["row_scale"],
    )


class RiskMapStore:
    """Risk map records under unguessable ids, in ``store``. The last few records put or fetched are also kept
    decoded, so that a client's /plan on the map it just made costs no decoding; they are answered only while
    the store still holds the same bytes, so expiry and eviction are the store's alone."""

    _RECENT = 8
    """Decoded records kept (about 1 MB each, a frame-sized float32 cost): the maps the bikes planning on this
    replica use now."""

    def __init__(self, store: Store, ttl_s: float, metrics: Metrics | None = None) -> None:
        self._store = store
        self._ttl_s = ttl_s
        self._hits, self._misses = cache_counters(metrics, "riskmap")
        self._recent: OrderedDict[str, tuple[bytes, StoredRiskMap]] = OrderedDict()
        """id → (the stored bytes, the record they decode to), least recently used first"""

    async def put(self, record: StoredRiskMap) -> str:
        """Store record for ttl_s and return its new id (32 lowercase hex digits, unguessable)."""
        riskmap_id = uuid.uuid4().hex
        blob = serialize(record)
        await self._store.set("riskmap:" + riskmap_id, blob, self._ttl_s)
        self._remember(riskmap_id, blob, record)
        return riskmap_id

    async def get(self, riskmap_id: str) -> StoredRiskMap | None:
        """The record, or None when it expired or never existed. A malformed id is answered without a lookup
        (and is not counted as one)."""
        if not _ID.fullmatch(riskmap_id):
            return None
        blob = await self._store.get("riskmap:" + riskmap_id)
        if blob is None:
            self._misses.inc()
            return None
        self._hits.inc()
        recent = self._recent.get(riskmap_id)
        # The same object from an in-process store; equal bytes from Redis (a compare costs far less than a decode).
        if recent is not None and (recent[0] is blob or recent[0] == blob):
            self._recent.move_to_end(riskmap_id)
            return recent[1]
        try:
            record = deserialize(blob)
        except ValueError:  # written by another version of the service (a rolling upgrade): gone, as expired
            return None
        self._remember(riskmap_id, blob, record)
        return record

    def _remember(self, riskmap_id: str, blob: bytes, record: StoredRiskMap) -> None:
        self._recent[riskmap_id] = (blob, record)
        self._recent.move_to_end(riskmap_id)
        while len(self._recent) > self._RECENT:
            self._recent.popitem(last=False)
