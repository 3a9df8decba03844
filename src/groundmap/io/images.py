"""Image files: decode with OpenCV, RGB order outside OpenCV, clear errors for missing or corrupt files.

libspng (PyPI ``pyspng`` 0.1.4) was measured as a faster decoder on the paper-profile recording's PNGs, same
process: 1600x1200 RGB 34 vs 40 CPU ms a frame with OpenCV's BGR->RGB included (1.2x, identical pixels), 160x120
16-bit grey no faster and returned as grey + alpha (H, W, 2). Below the 1.3x that would pay for a second decoder
and its edge cases, so OpenCV stays the only one (issue 15).
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.atomic import atomic_path
from groundmap.errors import RecordingError

# OpenCV's own warnings ("[ WARN:0@0.1] global ...") are not for groundmap's users: it says what went wrong itself.
# The user's OPENCV_LOG_LEVEL wins.
if "OPENCV_LOG_LEVEL" not in os.environ:
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Ancillary chunks that change the decoded pixels, kept: transparency (cv2 reads it into the alpha channel).
_PNG_KEEP_ANCILLARY = frozenset({b"tRNS"})


class PngDamagedError(RecordingError):
    """A PNG whose critical chunk fails its CRC: damaged on disk or in transfer."""


def png_pixels_only(data: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """The PNG ``data`` without the ancillary chunks that do not change the pixels (text, ICC profile, time,
    physical size...): libpng warns about bad ones ('libpng warning: iCCP: known incorrect sRGB profile',
    'tEXt: CRC error') straight onto the terminal from inside OpenCV, where no log level reaches. The pixels
    decode the same. ``data`` itself when there is nothing to drop (groundmap's own PNGs: a walk over the chunk
    headers, no copy); a buffer too short or malformed is returned as is for the decoder to refuse. Raises
    :class:`PngDamagedError` (no path: the caller names the file or message) for a critical chunk whose CRC fails."""
    view = np.ascontiguousarray(data, dtype=np.uint8).reshape(-1).data
    if bytes(view[:8]) != _PNG_SIGNATURE:
        return data
    keep: list[tuple[int, int]] = []
    dropped = False
    pos, n = 8, len(view)
    while pos + 12 <= n:
        length = struct.unpack_from(">I", view, pos)[0]
        kind = bytes(view[pos + 4 : pos + 8])
        end = pos + 12 + length
        if end > n:  # truncated: let the decoder (and read_image's IEND check) say so
            return data
        if kind[0] & 0x20 and kind not in _PNG_KEEP_ANCILLARY:  # lower-case first letter: ancillary
            dropped = True
        else:
            # A damaged critical chunk makes libpng print 'libpng error: ...' raw onto the terminal before
            # OpenCV gives up; the CRC says so first (~0.3 ms a MB, zlib releases the GIL).
            if zlib.crc32(view[pos + 4 : end - 4]) != struct.unpack_from(">I", view, end - 4)[0]:
                raise PngDamagedError(f"PNG chunk {kind.decode('latin-1')!r} at byte {pos} fails its CRC check")
            keep.append((pos, end))
        pos = end
        if kind == b"IEND":
            break
    if not dropped:
        return data
    parts = [bytes(view[:8]), *(bytes(view[a:b]) for a, b in keep)]
    return np.frombuffer(b"".join(parts), dtype=np.uint8)


def read_image(path: Path) -> npt.NDArray[Any]:
    """Colour -> RGB uint8 (H, W, 3); gray -> uint8 (H, W); 16-bit -> uint16 (H, W). Raises RecordingError."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError("image file is missing", path)
    data = np.fromfile(path, dtype=np.uint8)
    if data.size == 0:
        raise RecordingError("image file is empty", path)
    # libpng decodes a truncated file partially and only warns (or prints 'libpng error: PNG input buffer is
    # incomplete' raw): check the stream ended properly before decoding.
    head = data[:8].tobytes()
    if head == _PNG_SIGNATURE and not data[-12:].tobytes().endswith(b"IEND\xaeB`\x82"):
        raise RecordingError("PNG file is truncated (no IEND chunk)", path)
    if head[:2] == b"\xff\xd8" and not data[-2:].tobytes() == b"\xff\xd9":
        raise RecordingError("JPEG file is truncated (no end-of-image marker)", path)
    try:
        img = cv2.imdecode(png_pixels_only(data), cv2.IMREAD_UNCHANGED)
    except PngDamagedError as err:
        raise RecordingError(f"image file is damaged: {err}", path) from err
    if img is None:
        raise RecordingError("image file is corrupt or not an image OpenCV can decode", path)
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def write_image(
    path: Path, image: npt.NDArray[Any], png_compression: int = 1, png_params: tuple[int, ...] = ()
) -> None:
    """Write RGB uint8 / gray uint8 / uint16 images (PNG keeps 16 bits); atomically.

    png_params: more OpenCV PNG flag/value pairs, e.g. ``(cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
    cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_AVG)`` (lossless; encodes noisy camera images ~40 % faster
    than the default adaptive filtering, same size)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ext = Path(path).suffix.lower()
    params = [cv2.IMWRITE_PNG_COMPRESSION, png_compression] if ext == ".png" else []
    if ext == ".png":
        params += [int(v) for v in png_params]
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise RecordingError(f"cannot encode image of shape {img.shape} dtype {img.dtype} as {ext}", path)
    with atomic_path(Path(path)) as tmp:
        buf.tofile(tmp)
