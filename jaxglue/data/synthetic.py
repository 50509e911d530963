"""jaxglue's embedded dataset: procedurally textured rooms seen by a handheld RGB-D + IMU rig.

``python train.py`` must work on a fresh machine without downloads, so jaxglue renders its
own InteriorNet-like data and writes it in the ETH3D SLAM layout, which the ETH3D reader
then reads like any real sequence (``data_specs/synthetic.md``):

* Scene: a room (floor, ceiling, four walls) with boxes and thin panels at several depths
  along the walls; every surface carries its own procedural texture (multi-scale blobs,
  shapes and strokes: hundreds of repeatable SIFT/ORB keypoints per frame), different per
  sequence (the sequence seed).
* Rendering: exact ray casting (ray/box slab tests) in JAX, so the depth is the exact
  z-depth of the textured surface; 640x480, pinhole K, no distortion (``random_camera``:
  each sequence draws its own resolution, field of view and principal point, see
  ``draw_camera``).
* Motion: a smooth 6-DoF handheld-like trajectory, sums of sinusoids in position and in the
  rotation vector, so angular velocity and acceleration are analytic. The IMU (200 Hz, body
  frame = IMU frame with a non-trivial camera-IMU extrinsic) measures
  omega_imu = R_ic J_r(phi) phi' and specific force f = R_wi^T (p_imu'' - g), plus white noise
  and bias random walks with EuRoC's densities (configurable, or off). Camera at 30 Hz.
* Camera effects (``Photometric``, on by default; ``photometric=None`` gives the ideal
  images): auto-exposure drift and per-sequence gamma, vignetting, a smooth illumination
  gradient that differs per frame, motion blur from the camera's angular velocity during the
  exposure, defocus blur, shot + read noise, and JPEG compression at a random quality (the
  colour frames are stored as JPEG, like TUM/ETH3D-style real recordings re-encoded).
* Textures: procedural by default; ``texture_dir`` mixes in crops of real photographs
  (any folder of images, read offline), and the one photograph matplotlib ships
  (``grace_hopper.jpg``) is always among them.
* Deterministic: the same config and seed give the same files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from functools import partial
from pathlib import Path
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxglue import geometry
from jaxglue.checkpoint import atomic_replace, make_tmp_dir, recover
from jaxglue.imu import EUROC_NOISE, ImuNoise
from jaxglue.data.common import DataError, image_file_problem

MAX_BOXES = 10
TILE = 1024               # texels per texture tile side
TEXELS_PER_M = 220.0      # texture resolution on the surfaces (4.5 mm texels)
GRID = 4                  # atlas is GRID x GRID tiles
GRAVITY = np.array([0.0, 0.0, -9.81])
DEPTH_SCALE = 5000.0
META_FILE = "jaxglue_synthetic.json"  # what marks a folder as a complete sequence jaxglue wrote


class Photometric(NamedTuple):
    """Camera effects applied to every rendered frame (see the module docstring).

    exposure_std: std of log gain (auto-exposure drift, smooth over ~1 s).  gamma: range of the
    per-sequence response exponent.  vignetting: max relative darkening at the corners.
    light_gradient: max relative illumination change across the image.  exposure_ms: shutter
    time for the motion blur.  defocus_px: max Gaussian blur sigma.  read_noise: grey levels
    (std).  shot_noise: variance per grey level.  jpeg_quality: (lo, hi) JPEG quality range.
    """

    exposure_std: float = 0.25
    gamma: tuple[float, float] = (0.8, 1.25)
    vignetting: float = 0.35
    light_gradient: float = 0.3
    exposure_ms: float = 12.0
    defocus_px: float = 1.0
    read_noise: float = 2.0
    shot_noise: float = 0.15
    jpeg_quality: tuple[int, int] = (70, 95)


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """What to generate. Defaults make the embedded training set (~1.5 min on 2 cores)."""

    sequences: int = 8
    duration_s: float = 8.0
    camera_hz: float = 30.0
    imu_hz: float = 200.0
    width: int = 640
    height: int = 480
    focal: float = 525.0
    imu_noise: ImuNoise | None = EUROC_NOISE   # None: exact IMU
    initial_gyro_bias_std: float = 0.0           # rad/s, drawn once per sequence
    initial_accel_bias_std: float = 0.0          # m/s^2
    photometric: Photometric | None = Photometric()   # None: ideal images (stored as PNG)
    texture_dir: str | None = None               # folder of photographs mixed into the textures
    photo_fraction: float = 0.5                  # share of surfaces textured with a photograph
    # each sequence its own camera (draw_camera): resolution 320x240 to 1280x720, horizontal
    # field of view 50-95 deg, principal point off-centre; width / height / focal unused
    random_camera: bool = False
    seed: int = 0

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["imu_noise"] = None if self.imu_noise is None else dict(self.imu_noise._asdict())
        d["photometric"] = None if self.photometric is None else dict(self.photometric._asdict())
        return json.loads(json.dumps(d))  # the form it takes in jaxglue_synthetic.json (lists)


# ----------------------------------------------------------------------------- scene

@dataclasses.dataclass
class Scene:
    room: np.ndarray          # [3] room size (x, y, z); the room spans [0, size]
    box_c: np.ndarray         # [MAX_BOXES, 3] centres
    box_h: np.ndarray         # [MAX_BOXES, 3] half sizes
    box_yaw: np.ndarray       # [MAX_BOXES]
    box_on: np.ndarray        # [MAX_BOXES] bool
    shade: np.ndarray         # [6 + 6 * MAX_BOXES] brightness per face
    tint: np.ndarray          # [1 + MAX_BOXES, 3] BGR colour per object (room = 0)
    atlas: np.ndarray         # [GRID * TILE, GRID * TILE] uint8 texture atlas
    free: np.ndarray          # [2, 3] lower / upper corner of the box the camera stays in


def _texture(rng: np.random.Generator) -> np.ndarray:
    """One TILE x TILE texture: multi-scale noise, shapes at many sizes and strokes (uint8).

    Sized so that a 640x480 view at 1-4 m sees hundreds of corner- and blob-like structures
    (what SIFT and ORB fire on), like posters, shelves and clutter in a real room.
    """
    img = np.zeros((TILE, TILE), np.float32)
    for cells, amp in ((4, 60), (16, 40), (64, 25), (256, 12)):
        noise = rng.uniform(-1, 1, (cells, cells)).astype(np.float32)
        img += amp * cv2.resize(noise, (TILE, TILE), interpolation=cv2.INTER_CUBIC)
    img = np.clip(img + 128, 0, 255).astype(np.uint8)
    n_shapes = int(rng.integers(1000, 1600))
    sizes = np.exp(rng.uniform(np.log(3), np.log(40), n_shapes))  # many small, few large
    for r in sorted(sizes, reverse=True):  # large first, small on top
        kind = rng.integers(0, 4)
        c = (int(rng.integers(0, TILE)), int(rng.integers(0, TILE)))
        col = int(rng.integers(0, 256))
        r = int(r)
        if kind == 0:
            cv2.circle(img, c, r, col, -1, cv2.LINE_AA)
        elif kind == 1:
            d = (int(rng.integers(r, 2 * r + 2)), int(rng.integers(r, 2 * r + 2)))
            cv2.rectangle(img, c, (c[0] + d[0], c[1] + d[1]), col, -1)
        elif kind == 2:
            pts = np.array(c) + rng.integers(-2 * r, 2 * r + 1, (int(rng.integers(3, 6)), 2))
            cv2.fillPoly(img, [pts.astype(np.int32)], col, cv2.LINE_AA)
        else:
            e = (c[0] + int(rng.integers(-4 * r, 4 * r + 1)), c[1] + int(rng.integers(-4 * r, 4 * r + 1)))
            cv2.line(img, c, e, col, max(1, r // 4), cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 0.8)  # no sub-texel detail: no aliasing in renders


def photo_paths(texture_dir: str | None) -> list[Path]:
    """Photographs for textures: matplotlib's sample photograph plus the images in `texture_dir`."""
    import matplotlib

    paths = [Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"]
    paths = [p for p in paths if p.is_file()]
    if texture_dir is not None:
        d = Path(texture_dir)
        if not d.is_dir():
            raise ValueError(f"texture_dir: {d} is not a folder")
        found = sorted(p for p in d.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".ppm", ".bmp"))
        if not found:
            raise ValueError(f"texture_dir: no .jpg/.png/.ppm/.bmp images in {d}")
        paths += found
    return paths


