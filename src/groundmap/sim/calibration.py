"""Calibration sequences rendered from the simulated rig (``groundmap simulate OUT --scenario calibration``).

Layout of OUT (docs/simulator.md, "Calibration data")::

    OUT/rig.yaml               the true rig (the answer key)
    OUT/board.yaml             boards: {stereo: {cols, rows, square_m}, thermal: {...}} (inner corners)
    OUT/stereo/                recording: cam0 + cam1, checkerboard views (1 view per second)
    OUT/thermal/               recording: cam0 + cam1 + thermal0, heated checkerboard seen by left and thermal,
                           aimed at the thermal image's corners, edges and centre in turn
    OUT/visnir/                recording: cam0 + cam1 (7.5 Hz) + visnir0 (128 Hz), a lamp swept over the floor
    OUT/mount/                 left_00.png ...: a large board lying on the floor at surveyed places ahead of the
                               vehicle, and board_poses.yaml ({views: {file: vehicle_from_board 4x4}}), the input
                               of ``groundmap calibrate mount``
    OUT/truth/                 stereo_views.csv, thermal_views.csv (left_from_board per view), lamp.csv (lamp
                               position on the floor, vehicle frame, per VIS-NIR line), rig.yaml
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import yaml
from scipy.spatial.transform import Rotation

from groundmap.atomic import CALIBRATION_MARKERS, StagedOutput, atomic_write_text
from groundmap.errors import RecordingError
from groundmap.geometry import invert, make_transform
from groundmap.io.folder import FolderWriter
from groundmap.io.images import write_image
from groundmap.rig import CameraModel, Rig
from groundmap.sim.render import undistorted_rays
from groundmap.sim.rigs import CLOCK_OFFSETS_NS, Profile, get_profile, make_rig, scanner_rays_vehicle
from groundmap.types import FloatArray

T0_NS = 1_750_000_000_000_000_000
STEREO_BOARD = {"cols": 9, "rows": 6, "square_m": 0.04}
THERMAL_BOARD = {"cols": 9, "rows": 6, "square_m": 0.05}
THERMAL_Z_RANGE_M = (0.75, 1.6)
THERMAL_MAX_TILT_DEG = 45.0
# 6 heated-board views per aim target (9 of them), about a 7 s sweep at 7.5 Hz: with the saddle-refined corners
# 36 views gave the thermal principal point 0.01-0.47 % from the truth over 5 renders (bar 0.5 %), so more views
# buy the margin (docs/calibration.md).
THERMAL_VIEWS = 54
MOUNT_BOARD = {"cols": 9, "rows": 6, "square_m": 0.08}
# Where the board is laid on the floor for the mount step, vehicle frame (x forward, y left), metres: three
# placements at different distances and sides, as one would tape out on a workshop floor.
MOUNT_PLACEMENTS_XY_M = ((1.6, 0.0), (1.9, 0.35), (2.4, -0.25))
LAMP_RADIUS_M = 0.012
LAMP_SIGMA_M = 0.006  # the lamp's light spot on the floor seen by the scanner: Gaussian fall-off

ProgressFn = Callable[[str, int, int], None]


def _supersampled_rays(camera: CameraModel, n: int) -> FloatArray:
    """(n*n, H*W, 3) rays through n x n sub-pixel positions of every pixel."""
    u, v = np.meshgrid(np.arange(camera.width_px, dtype=np.float64), np.arange(camera.height_px, dtype=np.float64))
    offs = (np.arange(n) + 0.5) / n - 0.5
    out = [undistorted_rays(camera, np.stack([u.ravel() + du, v.ravel() + dv], axis=1)) for dv in offs for du in offs]
    return np.stack(out)


def board_pattern(
    rays: FloatArray, cam_from_board: FloatArray, cols: int, rows: int, square_m: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Board colour where rays (S, N, 3) hit the board plane: 1 = dark square, 0 = white; and the hit mask.

    Board frame as groundmap.calib.board: origin at inner corner 0, x along a row, y down a column, z into the
    board; the square between corner 0 and the board's interior is dark; a white margin of half a square."""
    board_from_cam = invert(cam_from_board)
    R, o = board_from_cam[:3, :3], board_from_cam[:3, 3]
    d = rays @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[..., 2]
    x = o[0] + t * d[..., 0]
    y = o[1] + t * d[..., 1]
    m = 0.5 * square_m
    hit = (t > 0) & (x > -square_m - m) & (x < cols * square_m + m) & (y > -square_m - m) & (y < rows * square_m + m)
    ix, iy = np.floor(x / square_m), np.floor(y / square_m)
    inside = (ix >= -1) & (ix <= cols - 1) & (iy >= -1) & (iy <= rows - 1)
    dark = inside & (np.mod(ix + iy, 2) == 0)
    return np.where(hit & dark, 1.0, 0.0), hit


