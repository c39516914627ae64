"""A stream's kept corridor as /plan reads it back from the store: a record that does not read as a centreline
(another version wrote it, or it was cut short) starts the stream afresh instead of failing the plan."""

from __future__ import annotations

import pytest

from service.serving.plan import _committed


def test_a_kept_centreline_reads_back_as_points() -> None:
    points = _committed(b"[[0.0, 0.0], [1.0, 0.25], [2.0, 0.5]]")
    assert points is not None and points.shape == (3, 2) and points[2, 1] == 0.5


@pytest.mark.parametrize("record", [None, b"not json", b"[[0.0, 0.0]]", b"[[0, 0], [1]]", b"[[0, 0], [NaN, 1]]", b"{}"])
def test_anything_else_is_no_corridor(record: bytes | None) -> None:
    assert _committed(record) is None