def _photo_texture(rng: np.random.Generator, path: Path) -> np.ndarray:
    """A TILE x TILE texture from a random crop of a photograph (random scale, flip, rotation)."""
    problem = image_file_problem(path)
    img = None if problem else cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"texture_dir: {path} is not a readable image" + (f" ({problem})" if problem else ""))
    H, W = img.shape
    side = int(min(H, W) * rng.uniform(0.35, 1.0))
    y, x = int(rng.integers(0, H - side + 1)), int(rng.integers(0, W - side + 1))
    tile = cv2.resize(img[y:y + side, x:x + side], (TILE, TILE), interpolation=cv2.INTER_CUBIC)
    tile = np.rot90(tile, int(rng.integers(0, 4)))
    if rng.uniform() < 0.5:
        tile = tile[:, ::-1]
    return cv2.GaussianBlur(np.ascontiguousarray(tile), (0, 0), 0.8)


def make_scene(rng: np.random.Generator, photos: list[Path] | None = None, photo_fraction: float = 0.0) -> Scene:
    """A random room. With `photos`, each surface tile is a photograph crop with probability
    `photo_fraction` (at most one tile when only one photograph is available)."""
    room = np.array([rng.uniform(5.0, 8.0), rng.uniform(4.5, 7.0), rng.uniform(2.6, 3.2)])
    band = 1.3  # boxes stand in a band along the walls; the camera moves inside
    c = np.zeros((MAX_BOXES, 3))
    h = np.full((MAX_BOXES, 3), 0.1)
    yaw = np.zeros(MAX_BOXES)
    on = np.zeros(MAX_BOXES, bool)
    n = int(rng.integers(5, MAX_BOXES + 1))
    for b in range(n):
        wall = rng.integers(0, 4)
        panel = rng.uniform() < 0.3
        hs = np.array([rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.7)])
        if panel:  # thin panel, hanging or standing
            hs[int(rng.integers(0, 2))] = 0.02
        along = rng.uniform(0.6, (room[0] if wall < 2 else room[1]) - 0.6)
        off = rng.uniform(0.25, band - 0.3)
        if wall == 0:
            xy = (along, off)
        elif wall == 1:
            xy = (along, room[1] - off)
        elif wall == 2:
            xy = (off, along)
        else:
            xy = (room[0] - off, along)
        z = hs[2] if not panel or rng.uniform() < 0.5 else rng.uniform(hs[2] + 0.3, room[2] - hs[2] - 0.2)
        c[b] = (xy[0], xy[1], z)
        h[b] = np.minimum(hs, [band / 2.5, band / 2.5, room[2] / 2.2])
        yaw[b] = rng.uniform(-0.6, 0.6)
        on[b] = True
    n_tiles = 6 + MAX_BOXES
    atlas = np.zeros((GRID * TILE, GRID * TILE), np.uint8)
    photo_tiles = 0
    for k in range(min(n_tiles, GRID * GRID)):
        y, x = divmod(k, GRID)
        use_photo = bool(photos) and rng.uniform() < photo_fraction and (len(photos) > 1 or photo_tiles == 0)
        if use_photo:
            photo_tiles += 1
            tex = _photo_texture(rng, photos[int(rng.integers(0, len(photos)))])
        else:
            tex = _texture(rng)
        atlas[y * TILE:(y + 1) * TILE, x * TILE:(x + 1) * TILE] = tex
    shade = rng.uniform(0.55, 1.0, 6 + 6 * MAX_BOXES)
    tint = rng.uniform(0.75, 1.0, (1 + MAX_BOXES, 3))
    free = np.array([[band + 0.35, band + 0.35, 0.9], [room[0] - band - 0.35, room[1] - band - 0.35, 2.0]])
    return Scene(room, c, h, yaw, on, shade, tint, atlas, free)