def _random_board_pose(
    rng: np.random.Generator, cols: int, rows: int, square_m: float, z_range: tuple[float, float]
) -> FloatArray:
    R = Rotation.from_euler(
        "xyz", [rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-15, 15)], degrees=True
    ).as_matrix()
    z = rng.uniform(*z_range)
    centre = np.array([rng.uniform(-0.45, 0.45) * z, rng.uniform(-0.32, 0.32) * z, z])
    c_board = np.array([(cols - 1) * square_m / 2, (rows - 1) * square_m / 2, 0.0])
    return make_transform(R, centre - R @ c_board)


def _visible(
    camera: CameraModel, cam_from_board: FloatArray, cols: int, rows: int, square_m: float, margin_px: float
) -> bool:
    xs, ys = np.meshgrid(np.arange(-1, cols + 1) * square_m, np.arange(-1, rows + 1) * square_m)
    pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    p = pts @ cam_from_board[:3, :3].T + cam_from_board[:3, 3]
    uv, ok = camera.project(p)
    if not np.all(ok):
        return False
    return bool(
        np.all(
            (uv[:, 0] > margin_px)
            & (uv[:, 0] < camera.width_px - margin_px)
            & (uv[:, 1] > margin_px)
            & (uv[:, 1] < camera.height_px - margin_px)
        )
    )


# Where the heated board is aimed in the thermal image: its corners, edges and centre (unit offsets from the
# image centre), cycled in this order so that every prefix of the set spreads over the image.
THERMAL_TARGETS = ((-1, -1), (1, 1), (1, -1), (-1, 1), (0, -1), (0, 1), (-1, 0), (1, 0), (0, 0))


