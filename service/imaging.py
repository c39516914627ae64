"""Image bytes in and out of the HTTP layer: header probing, guarded decoding, and the risk-map encodings.

Uploads are refused on their header alone (size, format) before any pixel is decoded, so a small file that
claims a huge canvas (a decompression bomb) costs nothing. Frames are JPEG or PNG; depth is a 16-bit PNG or a
16-bit binary PGM (uncompressed: nothing to inflate on either side, for a client on the same machine or network).
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

import cv2
import numpy as np

_STATUS = {
    "not_an_image": 400,
    "truncated_image": 400,
    "empty_image": 400,
    "bad_depth": 400,
    "bad_segments": 400,
    "too_many_pixels": 413,
    "unsupported_image_format": 415,
}

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"
# Markers without a length field: TEM and the restart markers RST0..RST7.
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}
# SOF0..SOF15 are 0xC0..0xCF less the three that share the range: DHT (C4), JPG (C8) and DAC (CC).
_JPEG_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Magic numbers of formats people commonly send instead, so they get a 415 that names what they sent.
_OTHER_FORMATS = (
    (b"GIF87a", 0, "GIF"),
    (b"GIF89a", 0, "GIF"),
    (b"WEBP", 8, "WebP"),
    (b"II*\x00", 0, "TIFF"),
    (b"MM\x00*", 0, "TIFF"),
    (b"ftyp", 4, "HEIF/AVIF"),
    (b"\x00\x00\x00\x0cjP  ", 0, "JPEG 2000"),
    (b"\xff\x4f\xff\x51", 0, "JPEG 2000"),
)

SEGMENTS_ENCODING = (
    "a single-channel 8- or 16-bit PNG of the frame's size, each pixel the id of the hazard it shows (0 = none), "
    "the ids given by the hazards field"
)
DEPTH_ENCODING = (
    "a single-channel 16-bit PNG or 16-bit binary PGM (P5, maxval 65535) of z-depth along the optical axis in "
    "millimetres, 0 = missing"
)
_PGM_MAGIC = b"P5"
_PGM_HEADER = re.compile(rb"P5\s+(\d{1,9})\s+(\d{1,9})\s+(\d{1,9})\s")
"""Magic, width, height, maxval, and the one whitespace byte after which the samples start."""
_PGM_MAX_HEADER = 64
"""Bytes a PGM header may take: more is not a sane depth image."""


class ImageError(Exception):
    """An upload the client must fix; ``status`` is the HTTP status to answer with, fixed by ``code``."""

    def __init__(self, code: str, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.status = _STATUS[code]
        self.code = code
        self.field = field
        self.message = message


@dataclass(frozen=True)
class ImageInfo:
    format: str
    """"jpeg" or "png"."""
    width: int
    height: int


def probe_image(data: bytes, field: str) -> ImageInfo:
    """Format and size from the header alone (PNG IHDR, JPEG frame header); never decodes pixels."""
    if not data:
        raise ImageError("not_an_image", field, "the upload is empty; send a JPEG or PNG image")
    if data.startswith(_PNG_SIGNATURE):
        return _probe_png(data, field)
    if data.startswith(_JPEG_SOI):
        return _probe_jpeg(data, field)
    for magic, offset, name in _OTHER_FORMATS:
        if data[offset : offset + len(magic)] == magic:
            raise ImageError("unsupported_image_format", field, f"this is a {name} image; send a JPEG or PNG")
    # BMP's two-byte magic alone would match text; its reserved header bytes 6..9 are zero.
    if data[:2] == b"BM" and data[6:10] == b"\x00\x00\x00\x00":
        raise ImageError("unsupported_image_format", field, "this is a BMP image; send a JPEG or PNG")
    raise ImageError("not_an_image", field, "the bytes are not a JPEG or PNG image")


def _probe_png(data: bytes, field: str) -> ImageInfo:
    if len(data) < 33:
        raise ImageError("truncated_image", field, "the PNG ends inside its header (truncated upload?)")
    if data[8:16] != b"\x00\x00\x00\x0dIHDR":
        raise ImageError("not_an_image", field, "the PNG does not start with an IHDR header chunk (corrupt file?)")
    if zlib.crc32(data[12:29]) != int.from_bytes(data[29:33], "big"):
        raise ImageError("not_an_image", field, "the PNG header fails its checksum (corrupt file?)")
    return ImageInfo("png", int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big"))


def _probe_jpeg(data: bytes, field: str) -> ImageInfo:
    """Walk the marker segments after SOI up to the first frame header (SOFn), which holds the size."""
    truncated = ImageError("truncated_image", field, "the JPEG ends before its frame header (truncated upload?)")
    position = len(_JPEG_SOI)
    while True:
        if position >= len(data):
            raise truncated
        if data[position] != 0xFF:
            raise ImageError("not_an_image", field, f"the JPEG has no marker at byte {position} (corrupt file?)")
        while position < len(data) and data[position] == 0xFF:  # any number of 0xFF fill bytes may precede
            position += 1
        if position >= len(data):
            raise truncated
        marker = data[position]
        position += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0x00, 0xD8, 0xD9, 0xDA):  # stuffing, a second SOI, EOI or scan data before any frame
            raise ImageError("not_an_image", field, "the JPEG has no frame header before its image data")
        if position + 2 > len(data):
            raise truncated
        length = int.from_bytes(data[position : position + 2], "big")
        if length < 2:
            raise ImageError("not_an_image", field, f"the JPEG has a malformed segment at byte {position}")
        if marker in _JPEG_SOF:
            # Segment: length (2), sample precision (1), height (2), width (2), component count (1).
            if position + 7 > len(data):
                raise truncated
            height = int.from_bytes(data[position + 3 : position + 5], "big")
            width = int.from_bytes(data[position + 5 : position + 7], "big")
            return ImageInfo("jpeg", width, height)
        position += length


def _png_has_iend(data: bytes) -> bool:
    """Walk the chunk lengths (no data is read) to the IEND chunk, which must fit inside ``data``."""
    offset = len(_PNG_SIGNATURE)
    while offset + 8 <= len(data):
        length = int.from_bytes(data[offset : offset + 4], "big")
        if data[offset + 4 : offset + 8] == b"IEND":
            return offset + 12 + length <= len(data)
        offset += 12 + length
    return False


def _check_size(width: int, height: int, field: str, max_pixels: int | None) -> None:
    if width == 0 or height == 0:
        raise ImageError("empty_image", field, f"the image is {width}x{height} pixels; it must not be empty")
    if max_pixels is not None and width * height > max_pixels:
        raise ImageError(
            "too_many_pixels",
            field,
            f"the image is {width}x{height} = {width * height} pixels, more than the limit of {max_pixels}; "
            "downscale it before sending",
        )


def _guard(data: bytes, field: str, max_pixels: int | None) -> ImageInfo:
    """Everything that can be checked without decoding: format, size limits, and a complete file.

    OpenCV decodes truncated files silently (grey or black below the cut), hence the end-marker checks.
    """
    info = probe_image(data, field)
    _check_size(info.width, info.height, field, max_pixels)
    if info.format == "jpeg" and not data.rstrip(b"\x00").endswith(_JPEG_EOI):
        raise ImageError("truncated_image", field, "the JPEG ends before its end-of-image marker (truncated upload?)")
    if info.format == "png" and not _png_has_iend(data):
        raise ImageError("truncated_image", field, "the PNG ends before its IEND chunk (truncated upload?)")
    return info


def _decode(data: bytes, field: str, max_pixels: int | None, flags: int) -> tuple[ImageInfo, np.ndarray]:
    info = _guard(data, field, max_pixels)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if image is None:
        raise ImageError("not_an_image", field, f"the {info.format.upper()} could not be decoded (corrupt file?)")
    if image.shape[:2] != (info.height, info.width):
        raise ImageError(
            "not_an_image",
            field,
            f"the {info.format.upper()} header says {info.width}x{info.height} but it decodes to "
            f"{image.shape[1]}x{image.shape[0]} (corrupt file?)",
        )
    return info, image


def check_image(data: bytes, field: str, max_pixels: int) -> ImageInfo:
    """Every check ``decode_image`` makes before decoding (format, size, a complete file), without decoding."""
    return _guard(data, field, max_pixels)


def decode_image(data: bytes, field: str, max_pixels: int) -> np.ndarray:
    """A JPEG or PNG upload as an (H, W, 3) uint8 BGR frame, or ImageError.

    EXIF orientation is ignored: the frame is used as the camera's sensor delivered it, which is what the
    camera calibration refers to (and keeps the decoded size equal to the probed one).
    """
    return _decode(data, field, max_pixels, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)[1]


def _gray16(image: np.ndarray) -> bool:
    return image.ndim == 2 and image.dtype == np.uint16


def _describe(info: ImageInfo, image: np.ndarray) -> str:
    channels = 1 if image.ndim == 2 else image.shape[2]
    return f"a {image.dtype.itemsize * 8}-bit {info.format.upper()} with {channels} channel(s)"


def decode_depth(data: bytes, field: str, max_pixels: int) -> np.ndarray:
    """A depth upload as (H, W) float32 metres; 0.0 where depth is missing.

    Encoding: a single-channel 16-bit PNG, or a 16-bit binary PGM, of z-depth along the optical axis (not the
    distance along the ray) in millimetres, 0 = missing; so depth_m = value / 1000, from 1 mm up to 65.535 m.
    """
    if data.startswith(_PGM_MAGIC):
        millimetres = _decode_pgm16(data, field, max_pixels)
    else:
        info = probe_image(data, field)
        if info.format != "png":
            raise ImageError("bad_depth", field, f"got a {info.format.upper()}; depth must be {DEPTH_ENCODING}")
        _, millimetres = _decode(data, field, max_pixels, cv2.IMREAD_UNCHANGED)
        if not _gray16(millimetres):
            raise ImageError("bad_depth", field, f"got {_describe(info, millimetres)}; depth must be {DEPTH_ENCODING}")
    return millimetres.astype(np.float32) / np.float32(1000.0)


def decode_segments(data: bytes, field: str, max_pixels: int) -> np.ndarray:
    """A label-image upload (``SEGMENTS_ENCODING``) as (H, W) uint16 hazard ids."""
    info = probe_image(data, field)
    if info.format != "png":
        raise ImageError("bad_segments", field, f"got a {info.format.upper()}; segments must be {SEGMENTS_ENCODING}")
    _, labels = _decode(data, field, max_pixels, cv2.IMREAD_UNCHANGED)
    if labels.ndim != 2 or labels.dtype not in (np.uint8, np.uint16):
        raise ImageError("bad_segments", field, f"got {_describe(info, labels)}; segments must be {SEGMENTS_ENCODING}")
    return labels.astype(np.uint16, copy=False)


def _decode_pgm16(data: bytes, field: str, max_pixels: int) -> np.ndarray:
    """A binary PGM's (H, W) uint16 pixels (big-endian, as Netpbm stores 16-bit samples), read strictly: magic,
    width, height and maxval separated by whitespace (no comments), one whitespace byte, then exactly
    width · height samples."""
    header = _PGM_HEADER.match(data[:_PGM_MAX_HEADER])
    if header is None:
        raise ImageError(
            "bad_depth", field, f"the PGM header is not 'P5 width height maxval'; depth must be {DEPTH_ENCODING}"
        )
    width, height, maxval = (int(value) for value in header.groups())
    if maxval != 65535:
        raise ImageError("bad_depth", field, f"got a PGM with maxval {maxval}; depth must be {DEPTH_ENCODING}")
    _check_size(width, height, field, max_pixels)
    expected, sent = width * height * 2, len(data) - header.end()
    if sent < expected:
        message = f"the PGM ends after {sent} of its {expected} bytes of samples (truncated upload?)"
        raise ImageError("truncated_image", field, message)
    if sent > expected:
        raise ImageError("bad_depth", field, f"the PGM has {sent - expected} bytes after its {width}x{height} samples")
    return np.frombuffer(data, ">u2", width * height, header.end()).reshape(height, width)


def _encode_png(image: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.dtype} array of shape {image.shape} as PNG")
    return buffer.tobytes()


def _require_2d(name: str, array: np.ndarray) -> None:
    if array.ndim != 2 or 0 in array.shape:
        raise ValueError(f"{name} must be a non-empty 2-D array, got shape {array.shape}")


def _rounded_uint16(values: np.ndarray, dtype: str = "=u2") -> np.ndarray:
    """A float64 array (consumed: worked on in place, which is most of the speed) clipped to [0, 65535] and
    rounded to the nearest whole number, as 16-bit integers of ``dtype``'s byte order."""
    return np.rint(np.clip(values, 0.0, 65535.0, out=values), out=values).astype(dtype)


