"""Checkerboard model and robust corner detection for visible and thermal views.

Board frame: origin at the first inner corner, x along a row of inner corners (``cols`` of them), y along the
columns (``rows`` of them), z = x cross y (into the board, away from a camera that sees its printed face);
units metres. Corners are returned in a *canonical* order so that every camera, every detector and every
polarity (visible or inverted thermal) number the same physical corner the same way: for a board whose
``cols + rows`` is odd (e.g. 9x6 inner corners) the 180-degree ambiguity is resolved by the colour of the squares,
the interior square next to corner 0 being the darker one in the image given.

Detection tries, in order, OpenCV's sector-based detector (``findChessboardCornersSB``), the classic detector
(``findChessboardCorners``) and the exhaustive sector search, all refined by ``cornerSubPix``, on the image as
given, after contrast normalisation (percentile stretch + CLAHE) and, for thermal views, on the inverted image;
small images are upsampled first.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.types import UInt8Image

MIN_DETECT_WIDTH_PX = 320  # images narrower than this are upsampled for detection (thermal 160x120)


class Polarity(StrEnum):
    """Which image polarities detection tries."""

    VISIBLE = "visible"  # as given, then contrast-normalised
    THERMAL = "thermal"  # contrast-normalised, as given and inverted (heated boards show either way)


SUBPIX_WINDOW = {Polarity.VISIBLE: 0.4, Polarity.THERMAL: 0.5}  # cornerSubPix half-window / corner spacing


@dataclass(frozen=True)
class Board:
    """A planar checkerboard: ``cols`` x ``rows`` inner corners, squares of ``square_m`` metres."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if int(self.cols) < 2 or int(self.rows) < 2:
            raise InputError(f"board: need at least 2x2 inner corners, got {self.cols}x{self.rows}")
        if not np.isfinite(self.square_m) or self.square_m <= 0:
            raise InputError(f"board: square size must be a positive number of metres, got {self.square_m}")
        object.__setattr__(self, "cols", int(self.cols))
        object.__setattr__(self, "rows", int(self.rows))
        object.__setattr__(self, "square_m", float(self.square_m))

    @classmethod
    def parse(cls, size: str, square_m: float) -> Board:
        """``"9x6"`` (inner corners, columns x rows) and the square size in metres."""
        m = re.fullmatch(r"\s*(\d+)\s*[xX*,]\s*(\d+)\s*", size)
        if m is None:
            raise InputError(f"board size {size!r}: expected inner corners as COLSxROWS, e.g. 9x6")
        return cls(int(m.group(1)), int(m.group(2)), square_m)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(cols, rows), the order OpenCV wants."""
        return (self.cols, self.rows)

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    @property
    def label(self) -> str:
        return f"{self.cols}x{self.rows}"

    def object_points(self) -> npt.NDArray[np.float32]:
        """(cols*rows, 3) float32 corner positions in the board frame, metres, in detection order."""
        k = np.arange(self.n_corners)
        pts = np.zeros((self.n_corners, 3), dtype=np.float32)
        pts[:, 0] = (k % self.cols) * self.square_m
        pts[:, 1] = (k // self.cols) * self.square_m
        return pts


@dataclass(frozen=True, eq=False)
class Detection:
    """Corners of one view: ``corners_px`` (N, 2) float32 image pixels (pixel centres at integers)."""

    corners_px: npt.NDArray[np.float32]
    method: str  # e.g. "sb", "classic+subpix", with "/clahe", "/inverted", "/x4" qualifiers
    image_size_px: tuple[int, int]  # (width, height)

    def reversed(self) -> Detection:
        """The same corners numbered from the opposite end (the board rotated 180 degrees about its normal)."""
        return Detection(np.ascontiguousarray(self.corners_px[::-1]), self.method + "/reversed", self.image_size_px)


def to_gray_u8(image: npt.NDArray[Any]) -> UInt8Image:
    """RGB uint8 (H, W, 3), gray uint8 (H, W) or uint16 counts (H, W) -> gray uint8 (H, W).

    Non-uint8 images (thermal counts) are stretched between their 0.5 and 99.5 percentiles.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = (
            np.asarray(cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY))
            if img.dtype == np.uint8
            else img[..., :3].mean(axis=2)
        )
    if img.ndim != 2:
        raise InputError(f"calibration image: expected (H, W) or (H, W, 3), got shape {img.shape}")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    return stretch_u8(img)