def covering_board_views(
    n_views: int,
    board: dict[str, float],
    aim: CameraModel,
    aim_from_left: FloatArray,
    others: list[tuple[CameraModel, FloatArray]],
    rng: np.random.Generator,
    z_range: tuple[float, float],
    max_tilt_deg: float,
) -> list[FloatArray]:
    """(n_views, 4, 4) left_from_board poses (metres) that cover the ``aim`` camera's image, as a careful
    calibration session would. ``aim_from_left`` (4x4) places the aim camera; ``board`` is {cols, rows, square_m}.

    View k aims at THERMAL_TARGETS[k % 9] (a corner, an edge or the centre of the aim image): a random distance
    in z_range (m), a tilt of 15 deg to max_tilt_deg about a random axis in the board plane (so about both board
    axes, either way) and up to 15 deg of roll, then the board is pushed from the image centre towards the target
    as far as it stays whole inside the aim image (3 px margin) and every camera in ``others`` (8 px margin)."""
    cols, rows, sq = int(board["cols"]), int(board["rows"]), float(board["square_m"])
    left_from_aim = invert(aim_from_left)
    c_board = np.array([(cols - 1) * sq / 2, (rows - 1) * sq / 2, 0.0])
    cx, cy = float(aim.K[0, 2]), float(aim.K[1, 2])
    half = np.array([aim.width_px / 2.0, aim.height_px / 2.0])

    def pose(R: FloatArray, z: float, target: npt.NDArray[np.float64], s: float) -> FloatArray:
        uv = np.array([[cx, cy]]) + s * target * half
        ray = undistorted_rays(aim, uv)[0]
        centre = ray / ray[2] * z
        return left_from_aim @ make_transform(R, centre - R @ c_board)

    def ok(T: FloatArray) -> bool:
        return _visible(aim, aim_from_left @ T, cols, rows, sq, 3.0) and all(
            _visible(cam, c_from_l @ T, cols, rows, sq, 8.0) for cam, c_from_l in others
        )

    poses: list[FloatArray] = []
    for k in range(n_views):
        target = np.asarray(THERMAL_TARGETS[k % len(THERMAL_TARGETS)], dtype=np.float64)
        for _ in range(200):
            axis = rng.uniform(0.0, 2 * np.pi)  # the tilt axis in the board plane: any mix of the two board axes
            tilt = Rotation.from_rotvec(
                np.radians(rng.uniform(15.0, max_tilt_deg)) * np.array([np.cos(axis), np.sin(axis), 0.0])
            )
            R = (tilt * Rotation.from_euler("z", rng.uniform(-15, 15), degrees=True)).as_matrix()
            z = float(rng.uniform(*z_range))
            if not ok(pose(R, z, target, 0.0)):
                continue
            lo, hi = 0.0, 1.0
            if ok(pose(R, z, target, hi)):
                lo = hi
            else:
                for _ in range(12):  # the farthest push towards the target that keeps the board whole
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if ok(pose(R, z, target, mid)) else (lo, mid)
            poses.append(pose(R, z, target, lo))
            break
        else:
            raise RecordingError(f"could not place a board view towards {tuple(target)} of the {aim.name} image")
    return poses


def _to_rgb(value: FloatArray, camera: CameraModel, rng: np.random.Generator, noise_dn: float) -> npt.NDArray[np.uint8]:
    img = np.clip(value, 0, 1) ** (1 / 2.2) * 255.0 + rng.normal(0.0, noise_dn, value.shape)
    g = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(camera.height_px, camera.width_px)
    return np.repeat(g[..., None], 3, axis=2)


def _board_views(
    rig: Rig,
    n_views: int,
    board: dict[str, float],
    cameras: list[tuple[CameraModel, FloatArray]],
    rng: np.random.Generator,
    z_range: tuple[float, float],
) -> list[FloatArray]:
    """Random left_from_board poses with the whole board inside every camera (camera, cam_from_left)."""
    cols, rows, sq = int(board["cols"]), int(board["rows"]), float(board["square_m"])
    poses: list[FloatArray] = []
    for _ in range(n_views * 200):
        T = _random_board_pose(rng, cols, rows, sq, z_range)
        if all(_visible(cam, c_from_l @ T, cols, rows, sq, 8.0) for cam, c_from_l in cameras):
            poses.append(T)
            if len(poses) == n_views:
                return poses
    raise RecordingError(f"could not place {n_views} board views inside every camera")


def simulate_calibration(
    out: str | Path,
    profile: str = "demo",
    seed: int = 0,
    *,
    overwrite: bool = False,
    n_views: int = 20,
    lamp_duration_s: float = 30.0,
    n_thermal_views: int | None = None,
    progress: ProgressFn | None = None,
) -> Path:
    """Write the calibration sequences (layout in the module docstring). Returns OUT.

    ``n_views`` stereo board views; ``n_thermal_views`` heated-board views (default max(THERMAL_VIEWS,
    n_views)), aimed in turn at the thermal image's corners, edges and centre (:func:`covering_board_views`)."""
    prof = get_profile(profile)
    rig = make_rig(prof)
    assert rig.stereo is not None and rig.thermal is not None and rig.visnir is not None
    out = Path(out)
    report = progress or (lambda stage, i, n: None)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA1]))
    with StagedOutput(out, overwrite=overwrite, markers=CALIBRATION_MARKERS, what="calibration set") as staged:
        tmp = staged.path
        (tmp / "truth").mkdir()
        rig.save(tmp / "rig.yaml")
        rig.save(tmp / "truth" / "rig.yaml")
        atomic_write_text(
            tmp / "board.yaml",
            yaml.safe_dump({"stereo": STEREO_BOARD, "thermal": THERMAL_BOARD, "mount": MOUNT_BOARD}, sort_keys=False),
        )
        _stereo_set(tmp / "stereo", rig, prof, rng, n_views, report)
        _thermal_set(tmp / "thermal", rig, prof, rng, n_thermal_views or max(THERMAL_VIEWS, n_views), report)
        _lamp_sweep(tmp / "visnir", rig, prof, rng, lamp_duration_s, report)
        _mount_set(tmp / "mount", rig, prof, rng, report)
    return out


