"""Decoding bag messages without ROS: ``sensor_msgs/Image`` and ``CompressedImage`` to numpy images, VIS-NIR
line images to reflectance, ``CameraInfo`` to camera models, ``NavSatFix`` to GNSS fixes. A message the reader
cannot use raises :class:`SkipMessage` (the reader skips and reports it)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.errors import RecordingError
from groundmap.geometry import invert
from groundmap.io.base import VISNIR_REFLECTANCE_SCALE
from groundmap.io.gnss import DEFAULT_SIGMA_M, FIX_TYPES, GnssTrack
from groundmap.io.images import PngDamagedError, png_pixels_only
from groundmap.rig import CameraModel, CameraModelName, StereoRig
from groundmap.types import FixType, FloatArray, IntArray

# Supported raw encodings per role: encoding -> (numpy dtype, channels).
COLOUR_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "8UC1": ("u1", 1),
}
COUNT_ENCODINGS: dict[str, tuple[str, int]] = {"mono16": ("u2", 1), "16UC1": ("u2", 1)}
VISNIR_ENCODINGS: dict[str, tuple[str, int]] = {"mono16": ("u2", 1), "16UC1": ("u2", 1), "32FC1": ("f4", 1)}


class SkipMessage(Exception):  # noqa: N818 - a control-flow signal, caught by the reader
    """Raised by the decoders for a message the source skips (and reports)."""


def header_stamp_ns(msg: Any) -> int:
    """``header.stamp`` of a message in int64 ns (the sensor's own clock)."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def image_layout(msg: Any, encodings: dict[str, tuple[str, int]]) -> tuple[np.dtype[Any], int, int, int, int]:
    """Check a ``sensor_msgs/Image`` without touching its pixels: returns (dtype, height, width, channels, step).

    Raises :class:`SkipMessage` naming the problem for an encoding not in ``encodings`` or a data buffer that does
    not hold ``height`` rows of ``step`` bytes with ``width`` pixels each.
    """
    enc = str(msg.encoding)
    if enc not in encodings:
        raise SkipMessage(f"encoding {enc!r} is not supported here (supported: {', '.join(encodings)})")
    kind, channels = encodings[enc]
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * channels * dtype.itemsize
    size = len(msg.data)
    if h <= 0 or w <= 0:
        raise SkipMessage(f"image size {w}x{h} is empty")
    if step < row_bytes or size < step * (h - 1) + row_bytes:
        raise SkipMessage(
            f"data of {size} bytes does not hold a {w}x{h} {enc} image (step {step}, needs {row_bytes} bytes per row)"
        )
    return dtype, h, w, channels, step


def image_view(msg: Any, encodings: dict[str, tuple[str, int]]) -> npt.NDArray[Any]:
    """The pixels of a ``sensor_msgs/Image`` as (H, W[, C]) in the message's byte order and channel order,
    without a copy when rows are unpadded: a read-only view of the message buffer. Raises as :func:`image_layout`."""
    dtype, h, w, channels, step = image_layout(msg, encodings)
    data = np.asarray(msg.data, dtype=np.uint8)
    row_bytes = w * channels * dtype.itemsize
    rows = np.lib.stride_tricks.as_strided(data, shape=(h, row_bytes), strides=(step, 1), writeable=False)
    return np.ascontiguousarray(rows).view(dtype).reshape((h, w, channels) if channels > 1 else (h, w))


def decode_image(msg: Any, encodings: dict[str, tuple[str, int]]) -> npt.NDArray[Any]:
    """A ``sensor_msgs/Image`` -> RGB uint8 (H, W, 3), gray uint8 (H, W), uint16 (H, W) or float32 (H, W), in
    native byte order, C-contiguous and writeable (a copy, never a view of the bag's buffer).

    Raises :class:`SkipMessage` as :func:`image_layout` does.
    """
    img = image_view(msg, encodings)
    enc = str(msg.encoding)
    if enc.startswith("bgr"):
        img = img[:, :, 2::-1]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    return np.array(img, dtype=img.dtype.newbyteorder("="), order="C", copy=True)


def decode_visnir(msg: Any) -> npt.NDArray[np.float32]:
    """A VIS-NIR line image (n_bands, n_pixels) -> reflectance (n_pixels, n_bands) float32, fraction 0..1.

    mono16 / 16UC1 hold reflectance x 10000 and are divided in float32, exactly as the folder source divides its
    ENVI cube; 32FC1 holds the fraction. One pass, transposing as it converts.
    """
    img = image_view(msg, VISNIR_ENCODINGS)
    out = np.empty((img.shape[1], img.shape[0]), dtype=np.float32)
    if img.dtype.kind == "f":
        out[...] = img.T
    else:
        np.divide(img.T, np.float32(VISNIR_REFLECTANCE_SCALE), out=out, dtype=np.float32)
    return out


def decode_compressed(msg: Any, topic: str, t_ns: int) -> npt.NDArray[Any]:
    """A ``sensor_msgs/CompressedImage`` (JPEG, PNG) -> the arrays :func:`decode_image` gives."""
    data = np.asarray(msg.data, dtype=np.uint8)
    try:
        img = cv2.imdecode(png_pixels_only(data), cv2.IMREAD_UNCHANGED) if data.size else None
    except PngDamagedError as err:
        raise RecordingError(f"topic {topic}: compressed image at {t_ns} ns is damaged: {err}") from err
    if img is None:
        raise RecordingError(f"topic {topic}: compressed image at {t_ns} ns ({msg.format!r}) cannot be decoded")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return np.asarray(img)


def check_compressed(msg: Any) -> None:
    """Raise :class:`SkipMessage` for a ``CompressedImage`` the reader cannot decode (not JPEG/PNG, or empty)."""
    fmt = str(msg.format).lower()
    if not any(k in fmt for k in ("jpeg", "jpg", "png")) or "compresseddepth" in fmt:
        raise SkipMessage(f"compressed format {msg.format!r} is not supported (jpeg, png)")
    if len(msg.data) == 0:
        raise SkipMessage("compressed image has no data")


#: ``CameraInfo.distortion_model`` -> (groundmap model, coefficient counts accepted). ROS's plumb_bob is k1 k2 t1 t2 k3
#: (a few drivers send the first four only), rational_polynomial k1 k2 t1 t2 k3 k4 k5 k6, equidistant k1..k4 (the
#: ``fisheye`` name is OpenCV's for the same model).
DISTORTION_MODELS: dict[str, tuple[CameraModelName, tuple[int, ...]]] = {
    "plumb_bob": (CameraModelName.PINHOLE_RADTAN, (0, 4, 5)),
    "rational_polynomial": (CameraModelName.PINHOLE_RADTAN, (0, 8)),
    "equidistant": (CameraModelName.PINHOLE_EQUI, (0, 4)),
    "fisheye": (CameraModelName.PINHOLE_EQUI, (0, 4)),
    "": (CameraModelName.PINHOLE_RADTAN, (0,)),
}


def camera_model_from_info(msg: Any, name: str = "", *, rectified: bool = False) -> CameraModel:
    """A ``sensor_msgs/CameraInfo`` -> :class:`CameraModel`.

    Raw images (default): K and D with ``distortion_model`` plumb_bob (radtan 4/5), rational_polynomial (radtan 8)
    or equidistant (equi 4); another model or a coefficient count the model does not have raises
    :class:`RecordingError` naming them. ``rectified``: the images are the rectified ones (``image_rect``), whose
    camera is P's left 3x3 without distortion."""
    w, h = int(msg.width), int(msg.height)
    if rectified:
        P = np.asarray(_field(msg, "p"), dtype=np.float64).reshape(3, 4)
        return CameraModel(w, h, P[:, :3], np.zeros(0), CameraModelName.PINHOLE_RADTAN, name)
    K = np.asarray(_field(msg, "k"), dtype=np.float64).reshape(3, 3)
    D = np.asarray(_field(msg, "d"), dtype=np.float64).reshape(-1)
    dm = str(msg.distortion_model)
    if dm not in DISTORTION_MODELS:
        known = ", ".join(k for k in DISTORTION_MODELS if k)
        raise RecordingError(f"CameraInfo distortion_model {dm!r} is not supported (supported: {known})")
    model, counts = DISTORTION_MODELS[dm]
    if D.size not in counts:
        raise RecordingError(
            f"CameraInfo distortion_model {dm!r} takes {' or '.join(str(c) for c in counts if c)} coefficients in D, "
            f"got {D.size}"
        )
    if D.size == 0 and model is CameraModelName.PINHOLE_EQUI:
        D = np.zeros(4)
    return CameraModel(w, h, K, D, model, name)


def rect_from_raw(info: Any) -> FloatArray:
    """``R`` of a CameraInfo as a 4x4 transform: the rectified camera frame from the raw one (ROS convention)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(_field(info, "r"), dtype=np.float64).reshape(3, 3)
    if not np.any(T[:3, :3]):  # an all-zero R: a monocular driver that never set it
        T[:3, :3] = np.eye(3)
    return T


def stereo_from_infos(left: Any, right: Any, *, rectified: bool = False) -> StereoRig:
    """The stereo rig a pair of ROS stereo ``CameraInfo`` messages describes.

    ROS convention: ``R`` rotates each camera into the common rectified frame and the right ``P`` holds
    ``P[0, 3] = Tx = -fx * baseline``, so for the raw images ``right_from_left = R_right^T @ [I | (Tx/fx, Ty/fy, 0)]
    @ R_left``; for rectified images (``rectified``) both cameras are the rectified ones (P, no distortion) and
    ``right_from_left = [I | (Tx/fx, Ty/fy, 0)]`` (baseline ``-Tx/fx``).
    """
    P1 = np.asarray(_field(left, "p"), dtype=np.float64).reshape(3, 4)
    P2 = np.asarray(_field(right, "p"), dtype=np.float64).reshape(3, 4)
    if P2[0, 0] <= 0 or P2[1, 1] <= 0:
        raise RecordingError("the right CameraInfo's P has no focal length (P[0][0], P[1][1] must be > 0)")
    rect = np.eye(4)
    # Tx of the left P is 0 in a ROS stereo pair; a non-zero one (the left camera not at the rectified origin)
    # is taken away so only the relative position counts.
    rect[0, 3] = P2[0, 3] / P2[0, 0] - (P1[0, 3] / P1[0, 0] if P1[0, 0] > 0 else 0.0)
    rect[1, 3] = P2[1, 3] / P2[1, 1] - (P1[1, 3] / P1[1, 1] if P1[1, 1] > 0 else 0.0)
    L = camera_model_from_info(left, "left", rectified=rectified)
    R = camera_model_from_info(right, "right", rectified=rectified)
    if rectified:
        return StereoRig(L, R, rect)
    return StereoRig(L, R, invert(rect_from_raw(right)) @ rect @ rect_from_raw(left))


def _field(msg: Any, name: str) -> Any:
    """CameraInfo matrices are ``K`` in ROS 1 and ``k`` in ROS 2."""
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


# ---------------------------------------------------------------------- sensor_msgs/NavSatFix
#: ``NavSatStatus.status`` -> fix type. ROS has four states: -1 no fix, 0 unaugmented fix, 1 satellite-based
#: augmentation (SBAS: WAAS/EGNOS, and what drivers report for DGPS), 2 ground-based augmentation (GBAS: RTK,
#: float or fixed alike; -2 is ROS 2's later STATUS_UNKNOWN, read as no fix). NavSatFix cannot tell RTK float from
#: RTK fixed, so a GBAS fix is rtk-fixed unless its covariance says otherwise: a stated horizontal sigma above
#: :data:`RTK_FIXED_MAX_SIGMA_M` makes it rtk-float (drivers such as ublox_gps and septentrio_gnss_driver give the
#: receiver's own accuracy, ~1-2 cm fixed, decimetres float). The writer maps back none -1, single 0, dgps 1,
#: rtk-float and rtk-fixed 2 (a rtk-float fix with a centimetre covariance reads back as rtk-fixed).
NAVSAT_STATUS_FIX: dict[int, FixType] = {
    -2: FixType.NONE,
    -1: FixType.NONE,
    0: FixType.SINGLE,
    1: FixType.DGPS,
    2: FixType.RTK_FIXED,
}
FIX_NAVSAT_STATUS: dict[FixType, int] = {
    FixType.NONE: -1,
    FixType.SINGLE: 0,
    FixType.DGPS: 1,
    FixType.RTK_FLOAT: 2,
    FixType.RTK_FIXED: 2,
}
#: Above this horizontal 1-sigma (m) a GBAS fix is rtk-float: between rtk-fixed's ~2 cm and rtk-float's ~0.2 m.
RTK_FIXED_MAX_SIGMA_M = 0.1
#: ``position_covariance_type``: 0 unknown (the default of :data:`groundmap.io.gnss.DEFAULT_SIGMA_M` for the fix
#: type is used), 1 approximated and 3 known (the 3x3 as given, ENU row-major), 2 diagonal known (its diagonal).
COVARIANCE_UNKNOWN, COVARIANCE_APPROXIMATED, COVARIANCE_DIAGONAL_KNOWN, COVARIANCE_KNOWN = 0, 1, 2, 3
#: The values :func:`navsat_row` takes from one message: lat, lon, alt, 9 covariance terms, status, covariance type.
NAVSAT_ROW = 14


def navsat_row(msg: Any) -> list[float]:
    """The numbers of one ``sensor_msgs/NavSatFix`` (:data:`NAVSAT_ROW` of them) for :func:`navsat_track`."""
    cov = [float(c) for c in msg.position_covariance]
    return [
        float(msg.latitude),
        float(msg.longitude),
        float(msg.altitude),
        *cov,
        float(msg.status.status),
        float(msg.position_covariance_type),
    ]


def navsat_track(t_ns: IntArray, rows: FloatArray) -> tuple[GnssTrack, dict[str, tuple[npt.NDArray[np.bool_], str]]]:
    """NavSatFix rows (:func:`navsat_row`, (N, 14)) at ``t_ns`` -> the track of every row (bad ones included, so
    indexes stay the topic's) and, per reason a message is unusable, (mask, what the first one is): a status ROS
    does not define, no valid position on a fix that has one, a covariance that is no covariance. Fix types and
    covariances as :data:`NAVSAT_STATUS_FIX` and the covariance types say; vectorised."""
    n = rows.shape[0]
    status = rows[:, 12]
    cov_type = rows[:, 13]
    known = np.isin(status, list(NAVSAT_STATUS_FIX))
    fix_of_status = np.zeros(n, np.int8)
    for code, fx in NAVSAT_STATUS_FIX.items():
        fix_of_status[status == code] = fx.rank
    has_pos = known & (fix_of_status != FixType.NONE.rank)
    lat, lon, alt = rows[:, 0], rows[:, 1], rows[:, 2]
    with np.errstate(invalid="ignore"):
        pos_ok = np.isfinite(rows[:, :3]).all(axis=1) & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0)
    given = rows[:, 3:12].reshape(n, 3, 3)
    diag = np.zeros_like(given)
    idx = np.arange(3)
    diag[:, idx, idx] = given[:, idx, idx]
    cov = np.where(
        (cov_type == COVARIANCE_DIAGONAL_KNOWN)[:, None, None], diag, 0.5 * (given + given.transpose(0, 2, 1))
    )
    unknown = cov_type == COVARIANCE_UNKNOWN
    for fx in FIX_TYPES:  # covariance_type 0: the fix type's default
        h, v = DEFAULT_SIGMA_M[fx]
        sel = unknown & (fix_of_status == fx.rank)
        cov[sel] = np.diag([h * h, h * h, v * v])
    type_ok = np.isin(
        cov_type, [COVARIANCE_UNKNOWN, COVARIANCE_APPROXIMATED, COVARIANCE_DIAGONAL_KNOWN, COVARIANCE_KNOWN]
    )
    finite = np.asarray(np.isfinite(cov).all(axis=(1, 2)), dtype=bool)
    eig_min = np.full(n, -1.0)
    if finite.any():
        eig_min[finite] = np.linalg.eigvalsh(cov[finite])[:, 0]
    scale = np.maximum(np.abs(np.where(finite[:, None, None], cov, 0.0)).max(axis=(1, 2), initial=0.0), 1e-300)
    cov_ok = type_ok & finite & (eig_min >= -1e-9 * scale)
    # GBAS: rtk-float when the stated horizontal sigma is above rtk-fixed's.
    with np.errstate(invalid="ignore"):
        sigma_h = np.sqrt(np.maximum(cov[:, 0, 0], cov[:, 1, 1]))
    floated = (status == 2) & ~unknown & (sigma_h > RTK_FIXED_MAX_SIGMA_M)
    fix = np.where(floated, np.int8(FixType.RTK_FLOAT.rank), fix_of_status).astype(np.int8)
    bad_status = ~known
    bad_pos = has_pos & ~pos_ok
    bad_cov = has_pos & pos_ok & ~cov_ok
    reasons: dict[str, tuple[npt.NDArray[np.bool_], str]] = {}
    if bad_status.any():
        k = int(np.flatnonzero(bad_status)[0])
        reasons["status"] = (
            bad_status,
            f"status {status[k]:g} is not a NavSatStatus (-1 no fix, 0 fix, 1 SBAS, 2 GBAS)",
        )
    if bad_pos.any():
        k = int(np.flatnonzero(bad_pos)[0])
        reasons["position"] = (
            bad_pos,
            f"no valid position (latitude {float(lat[k])}, longitude {float(lon[k])}, altitude {float(alt[k])})",
        )
    if bad_cov.any():
        k = int(np.flatnonzero(bad_cov)[0])
        reasons["covariance"] = (
            bad_cov,
            f"position_covariance_type {cov_type[k]:g} with position_covariance "
            f"{', '.join(f'{x:g}' for x in rows[k, 3:12])} is no covariance (types 0-3, finite, positive "
            "semi-definite)",
        )
    track = GnssTrack(np.asarray(t_ns, np.int64), lat.copy(), lon.copy(), alt.copy(), cov, fix)
    return track, reasons
