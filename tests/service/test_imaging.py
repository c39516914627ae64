from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service import imaging
from service.imaging import (
    ImageError,
    ImageInfo,
    decode_depth,
    decode_image,
    decode_png16,
    encode_depth_pgm,
    encode_depth_png,
    encode_jpeg,
    encode_png16,
    heat_overlay,
    probe_image,
)

H, W = 36, 64
LIMIT = 10_000_000


def _frame(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _encode(extension: str, image: np.ndarray, params: list[int] | None = None) -> bytes:
    ok, buffer = cv2.imencode(extension, image, params or [])
    assert ok
    return buffer.tobytes()


def _jpeg(params: list[int] | None = None) -> bytes:
    return _encode(".jpg", _frame(), params)


def _png() -> bytes:
    return _encode(".png", _frame())


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def _png_header_only(width: int, height: int) -> bytes:
    """Signature, IHDR (8-bit RGB) and IEND, no pixel data at all: only a header-level check can answer."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return imaging._PNG_SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IEND", b"")


def _with_jpeg_size(data: bytes, width: int, height: int) -> bytes:
    """The JPEG with its baseline frame header (SOF0) rewritten to claim another size."""
    sof = data.index(b"\xff\xc0")
    return data[: sof + 5] + struct.pack(">HH", height, width) + data[sof + 9 :]


@pytest.fixture
def no_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise AssertionError("cv2.imdecode must not be reached")

    monkeypatch.setattr(imaging.cv2, "imdecode", refuse)


def _error(call: object, *args: object) -> ImageError:
    with pytest.raises(ImageError) as caught:
        call(*args)  # type: ignore[operator]
    return caught.value


# Probing.


def test_probe_reads_the_size_of_jpeg_png_and_progressive_jpeg():
    assert probe_image(_jpeg(), "image") == ImageInfo("jpeg", W, H)
    assert probe_image(_png(), "image") == ImageInfo("png", W, H)
    progressive = _jpeg([cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert b"\xff\xc2" in progressive  # SOF2: the progressive frame header
    assert probe_image(progressive, "image") == ImageInfo("jpeg", W, H)


def test_probe_walks_past_non_frame_markers_that_share_the_sof_range():
    # DHT (C4), JPG (C8) and DAC (CC) sit among SOF0..SOF15 and carry bytes that would read as a size; RST is
    # standalone (no length) and 0xFF fill bytes may precede any marker.
    decoy = b"\x00\x08\xff\xff\xff\xff\x03"
    extra = b"".join(b"\xff" + marker + struct.pack(">H", 2 + len(decoy)) + decoy for marker in (b"\xc4", b"\xc8"))
    extra += b"\xff\xcc\x00\x04\x01\x02" + b"\xff\xd3" + b"\xff\xfe\x00\x07hello" + b"\xff\xff\xff"
    data = _jpeg()
    assert probe_image(data[:2] + extra + data[2:], "image") == ImageInfo("jpeg", W, H)


def test_probe_never_decodes(no_decoding: None):
    assert probe_image(_jpeg(), "image").width == W


@pytest.mark.parametrize(
    "data",
    [b"hello, this is text", bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8)), b"\xff\xd8\x00"],
)
def test_bytes_that_are_no_image_are_refused_with_400(data: bytes):
    error = _error(decode_image, data, "image", LIMIT)
    assert (error.status, error.code, error.field) == (400, "not_an_image", "image")
    assert "JPEG" in error.message


def test_empty_upload_is_not_an_image():
    error = _error(decode_image, b"", "frame", LIMIT)
    assert (error.status, error.code) == (400, "not_an_image")
    assert "empty" in error.message
    assert str(error).startswith("frame: ")


@pytest.mark.parametrize(
    ("data", "name"),
    [
        (b"GIF89a\x40\x00\x24\x00\x00\x00\x00", "GIF"),
        (_encode(".bmp", np.zeros((H, W, 3), np.uint8)), "BMP"),
        (b"RIFF\x24\x00\x00\x00WEBPVP8 ", "WebP"),
    ],
)
def test_other_image_formats_get_415_naming_the_format(data: bytes, name: str):
    error = _error(decode_image, data, "image", LIMIT)
    assert (error.status, error.code) == (415, "unsupported_image_format")
    assert name in error.message


def test_text_starting_with_bm_is_not_taken_for_a_bmp():
    assert _error(probe_image, b"BMW motorcycles are fast", "image").code == "not_an_image"


def test_a_png_header_with_a_bad_checksum_is_refused():
    data = bytearray(_png())
    data[20] ^= 0x01  # a height bit, covered by the IHDR CRC
    assert _error(probe_image, bytes(data), "image").code == "not_an_image"


# Decoding.


def test_decode_returns_the_bgr_pixels():
    frame = _frame(3)
    decoded = decode_image(_encode(".png", frame), "image", LIMIT)
    assert decoded.dtype == np.uint8
    np.testing.assert_array_equal(decoded, frame)
    jpeg = decode_image(encode_jpeg(frame, quality=95), "image", LIMIT)
    assert jpeg.shape == (H, W, 3)


def test_grayscale_png_decodes_to_three_channels():
    gray = _frame()[..., 0]
    decoded = decode_image(_encode(".png", gray), "image", LIMIT)
    assert decoded.shape == (H, W, 3)
    np.testing.assert_array_equal(decoded[..., 2], gray)


def test_trailing_zero_padding_after_the_jpeg_end_marker_is_accepted():
    assert decode_image(_jpeg() + b"\x00" * 16, "image", LIMIT).shape == (H, W, 3)


@pytest.mark.parametrize("make", [_jpeg, _png])
def test_truncated_uploads_are_refused_with_400(make):
    data = make()
    error = _error(decode_image, data[: len(data) // 2], "image", LIMIT)
    assert (error.status, error.code) == (400, "truncated_image")
    assert "truncated upload?" in error.message


def test_the_truncation_message_is_actionable():
    data = _jpeg()
    error = _error(decode_image, data[: len(data) // 2], "image", LIMIT)
    assert str(error) == "image: the JPEG ends before its end-of-image marker (truncated upload?)"


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_every_strict_prefix_of_an_image_is_truncated(data: st.DataObject):
    jpeg, png = _jpeg(), _png()
    jpeg_cut = data.draw(st.integers(2, len(jpeg) - 1))
    png_cut = data.draw(st.integers(len(imaging._PNG_SIGNATURE), len(png) - 1))
    assert _error(decode_image, jpeg[:jpeg_cut], "image", LIMIT).code == "truncated_image"
    assert _error(decode_image, png[:png_cut], "image", LIMIT).code == "truncated_image"


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=512))
def test_arbitrary_bytes_give_an_image_or_an_image_error(data: bytes):
    try:
        decoded = decode_image(data, "image", LIMIT)
    except ImageError as error:
        assert error.status in (400, 413, 415)
    else:
        assert decoded.ndim == 3


def test_a_png_claiming_a_huge_canvas_is_refused_before_decoding(no_decoding: None):
    data = _png_header_only(100_000, 100_000)
    assert probe_image(data, "image") == ImageInfo("png", 100_000, 100_000)
    error = _error(decode_image, data, "image", LIMIT)
    assert (error.status, error.code) == (413, "too_many_pixels")
    assert "100000x100000" in error.message


def test_a_jpeg_claiming_a_huge_canvas_is_refused_before_decoding(no_decoding: None):
    data = _with_jpeg_size(_jpeg(), 60_000, 60_000)
    error = _error(decode_image, data, "image", LIMIT)
    assert (error.status, error.code) == (413, "too_many_pixels")


def test_the_pixel_limit_is_inclusive():
    data = _png()
    assert decode_image(data, "image", H * W).shape == (H, W, 3)
    assert _error(decode_image, data, "image", H * W - 1).code == "too_many_pixels"


@pytest.mark.parametrize("data", [_png_header_only(0, 10), _with_jpeg_size(_jpeg(), W, 0)])
def test_zero_sized_images_are_refused_with_400(data: bytes, no_decoding: None):
    error = _error(decode_image, data, "image", LIMIT)
    assert (error.status, error.code) == (400, "empty_image")


def test_pixels_that_disagree_with_the_header_are_refused(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(imaging.cv2, "imdecode", lambda *args: np.zeros((H + 1, W, 3), np.uint8))
    error = _error(decode_image, _jpeg(), "image", LIMIT)
    assert error.code == "not_an_image"
    assert f"{W}x{H}" in error.message


# Depth.


def test_depth_round_trips_within_a_millimetre():
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.3, 60.0, (H, W)).astype(np.float32)
    depth[:5] = 0.0
    decoded = decode_depth(encode_depth_png(depth), "depth", LIMIT)
    assert decoded.dtype == np.float32 and decoded.shape == (H, W)
    assert np.max(np.abs(decoded - depth)) <= 0.001
    assert np.all(decoded[:5] == 0.0)


def test_depth_encoding_marks_invalid_values_missing_and_clips_far_ones():
    depth = np.array([[np.nan, -2.0, 100.0, 1.5]], dtype=np.float32)
    decoded = decode_depth(encode_depth_png(depth), "depth", LIMIT)
    np.testing.assert_allclose(decoded, [[0.0, 0.0, 65.535, 1.5]], atol=1e-6)


@pytest.mark.parametrize(
    ("data", "got"),
    [
        (_encode(".png", np.full((H, W), 200, np.uint8)), "8-bit PNG with 1 channel"),
        (_encode(".png", np.full((H, W, 3), 2000, np.uint16)), "16-bit PNG with 3 channel"),
        (_jpeg(), "JPEG"),
    ],
)
def test_depth_in_any_other_encoding_is_refused(data: bytes, got: str):
    error = _error(decode_depth, data, "depth", LIMIT)
    assert (error.status, error.code, error.field) == (400, "bad_depth", "depth")
    assert got in error.message
    assert "single-channel 16-bit PNG" in error.message and "millimetres" in error.message


def test_depth_uploads_get_the_same_guards_as_frames(no_decoding: None):
    assert _error(decode_depth, _png_header_only(100_000, 100_000), "depth", LIMIT).status == 413


def test_pgm_depth_decodes_to_what_png_depth_does():
    depth = np.random.default_rng(6).uniform(0.3, 70.0, (H, W)).astype(np.float32)
    depth[0, :3] = [np.nan, -1.0, np.inf]
    data = encode_depth_pgm(depth)
    assert data.startswith(b"P5\n%d %d\n65535\n" % (W, H))
    from_png = decode_depth(encode_depth_png(depth), "depth", LIMIT)
    np.testing.assert_array_equal(decode_depth(data, "depth", LIMIT), from_png)
    np.testing.assert_array_equal(from_png[0, :3], np.float32([0.0, 0.0, 65.535]))


def _pgm(header: bytes, samples: int) -> bytes:
    return header + np.arange(samples, dtype=">u2").tobytes()


@pytest.mark.parametrize(
    ("data", "status", "code", "says"),
    [
        (_pgm(b"P5\n4 2\n255\n", 4), 400, "bad_depth", "maxval 255"),
        (_pgm(b"P5\n# a comment\n4 2\n65535\n", 8), 400, "bad_depth", "'P5 width height maxval'"),
        (_pgm(b"P5 four 2 65535\n", 8), 400, "bad_depth", "'P5 width height maxval'"),
        (_pgm(b"P5\n4 2\n65535\n", 7), 400, "truncated_image", "14 of its 16 bytes"),
        (_pgm(b"P5\n4 2\n65535\n", 9), 400, "bad_depth", "2 bytes after its 4x2 samples"),
        (_pgm(b"P5\n0 2\n65535\n", 0), 400, "empty_image", "0x2"),
        (b"P5\n100000 100000\n65535\n", 413, "too_many_pixels", "100000x100000"),
    ],
)
def test_bad_pgm_depth_is_refused(no_decoding: None, data: bytes, status: int, code: str, says: str):
    error = _error(decode_depth, data, "depth", LIMIT)
    assert (error.status, error.code, error.field) == (status, code, "depth")
    assert says in error.message


# Risk-map encodings.


def test_png16_round_trips_within_one_step():
    max_cost = 3.0
    cost = np.random.default_rng(5).uniform(0.0, max_cost, (H, W)).astype(np.float32)
    decoded = decode_png16(encode_png16(cost, max_cost), max_cost)
    assert decoded.dtype == np.float32
    assert np.max(np.abs(decoded - cost)) <= max_cost / 65535


def test_png16_stores_the_documented_values():
    raw = cv2.imdecode(np.frombuffer(encode_png16(np.array([[0.0, 1.5, 3.0, 9.0]]), 3.0), np.uint8), -1)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, [[0, 32768, 65535, 65535]])


def test_decode_png16_refuses_an_8_bit_png():
    with pytest.raises(ValueError, match="16-bit"):
        decode_png16(_encode(".png", np.zeros((H, W), np.uint8)), 3.0)


def test_encode_jpeg_respects_quality():
    frame = _frame()
    assert len(encode_jpeg(frame, quality=30)) < len(encode_jpeg(frame, quality=95))


# Heat overlay.


def _overlay(frame: np.ndarray, cost: np.ndarray) -> np.ndarray:
    data = heat_overlay(frame, cost, 3.0)
    assert probe_image(data, "overlay").format == "png"
    return decode_image(data, "overlay", LIMIT)


def test_heat_overlay_colours_only_where_there_is_cost():
    frame = _frame(6)
    cost = np.zeros((H, W), np.float32)
    cost[10:20, 30:50] = np.linspace(0.2, 3.0, 20)
    overlay = _overlay(frame, cost)
    assert overlay.shape == frame.shape
    np.testing.assert_array_equal(overlay[cost == 0], frame[cost == 0])
    assert np.all(np.any(overlay[cost > 0] != frame[cost > 0], axis=-1))


def test_heat_overlay_is_stronger_where_cost_is_higher():
    frame = np.full((H, W, 3), 128, np.uint8)
    cost = np.zeros((H, W), np.float32)
    cost[:, : W // 2] = 3.0
    cost[:, W // 2 :] = 0.3
    overlay = _overlay(frame, cost).astype(int)
    expected_high = cv2.applyColorMap(np.array([[255]], np.uint8), cv2.COLORMAP_INFERNO)[0, 0]
    np.testing.assert_allclose(overlay[0, 0], 0.15 * 128 + 0.85 * expected_high, atol=1)
    assert np.abs(overlay[0, 0] - 128).sum() > np.abs(overlay[0, -1] - 128).sum()


def test_heat_overlay_resizes_the_frame_to_the_cost_map():
    frame = cv2.resize(_frame(7), (W * 2, H * 2))
    overlay = _overlay(frame, np.zeros((H, W), np.float32))
    np.testing.assert_array_equal(overlay, cv2.resize(frame, (W, H), interpolation=cv2.INTER_AREA))
