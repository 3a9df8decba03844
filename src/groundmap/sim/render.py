"""Sensor rendering by ray casting: raw stereo images, thermal counts, VIS-NIR lines and truth disparity.

Camera rays go through the undistorted direction of every raw pixel (``cv2.undistortPoints``, once per camera),
so the images carry the rig's distortion; the VIS-NIR scanner's pixel p looks along the left camera's ray through
the rig's scan-line pixel (u(p), v(p)). Every parameter comes from the :class:`~groundmap.rig.Rig` given.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.native import DEFAULT_THREADS
from groundmap.rig import CameraModel, CameraModelName, Rig
from groundmap.sim.camera import CameraEffects, develop, gamma_tables, vignetting_map
from groundmap.sim.raycast import Shading, obstacle_look, obstacle_mix, obstacle_texture_xy, shade_rgb
from groundmap.sim.rigs import Profile
from groundmap.sim.scenario import Material
from groundmap.sim.spectra import SpectralLibrary, library
from groundmap.sim.terrain import RECIPES, Terrain, abundances
from groundmap.stereo.rectify import StereoRectification
from groundmap.types import FloatArray

SUN_DIRECTION = np.array([-0.35, 0.45, 0.82]) / np.linalg.norm([-0.35, 0.45, 0.82])
AMBIENT = 0.3
EXPOSURE = 2.4
SKY_RGB = np.array([0.80, 0.86, 0.95])
SKY_DEGC = -20.0
MAX_RANGE_M = 40.0  # the rover profiles' ray length (Profile.max_range_m)


def pixel_rays(camera: CameraModel) -> FloatArray:
    """(H*W, 3) directions (z = 1) in the camera optical frame of every raw pixel centre, row-major."""
    u, v = np.meshgrid(np.arange(camera.width_px, dtype=np.float64), np.arange(camera.height_px, dtype=np.float64))
    return undistorted_rays(camera, np.stack([u.ravel(), v.ravel()], axis=1))


def undistorted_rays(camera: CameraModel, uv_px: npt.ArrayLike) -> FloatArray:
    """(N, 3) directions (z = 1) of raw (distorted) pixel positions (N, 2)."""
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
    if camera.model is CameraModelName.PINHOLE_EQUI:
        xy = cv2.fisheye.undistortPoints(uv, camera.K, camera.dist)
    else:
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xy = cv2.undistortPointsIter(uv, camera.K, camera.dist, None, None, crit)  # type: ignore[call-overload]
    xy = xy.reshape(-1, 2)
    return np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)


@dataclass(frozen=True)
class Surface:
    """What rays hit: label (N,) uint8 (0 = nothing), abundances (N, M), albedo (N,), temperature (N,) degC,
    shading (N,) Lambertian factor, t (N,) ray parameter (NaN = no hit), points (N, 3) world."""

    label: npt.NDArray[np.uint8]
    abund: FloatArray
    albedo: FloatArray
    temperature_degc: FloatArray
    shade: FloatArray
    t: FloatArray
    points: FloatArray


@dataclass(eq=False)
class Renderer:
    terrain: Terrain
    rig: Rig
    profile: Profile
    n_threads: int = DEFAULT_THREADS
    lib: SpectralLibrary = field(default_factory=library)

    def __post_init__(self) -> None:
        assert self.rig.stereo is not None
        st = self.rig.stereo
        self.max_range_m = self.profile.max_range_m
        self.rays_left = pixel_rays(st.left)
        self.rays_right = pixel_rays(st.right)
        self.rect = StereoRectification.from_rig(st)
        self.rays_rect = self.rect.rays_in_left().reshape(-1, 3)
        self.left_from_right = np.linalg.inv(st.right_from_left)
        self.E_rgb = self.lib.rgb_matrix()
        if self.rig.thermal is not None:  # the thermal camera and the VIS-NIR scanner are optional (car profile)
            self.rays_thermal = pixel_rays(self.rig.thermal.camera)
            self.left_from_thermal = np.linalg.inv(self.rig.thermal.thermal_from_left)
        if self.rig.visnir is not None:
            self.rays_visnir = undistorted_rays(st.left, self.rig.visnir.line_in_left_px())
            self.E_bands = self.lib.band_matrix(self.rig.visnir.wavelengths_nm, self.profile.visnir_fwhm_nm)
        self.obstacles = self.terrain.obstacle_by_id()
        recipes = RECIPES.astype(np.float64)
        gamma_lut = (np.linspace(0.0, 1.0, 4096) ** (1 / 2.2) * 255.0).astype(np.float32)
        # (materials, 3 coefficients, 3 channels)
        self.shading_rgb = Shading(
            table=(recipes @ self.E_rgb).astype(np.float32),
            sun=SUN_DIRECTION,
            ambient=AMBIENT,
            exposure=EXPOSURE,
            lut=gamma_lut,
            sky=SKY_RGB.astype(np.float32),
        )
        self._gamma = gamma_tables(gamma_lut)
        self._zero_noise = np.zeros((st.left.width_px * st.left.height_px, 3), np.float32)
        self._vignetting: dict[tuple[str, float], npt.NDArray[np.float32]] = {}

    # ------------------------------------------------------------------ geometry
    def cast(
        self, world_from_cam: FloatArray, rays_cam: FloatArray
    ) -> tuple[FloatArray, FloatArray, npt.NDArray[np.float32], npt.NDArray[np.int32]]:
        """Cast camera rays (N, 3) from a camera pose; returns t (N,), origins (N, 3), normals, ids."""
        d = rays_cam @ world_from_cam[:3, :3].T
        o = np.broadcast_to(world_from_cam[:3, 3], d.shape)
        t, nrm, ids = self.terrain.scene.cast(o, d, self.max_range_m, self.n_threads)
        return t, o + np.nan_to_num(t)[:, None] * d, nrm, ids

    def surface(
        self, t: FloatArray, points: FloatArray, normals: npt.NDArray[np.float32], ids: npt.NDArray[np.int32]
    ) -> Surface:
        n = t.size
        hit = ids >= 0
        terr = ids == 0
        f = self.terrain.sample(points[:, :2], self.n_threads).astype(np.float64)  # (N, K)
        label = np.zeros(n, np.uint8)
        label[terr] = self.terrain.label_at(points[terr, :2])
        mix1, mix2, albedo, temp = f[:, 1].copy(), f[:, 2].copy(), f[:, 3].copy(), f[:, 4].copy()
        g = self.terrain.geometry
        for oid, ob in self.obstacles.items():
            m = ids == oid
            if not np.any(m):
                continue
            p = points[m]
            # the obstacle's texture: the terrain's fine appearance, looked up where the native rules say
            q = obstacle_texture_xy(p)
            q = np.stack([np.clip(q[:, 0], g.x_min_m, g.x_max_m), np.clip(q[:, 1], g.y_min_m, g.y_max_m)], axis=1)
            tex = self.terrain.sample(q, self.n_threads).astype(np.float64)
            label[m] = ob.material
            mix1[m] = mix2[m] = obstacle_mix()
            albedo[m], temp[m] = obstacle_look(tex[:, 3], p[:, 2], ob.temperature_degc)
        label[~hit] = Material.NONE
        ab = abundances(label, mix1, mix2)
        shade = AMBIENT + (1 - AMBIENT) * np.clip(normals.astype(np.float64) @ SUN_DIRECTION, 0.0, None)
        albedo = np.where(hit, np.nan_to_num(albedo, nan=1.0), 0.0)
        temp = np.where(hit, np.nan_to_num(temp, nan=SKY_DEGC), SKY_DEGC)
        return Surface(label, ab, albedo, temp, shade, np.where(hit, t, np.nan), points)

    # ------------------------------------------------------------------ sensors
    def _camera_hits(
        self, world_from_cam: FloatArray, rays: FloatArray
    ) -> tuple[
        FloatArray, npt.NDArray[np.float32], npt.NDArray[np.int32], npt.NDArray[np.uint8], npt.NDArray[np.float32]
    ]:
        """Native cast + surface lookup (obstacles with their material and the fields their look gives)."""
        return self.terrain.scene.render(world_from_cam, rays, self.max_range_m, self.n_threads)

    def rgb_noise(self, camera: CameraModel, rng: np.random.Generator) -> npt.NDArray[np.float32]:
        """(H*W, 3) float32 sensor noise (DN) of one colour image, drawn from ``rng``."""
        n = camera.width_px * camera.height_px
        noise = rng.standard_normal((n, 3), dtype=np.float32)
        noise *= np.float32(self.profile.rgb_noise_dn)  # in place: one 3.7 MB array less per image
        return noise

    def render_rgb(
        self,
        world_from_cam: FloatArray,
        rays: FloatArray,
        camera: CameraModel,
        rng: np.random.Generator,
        noise: npt.NDArray[np.float32] | None = None,
    ) -> npt.NDArray[np.uint8]:
        """RGB uint8 (H, W, 3) image of a camera at ``world_from_cam`` (rays from :func:`pixel_rays`).

        One native pass (cast, surface lookup, obstacle materials, shading): the same colours as shading the
        output of :meth:`_camera_hits` with :func:`groundmap.sim.raycast.shade_rgb`. ``noise`` (from
        :meth:`rgb_noise`, drawn ahead) replaces the draw from ``rng``.
        """
        if noise is None:
            noise = self.rgb_noise(camera, rng)
        out = self.terrain.scene.render_rgb(
            world_from_cam, rays, self.shading_rgb, noise, self.max_range_m, self.n_threads
        )
        return np.asarray(out.reshape(camera.height_px, camera.width_px, 3), dtype=np.uint8)

    def render_rgb_unfused(
        self, world_from_cam: FloatArray, rays: FloatArray, camera: CameraModel, rng: np.random.Generator
    ) -> npt.NDArray[np.uint8]:
        """:meth:`render_rgb` in separate steps (reference for tests)."""
        _, nrm, ids, label, f = self._camera_hits(world_from_cam, rays)
        noise = rng.standard_normal((ids.size, 3), dtype=np.float32) * np.float32(self.profile.rgb_noise_dn)
        out = shade_rgb(self.shading_rgb, label, f, nrm, ids, noise, self.n_threads)
        return np.asarray(out.reshape(camera.height_px, camera.width_px, 3), dtype=np.uint8)

    def stereo_noise(self, rng: np.random.Generator) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """The noise of one stereo pair (left, then right: the order :meth:`render_stereo` draws them)."""
        assert self.rig.stereo is not None
        return self.rgb_noise(self.rig.stereo.left, rng), self.rgb_noise(self.rig.stereo.right, rng)

    def render_stereo(
        self,
        world_from_left: FloatArray,
        rng: np.random.Generator,
        noise: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]] | None = None,
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
        """Left and right RGB images; ``noise`` from :meth:`stereo_noise` (drawn ahead) or drawn from ``rng``."""
        assert self.rig.stereo is not None
        nl, nr = self.stereo_noise(rng) if noise is None else noise
        left = self.render_rgb(world_from_left, self.rays_left, self.rig.stereo.left, rng, nl)
        right = self.render_rgb(world_from_left @ self.left_from_right, self.rays_right, self.rig.stereo.right, rng, nr)
        return left, right

    def frame_shading(self, gain: float, sun_share: float) -> Shading:
        """The shading of one frame under camera effects: exposure times ``gain`` (the sky too: it is seen
        through the same exposure), the direct sun times ``sun_share`` (a shadowed stretch)."""
        base = self.shading_rgb
        return Shading(
            table=base.table,
            sun=SUN_DIRECTION * float(sun_share),
            ambient=AMBIENT,
            exposure=EXPOSURE * float(gain),
            lut=base.lut,
            sky=(SKY_RGB * float(gain)).astype(np.float32),
        )

    def render_stereo_effects(
        self,
        world_from_left_sub: FloatArray,
        effects: CameraEffects,
        gains: tuple[float, float],
        sun_share: float,
        analog_gain: float,
        noise: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]],
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
        """Left and right images under camera effects. world_from_left_sub: (S, 4, 4) left poses over the exposure
        (S = ``effects.blur_samples``, averaged in linear light: motion blur); gains (left, right) relative to the
        nominal exposure; noise: the pair's draws from :meth:`stereo_noise` (flat DN noise, or standard normals
        times ``rgb_noise_dn`` that the sensor model rescales)."""
        assert self.rig.stereo is not None
        st = self.rig.stereo
        poses = np.asarray(world_from_left_sub, dtype=np.float64).reshape(-1, 4, 4)
        out = []
        for cam, rays, gain, nz, right in (
            (st.left, self.rays_left, gains[0], noise[0], False),
            (st.right, self.rays_right, gains[1], noise[1], True),
        ):
            shading = self.frame_shading(gain, sun_share)
            h, w = cam.height_px, cam.width_px
            if not effects.post_processed:
                img = self.terrain.scene.render_rgb(
                    poses[poses.shape[0] // 2] @ (self.left_from_right if right else np.eye(4)),
                    rays,
                    shading,
                    nz,
                    self.max_range_m,
                    self.n_threads,
                )
                out.append(np.asarray(img.reshape(h, w, 3), dtype=np.uint8))
                continue
            lin_of_dn, lut = self._gamma
            acc = np.zeros((h * w, 3), np.float32)
            for pose in poses:
                dn = self.terrain.scene.render_rgb(
                    pose @ self.left_from_right if right else pose,
                    rays,
                    shading,
                    self._zero_noise,
                    self.max_range_m,
                    self.n_threads,
                )
                acc += lin_of_dn[dn]
            acc *= np.float32(1.0 / poses.shape[0])
            lin = acc.reshape(h, w, 3)
            if effects.vignetting > 0.0:
                key = (cam.name, effects.vignetting)
                if key not in self._vignetting:
                    self._vignetting[key] = vignetting_map(w, h, cam.K[0, 2], cam.K[1, 2], effects.vignetting)
                lin = lin * self._vignetting[key]
            normal = nz.reshape(h, w, 3) * np.float32(1.0 / max(self.profile.rgb_noise_dn, 1e-6))
            out.append(develop(lin, lut, normal, effects, analog_gain, self.profile.rgb_noise_dn))
        return out[0], out[1]

    def render_disparity(self, world_from_left: FloatArray) -> npt.NDArray[np.float32]:
        """(H, W) float32 truth disparity in rectified left geometry (d = f B / z_rect), NaN where no surface."""
        t = self.terrain.scene.render_depth(world_from_left, self.rays_rect, self.max_range_m, self.n_threads)
        # rays have z_rect = 1, so t = z_rect
        w, h = self.rect.size_px
        return self.rect.disparity_from_depth(t).reshape(h, w)

    def render_thermal(self, world_from_left: FloatArray, rng: np.random.Generator) -> npt.NDArray[np.uint16]:
        """uint16 (120, 160) radiometric counts of the thermal camera (rig radiometric model)."""
        assert self.rig.thermal is not None
        cam = self.rig.thermal.camera
        _, _, ids, _, f = self._camera_hits(world_from_left @ self.left_from_thermal, self.rays_thermal)
        temp = np.where(ids >= 0, np.nan_to_num(f[:, 4], nan=SKY_DEGC), SKY_DEGC)
        img = temp.reshape(cam.height_px, cam.width_px).astype(np.float32)
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), 0.6), dtype=np.float32)
        img = img + rng.normal(0.0, self.profile.thermal_netd_k, img.shape).astype(np.float32)
        return self.rig.thermal.radiometric.degc_to_counts(img)

    def render_visnir(self, world_from_left: FloatArray, rng: np.random.Generator) -> npt.NDArray[np.float64]:
        """(L, P, B) reflectance of L scan lines, one left-camera pose (L, 4, 4) each."""
        T = np.asarray(world_from_left).reshape(-1, 4, 4)
        nl, P = T.shape[0], self.rays_visnir.shape[0]
        d = np.einsum("lij,pj->lpi", T[:, :3, :3], self.rays_visnir).reshape(-1, 3)
        o = np.repeat(T[:, :3, 3], P, axis=0)
        t, nrm, ids = self.terrain.scene.cast(o, d, self.max_range_m, self.n_threads)
        s = self.surface(t, o + np.nan_to_num(t)[:, None] * d, nrm, ids)
        flat = AMBIENT + (1 - AMBIENT) * SUN_DIRECTION[2]
        refl = (s.abund @ self.E_bands) * (s.albedo * s.shade / flat)[:, None]
        refl *= 1.0 + rng.normal(0.0, 0.01, (refl.shape[0], 1))
        refl += rng.normal(0.0, self.profile.visnir_noise, refl.shape)
        return np.asarray(np.clip(refl, 0.0, 6.0).reshape(nl, P, -1), dtype=np.float64)