# ----------------------------------------------------------------------------- trajectory

@dataclasses.dataclass
class Trajectory:
    """p(t) = p0 + sum a sin(w t + ph);  R(t) = R_base Exp(phi(t)), phi = sum b sin(u t + q)."""

    p0: np.ndarray
    a: np.ndarray
    w: np.ndarray
    ph: np.ndarray
    R_base: np.ndarray
    b: np.ndarray
    u: np.ndarray
    q: np.ndarray

    def position(self, t):
        return self.p0 + jnp.sum(self.a * jnp.sin(self.w * t + self.ph), 0)

    def rotvec(self, t):
        return jnp.sum(self.b * jnp.sin(self.u * t + self.q), 0)

    def rotation(self, t):
        return self.R_base @ geometry.so3_exp(self.rotvec(t))


def make_trajectory(rng: np.random.Generator, scene: Scene) -> Trajectory:
    lo, hi = scene.free
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 0.05)
    k = 3
    a = rng.uniform(0.2, 1.0, (k, 3)) * half / k * 1.3
    w = 2 * np.pi * rng.uniform(0.05, 0.35, (k, 3))
    ph = rng.uniform(0, 2 * np.pi, (k, 3))
    yaw0 = rng.uniform(-np.pi, np.pi)
    # camera looking horizontally along yaw0: columns = camera x, y, z in world (z up)
    fwd = np.array([np.cos(yaw0), np.sin(yaw0), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    right = np.cross(down, fwd)
    R_base = np.stack([right, down, fwd], 1)
    # rotation vector in the camera frame: x = pitch, y = yaw (camera y is down), z = roll
    b = rng.uniform(0.3, 1.0, (k, 3)) * np.array([0.25, 1.0, 0.08]) / k * 1.6
    u = 2 * np.pi * rng.uniform(0.05, 0.3, (k, 3))
    q = rng.uniform(0, 2 * np.pi, (k, 3))
    return Trajectory(centre, a, w, ph, R_base, b, u, q)


def camera_imu_extrinsic() -> np.ndarray:
    """T_cam_to_imu of the synthetic rig: IMU x forward, y left, z up; 3 cm offset."""
    R_ic = np.array([[0, 0, 1.0], [-1.0, 0, 0], [0, -1.0, 0]])  # rows: imu axes in camera coords
    T = np.eye(4)
    T[:3, :3] = R_ic
    T[:3, 3] = [0.02, -0.03, 0.01]
    return T


def imu_measurements(traj: Trajectory, t: np.ndarray, T_cam_to_imu: np.ndarray):
    """Exact body-frame gyro [n, 3] and specific force [n, 3] of the IMU along `traj` (float64)."""
    coeffs = tuple(jnp.asarray(getattr(traj, f.name)) for f in dataclasses.fields(Trajectory))
    g, f = _imu_measurements(coeffs, jnp.asarray(t), jnp.asarray(T_cam_to_imu))
    return np.asarray(g), np.asarray(f)


@jax.jit
def _imu_measurements(coeffs, t, T_cam_to_imu):
    # The trajectory's coefficients are traced arguments (not a closure), so every sequence of
    # the same length reuses one compilation.
    traj = Trajectory(*coeffs)
    R_ic = T_cam_to_imu[:3, :3]
    t_ci = -R_ic.T @ T_cam_to_imu[:3, 3]  # IMU origin in camera coordinates

    def p_imu(s):
        return traj.position(s) + traj.rotation(s) @ t_ci

    def one(s):
        phi = traj.rotvec(s)
        w_cam = geometry.so3_right_jacobian(phi) @ jax.jacfwd(traj.rotvec)(s)
        acc = jax.jacfwd(jax.jacfwd(p_imu))(s)
        R_wi = traj.rotation(s) @ R_ic.T
        return R_ic @ w_cam, R_wi.T @ (acc - jnp.asarray(GRAVITY))

    return jax.vmap(one)(t)


# ----------------------------------------------------------------------------- rendering

def _scene_arrays(scene: Scene):
    return tuple(jnp.asarray(x, jnp.float32) for x in
                 (scene.room, scene.box_c, scene.box_h, scene.box_yaw, scene.box_on, scene.shade))


@partial(jax.jit, static_argnames=("H", "W"))
def _render(room, box_c, box_h, box_yaw, box_on, shade, R_wc, p_wc, K, H: int, W: int):
    """Ray-cast one view. Returns z-depth [H, W], atlas x/y [H, W] (texels), shade [H, W], object id."""
    vv, uu = jnp.mgrid[0:H, 0:W].astype(jnp.float32)
    x = (uu - K[0, 2]) / K[0, 0]
    y = (vv - K[1, 2]) / K[1, 1]
    d_cam = jnp.stack([x, y, jnp.ones_like(x)], -1)  # camera z = 1: ray parameter = z-depth
    d = d_cam @ R_wc.T
    o = p_wc
    big = 1e6
    # room interior: exit through the nearest wall along each axis
    safe = jnp.where(jnp.abs(d) < 1e-9, 1e-9, d)
    bound = jnp.where(d > 0, room, 0.0)
    t_axis = (bound - o) / safe
    t_axis = jnp.where(t_axis > 0, t_axis, big)
    axis = jnp.argmin(t_axis, -1)
    t_hit = jnp.min(t_axis, -1)
    face = 2 * axis + (jnp.take_along_axis(d, axis[..., None], -1)[..., 0] > 0)
    P = o + t_hit[..., None] * d
    # texture coordinates: the two world coordinates other than the hit axis
    uvs = jnp.stack([jnp.where(axis == 0, P[..., 1], P[..., 0]), jnp.where(axis == 2, P[..., 1], P[..., 2])], -1)
    tile = face
    obj = jnp.zeros_like(face)
    for b in range(MAX_BOXES):
        cs, sn = jnp.cos(box_yaw[b]), jnp.sin(box_yaw[b])
        Rz = jnp.array([[cs, -sn, 0.0], [sn, cs, 0.0], [0.0, 0.0, 1.0]])  # box -> world
        ob = (o - box_c[b]) @ Rz
        db = d @ Rz
        sdb = jnp.where(jnp.abs(db) < 1e-9, 1e-9, db)
        t1 = (-box_h[b] - ob) / sdb
        t2 = (box_h[b] - ob) / sdb
        tn = jnp.minimum(t1, t2)
        tf = jnp.maximum(t1, t2)
        t_near = jnp.max(tn, -1)
        ax = jnp.argmax(tn, -1)
        t_far = jnp.min(tf, -1)
        hit = (box_on[b] > 0) & (t_near < t_far) & (t_near > 1e-3) & (t_near < t_hit)
        Pb = ob + t_near[..., None] * db
        side = jnp.take_along_axis(db, ax[..., None], -1)[..., 0] < 0
        fb = 2 * ax + side
        uvb = jnp.stack([jnp.where(ax == 0, Pb[..., 1], Pb[..., 0]), jnp.where(ax == 2, Pb[..., 1], Pb[..., 2])], -1)
        uvb = uvb + 1.1 * fb[..., None] + 3.0  # each face its own part of the box's tile
        t_hit = jnp.where(hit, t_near, t_hit)
        uvs = jnp.where(hit[..., None], uvb, uvs)
        tile = jnp.where(hit, 6 + b, tile)
        face = jnp.where(hit, 6 + 6 * b + fb, face)
        obj = jnp.where(hit, 1 + b, obj)
    tex = jnp.mod(uvs * TEXELS_PER_M, TILE - 1)
    ty, tx = jnp.divmod(tile, GRID)
    ax_ = tx * TILE + tex[..., 0]
    ay_ = ty * TILE + tex[..., 1]
    return t_hit, ax_, ay_, shade[face], obj


def render(scene: Scene, pose: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """(BGR image uint8 [H, W, 3], z-depth float32 [H, W]) of the camera-to-world `pose`."""
    H, W = size
    z, axx, ayy, sh, obj = _render(*_scene_arrays(scene), jnp.asarray(pose[:3, :3], jnp.float32),
                                   jnp.asarray(pose[:3, 3], jnp.float32), jnp.asarray(K, jnp.float32), H=H, W=W)
    gray = cv2.remap(scene.atlas, np.asarray(axx), np.asarray(ayy), cv2.INTER_LINEAR)
    lum = gray.astype(np.float32) * np.asarray(sh)
    img = lum[..., None] * scene.tint[np.asarray(obj)]
    return np.clip(img, 0, 255).astype(np.uint8), np.asarray(z)


# ----------------------------------------------------------------------------- camera effects

class _Exposure(NamedTuple):
    """Per-sequence draws of the smooth camera effects (sums of sinusoids in time)."""

    gamma: float
    amp: np.ndarray      # [3] log-gain sinusoid amplitudes
    freq: np.ndarray     # [3] Hz
    phase: np.ndarray    # [3]
    grad_freq: np.ndarray  # [2] Hz of the illumination-gradient direction
    grad_phase: np.ndarray


def draw_exposure(rng: np.random.Generator, ph: Photometric) -> _Exposure:
    amp = rng.normal(0, ph.exposure_std / np.sqrt(1.5), 3)
    return _Exposure(float(rng.uniform(*ph.gamma)), amp, rng.uniform(0.1, 0.8, 3), rng.uniform(0, 2 * np.pi, 3),
                     rng.uniform(0.05, 0.3, 2), rng.uniform(0, 2 * np.pi, 2))


def apply_camera(img: np.ndarray, t: float, omega_cam: np.ndarray, K: np.ndarray, ph: Photometric,
                 ex: _Exposure, rng: np.random.Generator) -> np.ndarray:
    """Camera effects on one ideal BGR frame (uint8 [H, W, 3]) at time t (s).

    omega_cam: [3] angular velocity in the camera frame (rad/s) for the motion blur: during
    the exposure the image centre moves by f * (omega_y, -omega_x) * exposure time.
    """
    H, W = img.shape[:2]
    x = img.astype(np.float32) / 255.0
    x = x ** ex.gamma
    gain = float(np.exp(np.sum(ex.amp * np.sin(2 * np.pi * ex.freq * t + ex.phase))))
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
    xn, yn = (uu - K[0, 2]) / (W / 2), (vv - K[1, 2]) / (H / 2)
    vignette = 1.0 - ph.vignetting * (xn ** 2 + yn ** 2) / 2
    a = np.cos(2 * np.pi * ex.grad_freq[0] * t + ex.grad_phase[0])
    b = np.sin(2 * np.pi * ex.grad_freq[1] * t + ex.grad_phase[1])
    light = 1.0 + ph.light_gradient / 2 * (a * xn + b * yn) / np.sqrt(2)
    x = x * (gain * vignette * light)[..., None]
    # motion blur: a line kernel along the image motion during the exposure
    flow = K[0, 0] * np.array([omega_cam[1], -omega_cam[0]]) * ph.exposure_ms / 1000.0
    length = float(np.linalg.norm(flow))
    if length > 1.0:
        n = int(np.ceil(length)) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        d = flow / length * (length / 2)
        cv2.line(k, (int(round(c - d[0])), int(round(c - d[1]))), (int(round(c + d[0])), int(round(c + d[1]))), 1.0, 1,
                 cv2.LINE_AA)
        x = cv2.filter2D(x, -1, k / k.sum())
    sigma = float(rng.uniform(0, ph.defocus_px))
    if sigma > 0.3:
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    v = np.clip(x, 0, 1) * 255.0
    v = v + rng.normal(0, 1, v.shape).astype(np.float32) * np.sqrt(ph.read_noise ** 2 + ph.shot_noise * v)
    return np.clip(np.round(v), 0, 255).astype(np.uint8)


def camera_angular_velocity(R: np.ndarray, hz: float) -> np.ndarray:
    """[n, 3] camera-frame angular velocity (rad/s) from camera-to-world rotations [n, 3, 3]
    sampled at `hz` (central differences; one-sided at the ends)."""
    dR = np.einsum("nji,njk->nik", R[:-1], R[1:])
    w = np.asarray(geometry.so3_log(jnp.asarray(dR)), np.float64) * hz
    if len(w) == 0:
        return np.zeros((len(R), 3))
    return np.concatenate([w[:1], 0.5 * (w[1:] + w[:-1]), w[-1:]])


# ----------------------------------------------------------------------------- writing

def _noisy_imu(rng, gyro, accel, cfg: SyntheticConfig):
    if cfg.imu_noise is None:
        return gyro, accel
    n = len(gyro)
    dt = 1.0 / cfg.imu_hz
    nz = cfg.imu_noise
    bg = rng.normal(0, cfg.initial_gyro_bias_std, 3) + np.cumsum(
        rng.normal(0, nz.gyroscope_random_walk * np.sqrt(dt), (n, 3)), 0)
    ba = rng.normal(0, cfg.initial_accel_bias_std, 3) + np.cumsum(
        rng.normal(0, nz.accelerometer_random_walk * np.sqrt(dt), (n, 3)), 0)
    g = gyro + bg + rng.normal(0, nz.gyroscope_noise_density / np.sqrt(dt), (n, 3))
    a = accel + ba + rng.normal(0, nz.accelerometer_noise_density / np.sqrt(dt), (n, 3))
    return g, a


def _pose_rows(t: np.ndarray, traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(jax.vmap(traj.position)(jnp.asarray(t)))
    R = np.asarray(jax.vmap(traj.rotation)(jnp.asarray(t)))
    return P, R


# (width, height) a drawn camera takes: webcams, VGA RGB-D sensors, EuRoC's 752x480,
# RealSense's 848x480, phone video at 960x540 and 1280x720
CAMERA_SIZES = ((320, 240), (424, 240), (640, 360), (640, 480), (752, 480), (848, 480), (960, 540), (1280, 720))


def draw_camera(rng: np.random.Generator) -> tuple[np.ndarray, int, int]:
    """A random pinhole camera: (K [3, 3] in pixels, width, height).

    Size from CAMERA_SIZES; horizontal field of view U(50, 95) deg; square pixels up to 2 %
    apart (fy / fx); principal point up to 3 % of the size from the centre."""
    W, H = CAMERA_SIZES[int(rng.integers(len(CAMERA_SIZES)))]
    hfov = np.deg2rad(rng.uniform(50.0, 95.0))
    fx = (W / 2) / np.tan(hfov / 2)
    fy = fx * rng.uniform(0.98, 1.02)
    cx = (W - 1) / 2 + rng.uniform(-0.03, 0.03) * W
    cy = (H - 1) / 2 + rng.uniform(-0.03, 0.03) * H
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), W, H


def write_sequence(root: Path, cfg: SyntheticConfig, index: int) -> dict:
    """Render sequence `index` of `cfg` into `root` (ETH3D layout). Returns timing stats."""
    rng = np.random.default_rng([cfg.seed, index])
    root.mkdir(parents=True, exist_ok=True)
    (root / "rgb").mkdir(exist_ok=True)
    (root / "depth").mkdir(exist_ok=True)
    t0 = 1000.0 + 100.0 * index  # a rig clock, seconds
    scene = make_scene(rng, photo_paths(cfg.texture_dir), cfg.photo_fraction if cfg.texture_dir else 1.0 / 16)
    if cfg.random_camera:  # its own stream, so the scene and motion are those of a fixed camera
        K, width, height = draw_camera(np.random.default_rng([cfg.seed, index, 1]))
    else:
        width, height = cfg.width, cfg.height
        K = np.array([[cfg.focal, 0, (width - 1) / 2], [0, cfg.focal, (height - 1) / 2], [0, 0, 1.0]])
    with jax.enable_x64(True):
        traj = make_trajectory(rng, scene)
        n_img = int(round(cfg.duration_s * cfg.camera_hz))
        t_img = np.arange(n_img) / cfg.camera_hz
        t_imu = np.arange(-0.1, cfg.duration_s + 0.1, 1.0 / cfg.imu_hz)
        T_ci = camera_imu_extrinsic()
        gyro, accel = imu_measurements(traj, t_imu, T_ci)
        P_gt, R_gt = _pose_rows(t_imu, traj)  # GT at the IMU rate
        Q_gt = np.asarray(geometry.rotmat_to_quat(jnp.asarray(R_gt), "xyzw"))
        P_img, R_img = _pose_rows(t_img, traj)
    gyro, accel = _noisy_imu(rng, gyro, accel, cfg)
    ph = cfg.photometric
    if ph is not None:
        exposure = draw_exposure(rng, ph)
        omega = camera_angular_velocity(R_img, cfg.camera_hz)
        ext = "jpg"
    else:
        ext = "png"

    start = time.perf_counter()
    rgb_lines, depth_lines, assoc_lines = [], [], []
    for k in range(n_img):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R_img[k], P_img[k]
        img, z = render(scene, pose, K, (height, width))
        ts = f"{t0 + t_img[k]:.6f}"
        d16 = np.where((z > 0) & (z * DEPTH_SCALE < 65535), np.round(z * DEPTH_SCALE), 0).astype(np.uint16)
        if ph is not None:
            img = apply_camera(img, float(t_img[k]), omega[k], K, ph, exposure, rng)
            quality = int(rng.integers(ph.jpeg_quality[0], ph.jpeg_quality[1] + 1))
            cv2.imwrite(str(root / "rgb" / f"{ts}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        else:
            cv2.imwrite(str(root / "rgb" / f"{ts}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        cv2.imwrite(str(root / "depth" / f"{ts}.png"), d16, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        rgb_lines.append(f"{ts} rgb/{ts}.{ext}")
        depth_lines.append(f"{ts} depth/{ts}.png")
        assoc_lines.append(f"{ts} rgb/{ts}.{ext} {ts} depth/{ts}.png")
    render_s = time.perf_counter() - start

    head = f"# jaxglue synthetic sequence {index} (seed {cfg.seed})\n"
    (root / "rgb.txt").write_text(head + "# timestamp filename\n" + "\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text(head + "# timestamp filename\n" + "\n".join(depth_lines) + "\n")
    (root / "associated.txt").write_text("\n".join(assoc_lines) + "\n")
    (root / "calibration.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    gt = [f"{t0 + t:.6f} " + " ".join(f"{v:.9f}" for v in np.r_[p, q]) for t, p, q in zip(t_imu, P_gt, Q_gt)]
    (root / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt) + "\n")
    imu_rows = [f"{t0 + t:.6f} " + " ".join(f"{v:.9f}" for v in np.r_[g, a]) for t, g, a in zip(t_imu, gyro, accel)]
    (root / "imu.txt").write_text("# timestamp gx gy gz ax ay az\n" + "\n".join(imu_rows) + "\n")
    (root / "camera_imu_extrinsics.txt").write_text(
        "# T_cam_to_imu (X_imu = R X_cam + t), row-major 3x4\n"
        + "\n".join(" ".join(f"{v:.9f}" for v in row) for row in T_ci[:3]) + "\n")
    (root / "gravity.txt").write_text("# gravity in the GT world frame, m/s^2\n" + " ".join(map(str, GRAVITY)) + "\n")
    meta = {"generator": "jaxglue.data.synthetic", "index": index, "config": cfg.to_dict(),
            "room_size_m": scene.room.tolist(), "boxes": int(scene.box_on.sum()),
            "camera": {"width": width, "height": height, "K": K.tolist()},
            "frames": n_img, "render_s": round(render_s, 2)}
    (root / META_FILE).write_text(json.dumps(meta, indent=2))
    return meta


def sequence_name(cfg: SyntheticConfig, index: int) -> str:
    """The folder name of sequence `index`: ``synthetic_SSS_III`` for the default world, else with
    a hash of what changes its images (``synthetic_SSS_HHHHHH_III``).

    Feature and pair caches are keyed by this name and check a fingerprint of the frames'
    timestamps, size and K (pairs.sequence_fingerprint), which catches another duration, rate
    or fixed camera. Textures, effects, IMU noise and drawn cameras it cannot see: a world with
    other ones gets other names, so that no cached features or priors of another are read."""
    def content(c: SyntheticConfig) -> dict:
        d = c.to_dict()
        for k in ("sequences", "seed", "duration_s", "camera_hz", "width", "height", "focal"):
            d.pop(k)  # the count and seed are in the name; the rest in the fingerprint
        return d

    c = content(cfg)
    if c == content(SyntheticConfig()):
        return f"synthetic_{cfg.seed:03d}_{index:03d}"
    key = hashlib.sha1(json.dumps(c, sort_keys=True).encode()).hexdigest()[:6]
    return f"synthetic_{cfg.seed:03d}_{key}_{index:03d}"


def _is_complete(root: Path, cfg: SyntheticConfig) -> bool:
    """Whether `root` holds sequence data jaxglue wrote for exactly `cfg`, every image and depth
    map it lists present and whole (a copy cut short, or a file truncated later, is not)."""
    meta_file = root / META_FILE
    try:
        old = json.loads(meta_file.read_text()) if meta_file.is_file() else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False  # ours but unreadable: regenerated
    if not (isinstance(old, dict) and old.get("config") == cfg.to_dict()):
        return False
    try:
        listed = [line.split() for line in (root / "associated.txt").read_text().splitlines()
                  if line.strip() and not line.startswith("#")]
    except (OSError, UnicodeDecodeError):
        return False
    files = [root / row[k] for row in listed if len(row) == 4 for k in (1, 3)]
    return (len(files) == 2 * len(listed) == 2 * old.get("frames", -1)
            and all(image_file_problem(f) is None for f in files))


def generate(out: Path, cfg: SyntheticConfig = SyntheticConfig(), progress=None) -> list[Path]:
    """Write all sequences of `cfg` below `out` (skipping complete ones). Returns their folders.

    Safe for several processes sharing `out`: each renders into its own hidden temporary
    folder (named with its pid; a dead writer's is removed) and a sequence appears only when
    complete; when another process finished the same sequence first, its copy is kept."""
    out = Path(out)
    paths = []
    for i in range(cfg.sequences):
        root = out / sequence_name(cfg, i)
        if _is_complete(root, cfg):
            paths.append(root)
            continue
        if root.exists() and not (root / META_FILE).is_file():
            raise DataError(f"{root}: exists but was not generated by jaxglue (no jaxglue_synthetic.json); "
                            f"refusing to replace it; choose another --cache-dir")
        out.mkdir(parents=True, exist_ok=True)
        recover(root)  # temporaries of dead writers
        tmp = make_tmp_dir(root)
        try:
            meta = write_sequence(tmp, cfg, i)
            if not _is_complete(root, cfg):  # else another process finished it meanwhile: keep that
                try:
                    atomic_replace(tmp, root)  # replaces an outdated or unreadable sequence of ours
                except OSError:
                    if not _is_complete(root, cfg):  # not a concurrent writer's complete copy
                        raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        paths.append(root)
        if progress is not None:
            progress(i, meta)
    return paths
