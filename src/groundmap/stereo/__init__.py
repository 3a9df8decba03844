"""groundmap.stereo: rectification, disparity backends, disparity -> points, point filters.

Public API (docs/stereo.md): :class:`StereoConfig`, :class:`StereoProcessor` / :class:`StereoResult`,
the backend registry :data:`BACKENDS` with the :class:`DisparityBackend` protocol, the ground band
(:func:`ground_band_search`), :func:`statistical_outlier_filter` and :func:`voxel_grid`.
"""

from groundmap.stereo.backends import BACKENDS, DisparityBackend, OpenCvSgbm, make_backend, register_backend
from groundmap.stereo.band import DisparitySearch, GroundPlane, ground_band_search
from groundmap.stereo.config import SgbmMode, StereoConfig
from groundmap.stereo.native_sgm import NativeSgm
from groundmap.stereo.points import disparity_to_points, statistical_outlier_filter, voxel_grid
from groundmap.stereo.processor import StereoProcessor, StereoResult
from groundmap.stereo.rectify import StereoRectification

__all__ = [
    "BACKENDS",
    "DisparityBackend",
    "DisparitySearch",
    "GroundPlane",
    "NativeSgm",
    "OpenCvSgbm",
    "SgbmMode",
    "StereoConfig",
    "StereoProcessor",
    "StereoRectification",
    "StereoResult",
    "disparity_to_points",
    "ground_band_search",
    "make_backend",
    "register_backend",
    "statistical_outlier_filter",
    "voxel_grid",
]