def _depth_millimetres(depth_m: np.ndarray, dtype: str = "=u2") -> np.ndarray:
    """Metres to whole millimetres, clipped to [0, 65535]; NaN and <= 0 become 0 (missing)."""
    _require_2d("depth_m", depth_m)
    millimetres = np.multiply(depth_m, 1000.0, dtype=np.float64)
    np.fmax(millimetres, 0.0, out=millimetres)  # NaN becomes 0 (fmax takes the number); infinities are clipped
    return _rounded_uint16(millimetres, dtype)


def encode_depth_png(depth_m: np.ndarray) -> bytes:
    """The inverse of decode_depth, as a 16-bit PNG: small, for uploads over a slow link."""
    return _encode_png(_depth_millimetres(depth_m))


def encode_depth_pgm(depth_m: np.ndarray) -> bytes:
    """The inverse of decode_depth, as a 16-bit binary PGM: about 0.45 MB for 640x360 but nothing to compress or
    inflate, for a client next to the service."""
    millimetres = _depth_millimetres(depth_m, ">u2")  # PGM's byte order
    height, width = millimetres.shape
    return b"%s\n%d %d\n65535\n" % (_PGM_MAGIC, width, height) + millimetres.tobytes()


def _require_max_cost(max_cost: float) -> None:
    if not max_cost > 0:
        raise ValueError(f"max_cost must be > 0, got {max_cost}")


