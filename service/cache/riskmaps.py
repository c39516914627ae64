"""Computed risk maps kept for a while under an opaque id, so clients can fetch views of one without resending
the frame."""

from __future__ import annotations

import json
import re
import struct
import uuid
import zlib
from collections import OrderedDict
from dataclasses import asdict, dataclass

import numpy as np

from service.cache.stores import Store
from service.core.standing import StandingObstacle
from service.observability import Metrics, cache_counters

_ID = re.compile(r"[0-9a-f]{32}")
_HEADER_LENGTH = struct.Struct(">I")
_FORMAT = 1
_COST_DTYPE = np.dtype("<f4")  # explicit byte order: records are shared by replicas through Redis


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


def serialize(record: StoredRiskMap) -> bytes:
    """A length-prefixed JSON header, the cost, then the JPEG as is (already compressed).

    Fused costs are zero off the hazards, so the cost is stored as a bitmask of its nonzero pixels plus their
    float32 values, zlib level 1: exact, and about 3x faster than compressing the full float32 map (whose
    ~1 MB of mostly zeros zlib must still scan)."""
    if record.cost.ndim != 2:
        raise ValueError(f"cost must be (H, W), got shape {record.cost.shape}")
    cost = np.ascontiguousarray(record.cost, dtype=_COST_DTYPE)
    nonzero = cost.view(np.uint32) != 0  # by bits, so even -0.0 round-trips
    payload = zlib.compress(np.packbits(nonzero).tobytes() + cost[nonzero].tobytes(), 1)
    header = json.dumps(
        {
            "format": _FORMAT,
            "shape": list(cost.shape),
            "max_cost": float(record.max_cost),
            "meta": record.meta,
            "obstacles": [asdict(obstacle) for obstacle in record.obstacles],
            "cost_bytes": len(payload),
            "image_bytes": len(record.frame_image),
        },
        separators=(",", ":"),
    ).encode()
    return b"".join((_HEADER_LENGTH.pack(len(header)), header, payload, record.frame_image))


def deserialize(blob: bytes) -> StoredRiskMap:
    """The inverse of serialize; raises on a record of another format or a truncated one."""
    view = memoryview(blob)
    (header_bytes,) = _HEADER_LENGTH.unpack_from(view)
    start = _HEADER_LENGTH.size + header_bytes
    header = json.loads(view[_HEADER_LENGTH.size : start].tobytes())
    if header.get("format") != _FORMAT:
        raise ValueError(f"unknown risk map record format {header.get('format')!r}")
    cost_end = start + header["cost_bytes"]
    if len(view) != cost_end + header["image_bytes"]:
        raise ValueError("truncated risk map record")
    height, width = header["shape"]
    payload = zlib.decompress(view[start:cost_end])
    mask_bytes = (height * width + 7) // 8
    nonzero = np.unpackbits(np.frombuffer(payload, np.uint8, mask_bytes), count=height * width).view(bool)
    cost = np.zeros((height, width), dtype=_COST_DTYPE)
    cost[nonzero.reshape(height, width)] = np.frombuffer(payload, _COST_DTYPE, offset=mask_bytes)
    return StoredRiskMap(
        cost=cost,
        max_cost=header["max_cost"],
        frame_image=view[cost_end:].tobytes(),
        meta=header["meta"],
        obstacles=tuple(StandingObstacle(**obstacle) for obstacle in header["obstacles"]),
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
        record = deserialize(blob)
        self._remember(riskmap_id, blob, record)
        return record

    def _remember(self, riskmap_id: str, blob: bytes, record: StoredRiskMap) -> None:
        self._recent[riskmap_id] = (blob, record)
        self._recent.move_to_end(riskmap_id)
        while len(self._recent) > self._RECENT:
            self._recent.popitem(last=False)