def stretch_u8(image: npt.NDArray[Any], lo_pct: float = 0.5, hi_pct: float = 99.5) -> UInt8Image:
    """Linear contrast stretch of any (H, W) array between two percentiles to uint8 0..255."""
    f = np.asarray(image, dtype=np.float32)
    lo, hi = np.percentile(f, [lo_pct, hi_pct])
    if hi - lo < 1e-6:
        return np.zeros(f.shape, dtype=np.uint8)
    out: UInt8Image = np.clip((f - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    return out


def _clahe(gray: UInt8Image) -> UInt8Image:
    tiles = max(2, min(8, min(gray.shape) // 64))
    return np.asarray(cv2.createCLAHE(clipLimit=3.0, tileGridSize=(tiles, tiles)).apply(gray), dtype=np.uint8)


def _subpix(gray: UInt8Image, corners: npt.NDArray[np.float32], board: Board, window: float) -> npt.NDArray[np.float32]:
    """cornerSubPix with a half-window of ``window`` corner spacings (2..11 px).

    Measured on rendered boards with known corners (docs/calibration.md): the sector detector's own corners
    bias the focal length by about +0.13 %; refined, they are within 0.06 px (visible, window 0.4) and
    0.12 px (blurred 160x120 thermal views, window 0.5; 0.2 px with 0.4) of the truth, with no measurable
    bias. On the real OpenCV set a 0.5 window makes one view an outlier, hence the two settings.
    """
    c = corners.reshape(-1, 1, 2).astype(np.float32)
    grid = c.reshape(board.rows, board.cols, 2)
    spacing = min(
        float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
        float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()),
    )
    win = int(np.clip(round(window * spacing), 2, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    cv2.cornerSubPix(gray, c, (win, win), (-1, -1), criteria)
    return c.reshape(-1, 2)


SADDLE_RADIUS_PX = 3  # half-size of the window the saddle surface is fitted on, pixels of the original image
SADDLE_PRE_BLUR_PX = 1.0  # Gaussian sigma applied before the fit, so the corner looks like a smooth saddle
SADDLE_WEIGHT_SIGMA_PX = 1.5  # Gaussian weight of the fit: the saddle's neighbourhood counts most


def _gray_float(image: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
    """(H, W) float32 intensity of an RGB, gray or counts image, at full precision (no 8-bit stretch)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3] @ np.array([0.299, 0.587, 0.114])
    return np.ascontiguousarray(img, dtype=np.float32)


def refine_saddles(
    image: npt.NDArray[Any], corners: npt.NDArray[Any], *, radius_px: int = SADDLE_RADIUS_PX, iterations: int = 4
) -> npt.NDArray[np.float32]:
    """Corners (N, 2) moved to the saddle point of a quadratic surface fitted to the image around each.

    ``cornerSubPix`` (gradient orthogonality over a window) is biased where the board's edges are short, curved
    by the lens or foreshortened: on rendered 160x120 thermal boards with known corners it leaves 0.036 px RMS
    even without noise, systematic per view, so it does not average out over views and it moved the thermal
    principal point by up to 0.5 px. A weighted least-squares fit of ``a x^2 + b xy + c y^2 + d x + e y + f``
    on the slightly blurred image, at full intensity precision, and its saddle (the stationary point, where the
    Hessian's determinant is negative) halve that (0.017 px; 0.075 -> 0.042 px on noisy 4x-supersampled views).
    A corner whose fit is not a saddle, or whose step exceeds a pixel, keeps its position.
    """
    f = np.asarray(cv2.GaussianBlur(_gray_float(image), (0, 0), SADDLE_PRE_BLUR_PX), np.float32)
    c = np.asarray(corners, np.float64).reshape(-1, 2).copy()
    if c.size == 0:
        return c.astype(np.float32)
    o = np.arange(-radius_px, radius_px + 1, dtype=np.float64)
    dy, dx = np.meshgrid(o, o, indexing="ij")
    A = np.stack([dx * dx, dx * dy, dy * dy, dx, dy, np.ones_like(dx)], axis=-1).reshape(-1, 6)
    sw = np.sqrt(np.exp(-(dx**2 + dy**2) / (2 * SADDLE_WEIGHT_SIGMA_PX**2))).reshape(-1)
    P = np.linalg.pinv(A * sw[:, None])  # (6, k*k): the weighted fit as one matrix
    n, k = c.shape[0], o.size
    for _ in range(iterations):
        mx = (c[:, 0, None, None] + dx[None]).astype(np.float32).reshape(n * k, k)
        my = (c[:, 1, None, None] + dy[None]).astype(np.float32).reshape(n * k, k)
        v = np.asarray(cv2.remap(f, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), np.float64).reshape(
            n, -1
        )
        q = (v * sw[None]) @ P.T  # (n, 6)
        H = np.stack([np.stack([2 * q[:, 0], q[:, 1]], -1), np.stack([q[:, 1], 2 * q[:, 2]], -1)], -2)
        det = np.linalg.det(H)
        saddle = det < -1e-12 * np.maximum(np.abs(H).max(axis=(1, 2)) ** 2, 1e-30)
        Hs = np.where(saddle[:, None, None], H, np.eye(2)[None])
        step = np.linalg.solve(Hs, -q[:, 3:5, None])[..., 0]
        ok = saddle & (np.abs(step).max(axis=1) < 1.0)
        c[ok] += step[ok]
    return c.astype(np.float32)


GRID_BEND_LIMIT = 0.2  # largest second difference along a row or column of corners, in corner spacings


def grid_bend(corners: npt.NDArray[Any], board: Board) -> float:
    """Largest second difference of the (N, 2) corners along any row or column, in units of the median corner
    spacing: about 0.05 for a board tilted 45 deg (perspective, lens distortion); one corner refined onto the
    wrong saddle or edge raises it to 0.3 or more."""
    g = np.asarray(corners, np.float64).reshape(board.rows, board.cols, 2)
    d2 = [g[:, :-2] - 2 * g[:, 1:-1] + g[:, 2:], g[:-2] - 2 * g[1:-1] + g[2:]]
    step = np.concatenate(
        [np.linalg.norm(np.diff(g, axis=1), axis=-1).ravel(), np.linalg.norm(np.diff(g, axis=0), axis=-1).ravel()]
    )
    bend = max(float(np.linalg.norm(d, axis=-1).max()) if d.size else 0.0 for d in d2)
    return bend / max(float(np.median(step)), 1e-9)


def _find(
    gray: UInt8Image, board: Board, refine: UInt8Image, window: float
) -> tuple[npt.NDArray[np.float32], str] | None:
    """Detect on ``gray``; refine on ``refine`` (linear contrast: CLAHE's tile-wise curves would shift corners).

    A refined grid that bends (:func:`grid_bend` above GRID_BEND_LIMIT: a corner pulled off its saddle) is
    dropped and the next detector tried."""
    flags_sb = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    # The exhaustive sector search is the slowest (seconds on a failing 640x480 view): last.
    detectors: list[tuple[str, Callable[[], Any]]] = [
        ("sb+subpix", lambda: cv2.findChessboardCornersSB(gray, board.pattern_size, flags=flags_sb)),
        ("classic+subpix", lambda: cv2.findChessboardCorners(gray, board.pattern_size, flags=flags)),
        (
            "sb-exhaustive+subpix",
            lambda: cv2.findChessboardCornersSB(gray, board.pattern_size, flags=flags_sb | cv2.CALIB_CB_EXHAUSTIVE),
        ),
    ]
    for method, detect in detectors:
        ok, corners = detect()
        if ok and corners is not None and corners.shape[0] == board.n_corners:
            refined = _subpix(refine, np.asarray(corners, np.float32), board, window)
            if grid_bend(refined, board) <= GRID_BEND_LIMIT:
                return refined, method
    return None


def _canonical(corners: npt.NDArray[np.float32], gray: UInt8Image, board: Board) -> npt.NDArray[np.float32]:
    """Number the corners so that the interior square next to corner 0 is the darker one (when decidable)."""
    if (board.cols + board.rows) % 2 == 0:
        return corners  # 180-degree symmetric colouring: the colours cannot tell the two numberings apart
    g = corners.reshape(board.rows, board.cols, 2)
    centres = 0.25 * (g[:-1, :-1] + g[:-1, 1:] + g[1:, :-1] + g[1:, 1:])  # (rows-1, cols-1, 2)
    r, k = np.meshgrid(np.arange(board.rows - 1), np.arange(board.cols - 1), indexing="ij")
    even = (r + k) % 2 == 0
    blur = cv2.GaussianBlur(gray, (0, 0), 1.5)
    mx = centres[..., 0].astype(np.float32)
    my = centres[..., 1].astype(np.float32)
    vals = cv2.remap(blur.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if float(vals[even].mean()) > float(vals[~even].mean()):
        return np.ascontiguousarray(corners[::-1])
    return corners


def detect_board(image: npt.NDArray[Any], board: Board, polarity: Polarity = Polarity.VISIBLE) -> Detection | None:
    """Find the board's inner corners in one image, or None.

    ``image``: RGB uint8 (H, W, 3), gray uint8 (H, W) or thermal uint16 counts (H, W). Returns the corners in
    canonical order (module docstring) in pixels of ``image``.
    """
    gray = to_gray_u8(image)
    h, w = gray.shape
    scale = 1
    while w * scale < MIN_DETECT_WIDTH_PX and scale < 8:
        scale *= 2
    # A small image is tried at twice that scale as well when the first finds nothing: on 160x120 heated-board
    # views with 5-7 px squares the detectors find some boards only at x4 (29 -> 32 of 36 simulated views).
    for s in (scale, 2 * scale) if scale > 1 else (1,):
        found = _detect_at_scale(gray, board, polarity, s)
        if found is not None:
            corners, tag = found
            saddles = refine_saddles(image, corners)
            if grid_bend(saddles, board) <= GRID_BEND_LIMIT:
                corners, tag = saddles, tag + "/saddle"
            return Detection(corners, tag, (w, h))
    return None


def _detect_at_scale(
    gray: UInt8Image, board: Board, polarity: Polarity, scale: int
) -> tuple[npt.NDArray[np.float32], str] | None:
    """Corners (N, 2) in pixels of ``gray`` and the method string, detected on ``gray`` upsampled ``scale`` x."""
    h, w = gray.shape
    work = (
        np.asarray(cv2.resize(gray, (w * scale, h * scale), interpolation=cv2.INTER_CUBIC), np.uint8)
        if scale > 1
        else gray
    )
    linear = stretch_u8(work, 1.0, 99.0)
    normalised = _clahe(linear)
    candidates: list[tuple[UInt8Image, str, bool]] = []
    if Polarity(polarity) is Polarity.VISIBLE:
        candidates = [(work, "", False), (normalised, "/clahe", False)]
    else:
        candidates = [(normalised, "/clahe", False), (255 - normalised, "/clahe/inverted", True)]
    for img, tag, inverted in candidates:
        found = _find(img, board, linear, SUBPIX_WINDOW[Polarity(polarity)])
        if found is None:
            continue
        corners, method = found
        # Resolve the numbering on the non-inverted image, so both polarities give the same numbering.
        corners = _canonical(corners, 255 - img if inverted else img, board)
        if scale > 1:
            corners = ((corners + 0.5) / scale - 0.5).astype(np.float32)
        return corners, method + tag + (f"/x{scale}" if scale > 1 else "")
    return None


def board_hull_mask(
    corners_px: npt.NDArray[Any], image_size_px: tuple[int, int], cell_px: int = 8
) -> npt.NDArray[np.bool_]:
    """Coarse (ceil(H/cell), ceil(W/cell)) mask of the board's outer-corner hull, for coverage figures."""
    w, h = image_size_px
    gw, gh = -(-w // cell_px), -(-h // cell_px)
    mask = np.zeros((gh, gw), dtype=np.uint8)
    hull = cv2.convexHull((np.asarray(corners_px, dtype=np.float32) / cell_px).reshape(-1, 1, 2))
    cv2.fillConvexPoly(mask, np.rint(hull).astype(np.int32), 1)
    return mask.astype(bool)


def coverage(
    detections: Sequence[npt.NDArray[Any]], image_size_px: tuple[int, int], cell_px: int = 8
) -> tuple[float, list[str]]:
    """Fraction of the image covered by the union of the boards' hulls, and the image regions (of a 3x3 split)
    no board reached ("top-left", "centre", ...)."""
    w, h = image_size_px
    union = np.zeros((-(-h // cell_px), -(-w // cell_px)), dtype=bool)
    for c in detections:
        union |= board_hull_mask(c, image_size_px, cell_px)
    names = [["top-left", "top", "top-right"], ["left", "centre", "right"], ["bottom-left", "bottom", "bottom-right"]]
    missing: list[str] = []
    gh, gw = union.shape
    for i in range(3):
        for j in range(3):
            block = union[i * gh // 3 : (i + 1) * gh // 3, j * gw // 3 : (j + 1) * gw // 3]
            if block.size and float(block.mean()) < 0.15:
                missing.append(names[i][j])
    return float(union.mean()) if union.size else 0.0, missing
