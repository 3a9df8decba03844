"""Band math on VIS-NIR reflectance spectra: band averages, NDVI (the paper's Eq 3) and the false colour.

Spectra are arrays whose last axis is the band axis, ``reflectance`` (..., B) as a fraction 0..1, with the
band centres ``wavelengths_nm`` (B,) strictly increasing. Every function is vectorised over the leading axes,
so one call handles a single spectrum (B,), a scan line (P, B) or a whole point set (M, B).

NDVI (Milella et al. 2019, Eq 3): ``(NIR - RED) / (NIR + RED)`` with RED centred at 670 nm and NIR at 800 nm.
Each of the two is the mean reflectance of the bands within ``width_nm / 2`` of the centre (the band nearest
the centre when ``width_nm`` is 0). The false colour is the paper's: red, green and blue are the means of the
first, second and last third of the bands.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.types import Float32Array, FloatArray

NDVI_RED_NM = 670.0
NDVI_NIR_NM = 800.0


def check_wavelengths(wavelengths_nm: npt.ArrayLike, name: str = "wavelengths_nm") -> FloatArray:
    """Return the band centres as a (B,) float64 array, or raise InputError if not finite and increasing."""
    wl = np.asarray(wavelengths_nm, dtype=np.float64).reshape(-1)
    if wl.size < 1 or not np.all(np.isfinite(wl)) or np.any(np.diff(wl) <= 0):
        raise InputError(
            f"{name}: expected a non-empty, finite, strictly increasing list of band centres in nm "
            f"(got {wl.size} values)"
        )
    return wl


def _check_spectra(reflectance: npt.ArrayLike, n_bands: int) -> npt.NDArray[Any]:
    r = np.asarray(reflectance)
    if r.ndim < 1 or r.shape[-1] != n_bands:
        raise InputError(
            f"reflectance: expected the last axis to hold the {n_bands} bands of wavelengths_nm, got shape {r.shape}"
        )
    if not np.issubdtype(r.dtype, np.floating):
        r = r.astype(np.float32)
    return r


def _half_step_nm(wl: FloatArray) -> float:
    return 0.5 * float(np.median(np.diff(wl))) if wl.size > 1 else 0.5


def check_covers(wavelengths_nm: npt.ArrayLike, centres_nm: npt.ArrayLike, what: str = "this index") -> FloatArray:
    """Raise InputError unless every centre lies inside the bands' span (widened by half a band step).

    The message gives the covered range, e.g. ``VIS-NIR bands cover 400.0-650.0 nm; NDVI needs 800 nm``.
    Returns the validated wavelengths (B,) float64.
    """
    wl = check_wavelengths(wavelengths_nm)
    half = _half_step_nm(wl)
    lo, hi = wl[0] - half, wl[-1] + half
    missing = sorted(float(c) for c in np.atleast_1d(np.asarray(centres_nm, dtype=np.float64)) if not lo <= c <= hi)
    if missing:
        need = ", ".join(f"{c:g} nm" for c in missing)
        raise InputError(
            f"VIS-NIR bands cover {wl[0]:.1f}-{wl[-1]:.1f} nm; {what} needs {need} "
            "(use a scanner whose range includes it, or skip this layer)"
        )
    return wl


def band_weights(wavelengths_nm: npt.ArrayLike, centre_nm: float, width_nm: float = 0.0) -> FloatArray:
    """(B,) weights, summing to 1, that average the bands within ``width_nm / 2`` of ``centre_nm``.

    With ``width_nm == 0`` (or a window narrower than the band spacing) the weight is 1 on the nearest band.
    Raises InputError when the centre lies outside the bands' span or the width is negative.
    """
    if not (np.isfinite(width_nm) and width_nm >= 0):
        raise InputError(f"width_nm: band averaging window must be >= 0 nm, got {width_nm}")
    wl = check_covers(wavelengths_nm, [centre_nm], f"a band at {centre_nm:g} nm")
    w = np.zeros(wl.size)
    inside = np.abs(wl - centre_nm) <= 0.5 * width_nm + 1e-9
    if width_nm > 0 and np.any(inside):
        w[inside] = 1.0 / np.count_nonzero(inside)
    else:
        w[int(np.argmin(np.abs(wl - centre_nm)))] = 1.0
    return w


def band_mean(
    reflectance: npt.ArrayLike, wavelengths_nm: npt.ArrayLike, centre_nm: float, width_nm: float = 0.0
) -> Float32Array:
    """Mean reflectance (...,) float32 of the bands around ``centre_nm`` (see :func:`band_weights`).

    ``reflectance`` (..., B); NaN in a used band gives NaN.
    """
    w = band_weights(wavelengths_nm, centre_nm, width_nm)
    r = _check_spectra(reflectance, w.size)
    used = np.flatnonzero(w)
    return (r[..., used].astype(np.float64) @ w[used]).astype(np.float32)


def normalized_difference(
    reflectance: npt.ArrayLike,
    wavelengths_nm: npt.ArrayLike,
    a_nm: float,
    b_nm: float,
    width_nm: float = 0.0,
    what: str = "the index",
) -> Float32Array:
    """``(R_a - R_b) / (R_a + R_b)`` per spectrum, (...,) float32; NaN where the sum is not positive.

    ``reflectance`` (..., B) fraction; band values from :func:`band_mean` with the same ``width_nm``.
    Raises InputError naming the covered range when a centre is outside the bands.
    """
    check_covers(wavelengths_nm, [a_nm, b_nm], what)
    ra = band_mean(reflectance, wavelengths_nm, a_nm, width_nm).astype(np.float64)
    rb = band_mean(reflectance, wavelengths_nm, b_nm, width_nm).astype(np.float64)
    s = ra + rb
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(s > 0, (ra - rb) / s, np.nan)
    return np.asarray(out, dtype=np.float32)


def ndvi(
    reflectance: npt.ArrayLike,
    wavelengths_nm: npt.ArrayLike,
    width_nm: float = 0.0,
    red_nm: float = NDVI_RED_NM,
    nir_nm: float = NDVI_NIR_NM,
) -> Float32Array:
    """NDVI = (NIR - RED) / (NIR + RED) (paper Eq 3), (...,) float32 in [-1, 1], NaN where undefined.

    ``reflectance`` (..., B) fraction 0..1; ``wavelengths_nm`` (B,) band centres; RED and NIR are the band
    means within ``width_nm / 2`` of 670 nm and 800 nm (exactly the nearest band when ``width_nm`` is 0).
    Raises InputError ("VIS-NIR bands cover A-B nm; NDVI needs 800 nm ...") when the bands miss a centre.
    """
    return normalized_difference(reflectance, wavelengths_nm, nir_nm, red_nm, width_nm, what="NDVI")


def false_colour(reflectance: npt.ArrayLike, n_bands: int | None = None) -> Float32Array:
    """The paper's false colour: (..., 3) float32 means of the first, second and last third of the bands.

    ``reflectance`` (..., B) with B >= 3 (the thirds are ``np.array_split`` of the band axis, so they differ in
    size by at most one band). The output keeps reflectance units (fraction); scale for display yourself.
    ``n_bands`` optionally checks the band count.
    """
    r = np.asarray(reflectance)
    if r.ndim < 1 or r.shape[-1] < 3 or (n_bands is not None and r.shape[-1] != n_bands):
        raise InputError(
            f"reflectance: false colour needs (..., B) with B >= 3"
            f"{'' if n_bands is None else f' and B = {n_bands}'}, got shape {r.shape}"
        )
    parts = np.array_split(np.arange(r.shape[-1]), 3)
    r64 = r.astype(np.float64, copy=False)
    return np.stack([r64[..., p].mean(axis=-1) for p in parts], axis=-1).astype(np.float32)


CHANNELS = ("red", "nir", "false_red", "false_green", "false_blue")  # LayerBands.channels' last axis


def _run(weights: FloatArray, what: str) -> tuple[int, int]:
    used = np.flatnonzero(weights)
    if used.size == 0 or used[-1] - used[0] + 1 != used.size or not np.allclose(weights[used], weights[used[0]]):
        raise InputError(f"{what}: expected equal weights on a contiguous run of bands")  # band_weights never does
    return int(used[0]), int(used[-1]) + 1


@dataclass(frozen=True)
class LayerBands:
    """The bands the VIS-NIR layers read, as five contiguous runs ``[start, stop)`` of band indices: NDVI's red and
    NIR windows (:func:`band_weights` with the same centres and width) and the false colour's three thirds
    (``np.array_split`` of the band axis, as :func:`false_colour`).

    :meth:`channels` turns stored values (any dtype; a folder's uint16 ENVI rows) into the five channel means in
    reflectance: integer values are summed per run in uint32 (exact: 65535 x 2^16 bands fit) and only the five
    sums are converted, so a 301-band line costs one pass over its integers instead of a float conversion of
    every band. NDVI and false colour are linear in the spectrum up to the final ratio, so the per-cell means
    of these channels give exactly the NDVI and false colour of the cell's mean spectrum.
    """

    n_bands: int
    runs: tuple[tuple[int, int], ...]  # (start, stop) per channel, in CHANNELS order
    red_nm: float = NDVI_RED_NM
    nir_nm: float = NDVI_NIR_NM
    width_nm: float = 0.0

    @classmethod
    def for_layers(
        cls,
        wavelengths_nm: npt.ArrayLike,
        width_nm: float = 0.0,
        red_nm: float = NDVI_RED_NM,
        nir_nm: float = NDVI_NIR_NM,
    ) -> LayerBands:
        """The runs for these bands; raises InputError when the bands miss an NDVI centre or are fewer than 3."""
        wl = check_covers(wavelengths_nm, [red_nm, nir_nm], "NDVI")
        if wl.size < 3:
            raise InputError(f"VIS-NIR false colour needs at least 3 bands, got {wl.size}")
        red = _run(band_weights(wl, red_nm, width_nm), "red window")
        nir = _run(band_weights(wl, nir_nm, width_nm), "NIR window")
        thirds = tuple((int(p[0]), int(p[-1]) + 1) for p in np.array_split(np.arange(wl.size), 3))
        return cls(int(wl.size), (red, nir, *thirds), float(red_nm), float(nir_nm), float(width_nm))

    @property
    def n_channels(self) -> int:
        return len(self.runs)

    def channels(self, values: npt.ArrayLike, scale: float = 1.0) -> FloatArray:
        """(..., 5) float64 mean reflectance of each run (CHANNELS order) of stored ``values`` (..., B), with
        reflectance = ``values / scale``. NaN in a float run gives NaN in that channel."""
        v = np.asarray(values)
        if v.ndim < 1 or v.shape[-1] != self.n_bands:
            raise InputError(f"values: expected the last axis to hold {self.n_bands} bands, got shape {v.shape}")
        integer = np.issubdtype(v.dtype, np.integer)
        if integer and (v.dtype.itemsize > 2 or np.issubdtype(v.dtype, np.signedinteger)):
            v = v.astype(np.int64)  # wider or signed integers: sum exactly in int64
            acc: type[np.generic] = np.int64
        else:
            acc = np.uint32 if integer else np.float64
        # The band axis last: move it first so each run is a block of whole rows (a BIL line's (B, P) rows are
        # contiguous, so the sums stream through memory once).
        vb = np.moveaxis(v, -1, 0)
        out = np.empty((*v.shape[:-1], len(self.runs)), dtype=np.float64)
        for k, (a, b) in enumerate(self.runs):  # 5 runs, each one vectorised reduction
            out[..., k] = vb[a:b].sum(axis=0, dtype=acc)
            out[..., k] /= (b - a) * float(scale)
        return out


def ndvi_from_channels(channels: npt.ArrayLike) -> Float32Array:
    """NDVI (...,) float32 from :meth:`LayerBands.channels` (or per-cell means of them); NaN where red + NIR <= 0."""
    c = np.asarray(channels, dtype=np.float64)
    red, nir = c[..., 0], c[..., 1]
    s = nir + red
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(s > 0, (nir - red) / s, np.nan)
    return np.asarray(out, dtype=np.float32)


def false_colour_from_channels(channels: npt.ArrayLike) -> Float32Array:
    """False colour (..., 3) float32 from :meth:`LayerBands.channels` (or per-cell means of them)."""
    return np.asarray(np.asarray(channels)[..., 2:5], dtype=np.float32)
