"""Measured reflectance spectra (USGS splib07 / ECOSTRESS, see data/README.txt) and the sensors' spectral responses.

Every surface point's reflectance is a linear mix of the endmember spectra below; RGB and VIS-NIR are rendered
from the same mixed spectrum, so colour and spectra agree. Reflectance is a fraction (0..1).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np
import numpy.typing as npt

from groundmap.types import FloatArray

#: Endmember name -> column of ``data/spectra_400_1000nm_1nm.csv``.
ENDMEMBERS: dict[str, str] = {
    "green_grass": "usgs:Lawn Grass GDS91 green",
    "dry_grass": "usgs:Grass Golden Dry GDS480",
    "soil": "ecostress:Pale brown silty loam",
    "dry_mud": "usgs:Stonewall Playa Dry Mud 2001",
    "paving_dark": "usgs:Brick GDS355 Paving Dk Gry",
    "paving_light": "usgs:Concrete GDS375 Lt Gry Road",
    "joint_sand": "usgs:Sand GrndIsle1 no oil",
    "cast_iron": "usgs:Asphalt GDS376 Blck Road old",  # dark, spectrally flat: a proxy for a cast-iron cover
    "concrete": "usgs:Concrete WTC01-37A",
    "brick_red": "usgs:Brick GDS349 Paving Red",
    "bark": "ecostress:Pinus coulteri bark",
}
ENDMEMBER_NAMES: tuple[str, ...] = tuple(ENDMEMBERS)


@dataclass(frozen=True, eq=False)
class SpectralLibrary:
    """Endmember spectra on a 1 nm grid: wavelengths_nm (W,), reflectance (M, W) fraction, M = len(names)."""

    wavelengths_nm: FloatArray
    reflectance: FloatArray
    names: tuple[str, ...]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def at_nm(self, nm: float) -> FloatArray:
        """(M,) reflectance of every endmember at one wavelength (linear interpolation)."""
        return np.array([np.interp(nm, self.wavelengths_nm, r) for r in self.reflectance])

    def rgb_matrix(self) -> FloatArray:
        """(M, 3) linear camera RGB of each endmember under the camera responses (white = 1)."""
        resp = rgb_response(self.wavelengths_nm)
        return self.reflectance @ resp.T

    def band_matrix(self, centres_nm: npt.ArrayLike, fwhm_nm: float) -> FloatArray:
        """(M, B) band reflectances: each endmember seen through Gaussian bands of the given FWHM."""
        resp = band_response(self.wavelengths_nm, centres_nm, fwhm_nm)
        return self.reflectance @ resp.T


@lru_cache(maxsize=1)
def library() -> SpectralLibrary:
    """The packaged endmember spectra (400-1000 nm, 1 nm)."""
    text = resources.files("groundmap.sim").joinpath("data/spectra_400_1000nm_1nm.csv").read_text(encoding="utf-8")
    rows = list(csv.reader(text.splitlines()))
    header, body = rows[0], np.asarray(rows[1:], dtype=np.float64)
    cols = [header.index(ENDMEMBERS[n]) for n in ENDMEMBER_NAMES]
    return SpectralLibrary(body[:, 0].copy(), body[:, cols].T.copy(), ENDMEMBER_NAMES)


def rgb_response(wavelengths_nm: FloatArray) -> FloatArray:
    """(3, W) R, G, B responses (Gaussians at 605/540/465 nm behind an IR-cut filter at 680 nm), each summing to 1."""
    wl = np.asarray(wavelengths_nm, dtype=np.float64)
    centres, sigmas = (605.0, 540.0, 465.0), (32.0, 32.0, 28.0)
    ircut = 1.0 / (1.0 + np.exp((wl - 680.0) / 6.0))
    resp = np.stack([np.exp(-0.5 * ((wl - c) / s) ** 2) * ircut for c, s in zip(centres, sigmas, strict=True)])
    return np.asarray(resp / resp.sum(axis=1, keepdims=True), dtype=np.float64)


def band_response(wavelengths_nm: FloatArray, centres_nm: npt.ArrayLike, fwhm_nm: float) -> FloatArray:
    """(B, W) Gaussian band responses of the given FWHM, each summing to 1 (truncated at the library's range)."""
    wl = np.asarray(wavelengths_nm, dtype=np.float64)
    c = np.asarray(centres_nm, dtype=np.float64).reshape(-1, 1)
    sigma = fwhm_nm / (2.0 * np.sqrt(2.0 * np.log(2.0)))
    resp = np.exp(-0.5 * ((wl[None, :] - c) / sigma) ** 2)
    return np.asarray(resp / resp.sum(axis=1, keepdims=True), dtype=np.float64)


def ndvi(r670: npt.ArrayLike, r800: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """NDVI = (R800 - R670) / (R800 + R670); NaN where both are 0."""
    a = np.asarray(r670, dtype=np.float64)
    b = np.asarray(r800, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(a + b > 0, (b - a) / (a + b), np.nan)