def encode_png16(cost: np.ndarray, max_cost: float) -> bytes:
    """The risk map as a 16-bit grayscale PNG: value = round(clip(cost / max_cost, 0, 1) · 65535).

    Read it back as cost = value / 65535 · max_cost (decode_png16); the step is max_cost / 65535.
    """
    _require_2d("cost", cost)
    _require_max_cost(max_cost)
    return _encode_png(_rounded_uint16(np.asarray(cost, dtype=np.float64) * (65535.0 / max_cost)))


def decode_png16(data: bytes, max_cost: float) -> np.ndarray:
    """The inverse of encode_png16: (H, W) float32 cost."""
    _require_max_cost(max_cost)
    info, image = _decode(data, "cost", None, cv2.IMREAD_UNCHANGED)
    if not _gray16(image):
        raise ValueError(f"expected a single-channel 16-bit PNG, got {_describe(info, image)}")
    return (image.astype(np.float64) / 65535.0 * max_cost).astype(np.float32)


def _require_frame(frame: np.ndarray) -> None:
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8 or 0 in frame.shape:
        raise ValueError(f"frame must be a non-empty (H, W, 3) uint8 array, got {frame.dtype} {frame.shape}")


def encode_jpeg(frame: np.ndarray, quality: int = 85) -> bytes:
    """An (H, W, 3) uint8 BGR frame as JPEG."""
    _require_frame(frame)
    ok, buffer = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("OpenCV could not encode the frame as JPEG")
    return buffer.tobytes()


def heat_overlay(frame: np.ndarray, cost: np.ndarray, max_cost: float) -> bytes:
    """A colour PNG for people: the cost through the inferno colour map, blended over the frame where cost > 0.

    Opacity rises with cost (0.35 at the faintest hazard, 0.85 at max_cost) so the road stays visible under
    mild hazards; pixels without cost are the frame's own. The frame is resized to the cost map's size.
    """
    _require_frame(frame)
    _require_2d("cost", cost)
    _require_max_cost(max_cost)
    height, width = cost.shape
    if frame.shape[:2] != (height, width):
        frame = cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA)
    normalised = np.clip(np.asarray(cost, dtype=np.float32) / np.float32(max_cost), 0.0, 1.0)
    colours = cv2.applyColorMap(np.rint(normalised * 255.0).astype(np.uint8), cv2.COLORMAP_INFERNO)
    alpha = (0.35 + 0.5 * normalised)[..., None]
    blended = np.rint(frame * (1.0 - alpha) + colours * alpha).astype(np.uint8)
    return _encode_png(np.where((cost > 0)[..., None], blended, frame))