def _stamp(t_s: float, sensor: str) -> int:
    return T0_NS + round(t_s * 1e9) - CLOCK_OFFSETS_NS[sensor]


def _views_csv(path: Path, stamps: list[int], poses: list[FloatArray]) -> None:
    rows = ["stamp_ns," + ",".join(f"T{i}{j}" for i in range(4) for j in range(4))]
    rows += [f"{s}," + ",".join(f"{v:.12g}" for v in T.ravel()) for s, T in zip(stamps, poses, strict=True)]
    atomic_write_text(path, "\n".join(rows) + "\n")


def _render_board_rgb(
    camera: CameraModel,
    rays: FloatArray,
    cam_from_board: FloatArray,
    board: dict[str, float],
    rng: np.random.Generator,
    prof: Profile,
) -> npt.NDArray[np.uint8]:
    dark, hit = board_pattern(rays, cam_from_board, int(board["cols"]), int(board["rows"]), float(board["square_m"]))
    val = np.where(hit, 0.85 - 0.8 * dark, 0.3)
    return _to_rgb(val.mean(axis=0), camera, rng, prof.rgb_noise_dn)


def _stereo_set(
    folder: Path, rig: Rig, prof: Profile, rng: np.random.Generator, n_views: int, report: ProgressFn
) -> None:
    st = rig.stereo
    assert st is not None
    poses = _board_views(
        rig, n_views, STEREO_BOARD, [(st.left, np.eye(4)), (st.right, st.right_from_left)], rng, (0.55, 1.3)
    )
    rl, rr = _supersampled_rays(st.left, 2), _supersampled_rays(st.right, 2)
    stamps = []
    with FolderWriter(folder, rig, nominal_rates_hz={"left": 1.0, "right": 1.0}) as w:
        for k, T in enumerate(poses):
            left = _render_board_rgb(st.left, rl, T, STEREO_BOARD, rng, prof)
            right = _render_board_rgb(st.right, rr, st.right_from_left @ T, STEREO_BOARD, rng, prof)
            stamps.append(_stamp(float(k), "stereo"))
            w.add_stereo(stamps[-1], left, right)
            report("calibration: stereo board", k + 1, len(poses))
    _views_csv(folder.parent / "truth" / "stereo_views.csv", stamps, poses)


def _thermal_set(
    folder: Path, rig: Rig, prof: Profile, rng: np.random.Generator, n_views: int, report: ProgressFn
) -> None:
    st, th = rig.stereo, rig.thermal
    assert st is not None and th is not None
    poses = covering_board_views(
        n_views,
        THERMAL_BOARD,
        th.camera,
        th.thermal_from_left,
        [(st.left, np.eye(4))],
        rng,
        THERMAL_Z_RANGE_M,
        THERMAL_MAX_TILT_DEG,
    )
    rl, rr = _supersampled_rays(st.left, 2), _supersampled_rays(st.right, 2)
    rt = _supersampled_rays(th.camera, 4)
    stamps = []
    with FolderWriter(folder, rig, nominal_rates_hz={"left": 1.0, "right": 1.0, "thermal": 1.0}) as w:
        for k, T in enumerate(poses):
            left = _render_board_rgb(st.left, rl, T, THERMAL_BOARD, rng, prof)
            right = _render_board_rgb(st.right, rr, st.right_from_left @ T, THERMAL_BOARD, rng, prof)
            dark, hit = board_pattern(
                rt,
                th.thermal_from_left @ T,
                int(THERMAL_BOARD["cols"]),
                int(THERMAL_BOARD["rows"]),
                float(THERMAL_BOARD["square_m"]),
            )
            # a heated board: the dark (absorbing) squares are hot, white squares warm, room background
            temp = np.where(hit, 29.0 + 12.0 * dark, 21.0).mean(axis=0)
            img = temp.reshape(th.camera.height_px, th.camera.width_px).astype(np.float32)
            img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, prof.thermal_netd_k, img.shape).astype(np.float32)
            stamps.append(_stamp(float(k), "stereo"))
            w.add_stereo(stamps[-1], left, right)
            w.add_thermal(_stamp(float(k), "thermal"), th.radiometric.degc_to_counts(img))
            report("calibration: heated board", k + 1, len(poses))
    _views_csv(folder.parent / "truth" / "thermal_views.csv", stamps, poses)


def lamp_position(t_s: npt.ArrayLike) -> FloatArray:
    """(N, 2) lamp position on the floor in the vehicle frame: swept across the view (y from +0.9 to -0.9 m)
    while crossing the scan line (x = 2 m) back and forth slowly."""
    t = np.asarray(t_s, dtype=np.float64)
    y = 0.9 - 1.8 * (t / max(float(t.max()) if t.size else 1.0, 1e-9))
    x = 2.0 + 0.03 * np.sin(2 * np.pi * t / 8.0)
    return np.stack([x, y], axis=-1)


def _lamp_sweep(
    folder: Path, rig: Rig, prof: Profile, rng: np.random.Generator, duration_s: float, report: ProgressFn
) -> None:
    """Vehicle at rest on a flat floor (vehicle frame = world); a lamp disc (r = 3 cm) moves on the floor."""
    st, vn = rig.stereo, rig.visnir
    assert st is not None and vn is not None
    t_line = 0.0031 + np.arange(int(duration_s * 128)) / 128.0
    t_img = 0.0031 + np.arange(int(duration_s * 7.5)) * (16 / 128.0)  # 7.5 Hz on the line clock
    path_t = np.concatenate([t_line, t_img])
    lamp_all = lamp_position(path_t)
    lamp_line, lamp_img = lamp_all[: t_line.size], lamp_all[t_line.size :]
    c_s, d_s = scanner_rays_vehicle(prof)  # the physical scanner: its plane holds the left optical centre
    s_floor = c_s[2] / -d_s[:, 2]
    floor_pts = c_s[:2] + s_floor[:, None] * d_s[:, :2]  # (P, 2): the scan line on the floor
    vfl = rig.vehicle_from_left

    class FloorView:
        """One camera's view of the floor: the floor is static and only the lamp moves, so the floor hits and the
        lamp-free image are computed once, and each frame only recomputes the pixels near the lamp."""

        def __init__(self, rays: FloatArray, vehicle_from_cam: FloatArray) -> None:
            d = rays @ vehicle_from_cam[:3, :3].T
            o = vehicle_from_cam[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -o[2] / d[..., 2]
            self.hit = t > 0
            self.x = np.where(self.hit, o[0] + t * d[..., 0], np.inf)  # (S, N) floor hits, vehicle frame
            self.y = np.where(self.hit, o[1] + t * d[..., 1], np.inf)
            tile = (np.floor(self.x / 0.3) + np.floor(self.y / 0.3)) % 2  # floor tiles, for a little structure
            self.val = np.where(self.hit, 0.22 + 0.03 * tile, 0.5)
            self.base = self.val.mean(axis=0)
            # how far a pixel's sub-samples lie from its first one on the floor (pixels seeing the floor only)
            floor = self.hit.all(axis=0)
            self.reach = float(
                np.hypot(np.ptp(self.x[:, floor], axis=0), np.ptp(self.y[:, floor], axis=0)).max(initial=0.0)
            )

        def image(self, lamp: FloatArray) -> FloatArray:
            near = np.flatnonzero(
                (self.x[0] - lamp[0]) ** 2 + (self.y[0] - lamp[1]) ** 2 <= (LAMP_RADIUS_M + self.reach) ** 2
            )
            out = self.base.copy()
            x, y = self.x[:, near], self.y[:, near]
            on = (x - lamp[0]) ** 2 + (y - lamp[1]) ** 2 <= LAMP_RADIUS_M**2
            out[near] = np.where(on, 1.0, self.val[:, near]).mean(axis=0)
            return np.asarray(out, dtype=np.float64)

    view_l = FloorView(_supersampled_rays(st.left, 2), vfl)
    view_r = FloorView(_supersampled_rays(st.right, 2), vfl @ invert(st.right_from_left))
    lines = []
    for k in range(t_line.size):
        d2 = np.sum((floor_pts - lamp_line[k]) ** 2, axis=1)
        spot = 3.0 * np.exp(-0.5 * d2 / LAMP_SIGMA_M**2)
        refl = (0.22 + spot)[:, None] * np.ones((1, vn.wavelengths_nm.size))
        refl = refl + rng.normal(0.0, prof.visnir_noise, refl.shape)
        lines.append(np.clip(refl, 0.0, 6.0))
    lamp_rows = ["t_ns,x_m,y_m"] + [
        f"{T0_NS + round(t * 1e9)},{p[0]:.6f},{p[1]:.6f}" for t, p in zip(t_line, lamp_line, strict=True)
    ]
    atomic_write_text(folder.parent / "truth" / "lamp.csv", "\n".join(lamp_rows) + "\n")
    with FolderWriter(folder, rig, nominal_rates_hz={"left": 7.5, "right": 7.5, "visnir": 128.0}) as w:
        for k in range(t_img.size):
            left = _to_rgb(view_l.image(lamp_img[k]), st.left, rng, prof.rgb_noise_dn)
            right = _to_rgb(view_r.image(lamp_img[k]), st.right, rng, prof.rgb_noise_dn)
            w.add_stereo(_stamp(float(t_img[k]), "stereo"), left, right)
            report("calibration: lamp sweep", k + 1, t_img.size)
        for k in range(t_line.size):
            w.add_visnir(_stamp(float(t_line[k]), "visnir"), lines[k], vn.wavelengths_nm)


def mount_placements() -> list[FloatArray]:
    """vehicle_from_board (4x4, metres) of each mount placement: the board flat on the floor (z = 0), face up
    (board z, into the board, points down), its rows of corners across the vehicle."""
    R_board = np.stack([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], axis=1)
    return [make_transform(R_board, [x, y, 0.0]) for x, y in MOUNT_PLACEMENTS_XY_M]


def _mount_set(folder: Path, rig: Rig, prof: Profile, rng: np.random.Generator, report: ProgressFn) -> None:
    """Left images of the mount board at each surveyed placement, and the placements as the mount step reads
    them. The floor around the board is plain (the board is what the step needs)."""
    st = rig.stereo
    assert st is not None
    folder.mkdir(parents=True)
    rl = _supersampled_rays(st.left, 2)
    placements = mount_placements()
    views: dict[str, list[list[float]]] = {}
    for k, vehicle_from_board in enumerate(placements):
        cam_from_board = rig.left_from_vehicle @ vehicle_from_board
        if not _visible(
            st.left,
            cam_from_board,
            int(MOUNT_BOARD["cols"]),
            int(MOUNT_BOARD["rows"]),
            float(MOUNT_BOARD["square_m"]),
            8.0,
        ):
            raise RecordingError(f"mount placement {k} ({MOUNT_PLACEMENTS_XY_M[k]} m) is not whole in the left image")
        img = _render_board_rgb(st.left, rl, cam_from_board, MOUNT_BOARD, rng, prof)
        name = f"left_{k:02d}.png"
        write_image(folder / name, img)
        views[name] = vehicle_from_board.tolist()
        report("calibration: mount board", k + 1, len(placements))
    atomic_write_text(folder / "board_poses.yaml", yaml.safe_dump({"views": views}, sort_keys=False))
