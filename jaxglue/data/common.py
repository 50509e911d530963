"""The common interface of every dataset reader, and the parsing helpers they share.

A reader turns a dataset folder into :class:`Sequence` objects: frames (image path, depth
path and scale, K, camera-to-world GT pose, timestamp), optional IMU samples with their
camera–IMU extrinsic, and the gravity vector in the GT world frame. Images and depth are
loaded lazily (:func:`load_image`, :meth:`Sequence.depth`), in metres, 0 = invalid.

Every parse error names the file and the line.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from jaxglue import geometry


class DataError(ValueError):
    """A malformed or missing dataset file (the message names the file and line)."""


class Frame(NamedTuple):
    """One RGB(-D) frame.

    timestamp: seconds (dataset clock).  image: path of the colour image.
    depth: path of the depth map or None.  pose: [4, 4] camera-to-world GT (X_w = R X_c + t),
    OpenCV camera frame, or None where no GT is available.
    """

    timestamp: float
    image: Path
    depth: Path | None
    pose: np.ndarray | None


class ImuData(NamedTuple):
    """IMU samples of a sequence: t [M] s, gyro [M, 3] rad/s, accel [M, 3] m/s^2 (body frame)."""

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray


@dataclasses.dataclass
class Sequence:
    """A sequence of frames with everything the prior and the ground truth need.

    K: [3, 3] intrinsics of the (undistorted) images.  dist: OpenCV distortion coefficients
    of the stored images (None = already undistorted; readers of distorted data undistort
    on load).  depth_scale: stored value per metre (5000 for TUM/ETH3D).  depth_kind: "z" or
    "ray" (Euclidean distance to the camera centre, converted to z on load).
    imu: :class:`ImuData` or None.  T_cam_to_imu: [4, 4], X_imu = R X_cam + t.
    gravity_world: [3] m/s^2 in the GT world frame, or None if unknown.
    gt_t, gt_poses: the raw GT trajectory ([n] s, [n, 4, 4] camera-to-world) at its own rate,
      for velocities and interpolation at IMU times; None without GT.
    notes: how missing pieces were filled in (shown to users, written to caches).
    """

    name: str
    root: Path
    frames: list[Frame]
    K: np.ndarray
    image_size: tuple[int, int]
    depth_scale: float = 5000.0
    depth_kind: str = "z"
    dist: np.ndarray | None = None
    imu: ImuData | None = None
    T_cam_to_imu: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    gravity_world: np.ndarray | None = None
    notes: list[str] = dataclasses.field(default_factory=list)
    gt_t: np.ndarray | None = None
    gt_poses: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def image(self, i: int, gray: bool = True) -> np.ndarray:
        """Image of frame i (undistorted), uint8 [H, W] (gray) or [H, W, 3] (BGR)."""
        img = load_image(self.frames[i].image, gray)
        self._check_size(self.frames[i].image, img, "image")
        return self._undistort(img, cv2.INTER_LINEAR)

    def _check_size(self, path: Path, a: np.ndarray, what: str) -> None:
        if tuple(a.shape[:2]) != tuple(self.image_size):
            raise DataError(f"{path}: {what} is {a.shape[1]}x{a.shape[0]} (W x H) but the sequence's images are "
                            f"{self.image_size[1]}x{self.image_size[0]}; every image and depth map of a sequence "
                            f"must have one resolution")

    def depth(self, i: int) -> np.ndarray:
        """z-depth of frame i in metres, float32 [H, W], 0 = invalid."""
        f = self.frames[i]
        if f.depth is None:
            raise DataError(f"{self.root}: frame {i} ({f.image.name}) has no depth map")
        d = load_depth(f.depth, self.depth_scale)
        self._check_size(f.depth, d, "depth map")
        if self.depth_kind == "ray":
            d = ray_to_z(d, self.K)
        return self._undistort(d, cv2.INTER_NEAREST)  # never blend depth across edges

    def _undistort(self, img: np.ndarray, interp: int) -> np.ndarray:
        if self.dist is None or not np.any(self.dist):
            return img
        H, W = img.shape[:2]
        maps = _undistort_maps(self.K.tobytes(), self.dist.tobytes(), W, H)
        return cv2.remap(img, maps[0], maps[1], interp)


def parse_size(text: str, name: str = "--resize") -> tuple[int, int]:
    """'WIDTHxHEIGHT' (e.g. '1280x720') -> (width, height), both >= 16."""
    w, sep, h = str(text).lower().partition("x")
    try:
        size = (int(w), int(h))
    except ValueError:
        size = None
    if not sep or size is None or min(size) < 16:
        raise ValueError(f"{name}: expected WIDTHxHEIGHT in pixels (e.g. 1280x720, each >= 16), got {text!r}")
    return size


def parse_scales(text: str, name: str = "--train-scales") -> tuple[float, ...]:
    """'0.5,2' -> (0.5, 2.0): comma-separated image scale factors, each in [0.25, 4] and not 1."""
    try:
        scales = tuple(float(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        scales = ()
    if not scales or any(not (0.25 <= f <= 4.0) or f == 1.0 for f in scales) or len(set(scales)) != len(scales):
        raise ValueError(f"{name}: expected distinct scale factors in [0.25, 4] other than 1, comma-separated "
                         f"(e.g. 0.5,2), got {text!r}")
    return scales


def scaled(seq: Sequence, factor: float) -> ResizedSequence:
    """`seq` as a camera with the same optics and `factor` times as many pixels along each side
    (:func:`resized` to round(factor W) x round(factor H), so the crop is at most a pixel)."""
    H, W = seq.image_size
    w, h = int(round(W * factor)), int(round(H * factor))
    if min(w, h) < 16:   # rather than clamping, which would change the factor silently
        raise ValueError(f"scale factor {factor:g}: sequence {seq.name} ({W}x{H}) would become {w}x{h}, "
                         f"under 16 pixels a side")
    return resized(seq, w, h)


@dataclasses.dataclass
class ResizedSequence(Sequence):
    """A sequence as a camera of another resolution sees it (see :func:`resized`)."""

    source: Sequence | None = None
    scale: tuple[float, float] = (1.0, 1.0)     # (sx, sy) of the scaled image before the crop
    offset: tuple[int, int] = (0, 0)           # (x0, y0): top-left of the crop in the scaled image

    def image(self, i: int, gray: bool = True) -> np.ndarray:
        img = self.source.image(i, gray)
        H, W = self.source.image_size
        sw, sh = int(round(W * self.scale[0])), int(round(H * self.scale[1]))
        # area averaging when shrinking, so the detector sees an anti-aliased image as a real sensor gives
        img = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA if sw < W else cv2.INTER_LINEAR)
        (x0, y0), (h, w) = self.offset, self.image_size
        return np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w])

    def depth(self, i: int) -> np.ndarray:
        d = self.source.depth(i)
        (x0, y0), (h, w) = self.offset, self.image_size
        sx, sy = self.scale
        # nearest source pixel of each output pixel centre (never blend depth across edges)
        mx = ((np.arange(w, dtype=np.float32) + x0 + 0.5) / sx - 0.5)[None].repeat(h, 0)
        my = ((np.arange(h, dtype=np.float32) + y0 + 0.5) / sy - 0.5)[:, None].repeat(w, 1)
        return cv2.remap(d, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def resized(seq: Sequence, width: int, height: int) -> ResizedSequence:
    """`seq` seen by a camera of `width` x `height` pixels with the same optics: each
    (undistorted) image is scaled by s = max(width / W, height / H), which keeps pixels
    square, and centre-cropped to the new size; depth maps likewise (nearest pixel); K
    follows (fx' = sx fx, cx' = sx (cx + 1/2) - 1/2 - x0, pixel centres at integers). The
    name gains ``@WIDTHxHEIGHT``, so caches keep the resolutions apart. Poses, timestamps and
    IMU are unchanged."""
    if isinstance(seq, ResizedSequence):
        raise ValueError(f"sequence {seq.name}: already resized")
    for n, v in (("width", width), ("height", height)):
        if not isinstance(v, (int, np.integer)) or v < 16:
            raise ValueError(f"{n}: expected an int >= 16 pixels, got {v!r}")
    H, W = seq.image_size
    s = max(width / W, height / H)
    sw, sh = int(round(W * s)), int(round(H * s))
    sx, sy = sw / W, sh / H
    x0, y0 = (sw - width) // 2, (sh - height) // 2
    K = np.asarray(seq.K, np.float64).copy()
    K[0, 0], K[0, 1], K[0, 2] = sx * K[0, 0], sx * K[0, 1], sx * (K[0, 2] + 0.5) - 0.5 - x0
    K[1, 1], K[1, 2] = sy * K[1, 1], sy * (K[1, 2] + 0.5) - 0.5 - y0
    base = {f.name: getattr(seq, f.name) for f in dataclasses.fields(Sequence)}
    base.update(name=f"{seq.name}@{width}x{height}", K=K, image_size=(int(height), int(width)), dist=None,
                notes=list(seq.notes) + [f"resized from {W}x{H} to {width}x{height} (scale {s:.4g}, centre crop)"])
    return ResizedSequence(**base, source=seq, scale=(sx, sy), offset=(x0, y0))


_MAPS: dict = {}


def _undistort_maps(K_bytes: bytes, dist_bytes: bytes, W: int, H: int):
    key = (K_bytes, dist_bytes, W, H)
    if key not in _MAPS:
        K = np.frombuffer(K_bytes).reshape(3, 3)
        dist = np.frombuffer(dist_bytes)
        _MAPS[key] = cv2.initUndistortRectifyMap(K, dist, None, K, (W, H), cv2.CV_32FC1)
    return _MAPS[key]


# ----------------------------------------------------------------------------- files

def read_rows(path: Path, min_cols: int, sep: str | None = None) -> list[tuple[int, list[str]]]:
    """Non-comment rows of a text list: [(line number, fields)], '#' lines and blanks skipped."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    rows = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            fields = [x for x in (s.split(sep) if sep else s.split())]
            fields = [x.strip() for x in fields if x.strip()]
            if len(fields) < min_cols:
                raise DataError(f"{path}:{n}: expected at least {min_cols} fields, got {len(fields)}: {s[:80]!r}")
            rows.append((n, fields))
    return rows


def parse_floats(path: Path, n: int, fields: list[str], line: int) -> np.ndarray:
    """Finite numbers of one row; "nan", "inf" and non-numbers are a DataError at path:line."""
    try:
        vals = np.array([float(x) for x in fields], np.float64)
    except ValueError as e:
        raise DataError(f"{path}:{line}: expected numbers, got {' '.join(fields)[:80]!r}") from e
    if not np.all(np.isfinite(vals)):
        k = int(np.argmin(np.isfinite(vals)))
        raise DataError(f"{path}:{line}: field {k + 1} is {fields[k]!r}; expected a finite number")
    return vals


def read_timestamped_files(path: Path) -> list[tuple[float, str]]:
    """TUM/ETH3D ``rgb.txt``/``depth.txt``: (timestamp, relative file name), file names as given."""
    out = []
    for line, f in read_rows(path, 2):
        t = parse_floats(path, 1, f[:1], line)[0]
        out.append((float(t), f[1]))
    return out


def read_numeric_table(path: Path, cols: int, sep: str | None = None) -> np.ndarray:
    """A '#'-commented numeric table with at least `cols` columns -> float64 [rows, cols]."""
    rows = read_rows(path, cols, sep)
    if not rows:
        raise DataError(f"{path}: no data rows")
    return np.stack([parse_floats(path, cols, f[:cols], line) for line, f in rows])


def check_increasing(path: Path, t: np.ndarray, what: str = "timestamps") -> None:
    d = np.diff(t)
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0))
        raise DataError(f"{path}: {what} not strictly increasing at data row {k + 2} "
                        f"({t[k + 1]!r} after {t[k]!r})")


JPEG_START, JPEG_END = b"\xff\xd8", b"\xff\xd9"
PNG_SIGNATURE, PNG_END = b"\x89PNG\r\n\x1a\n", b"\x00\x00\x00\x00IEND\xaeB`\x82"


def _ppm_size(head: bytes) -> int | None:
    """Bytes a binary PGM/PPM (P5/P6) with this header must have, or None if not parseable."""
    fields, k = [], 2
    while len(fields) < 3 and k < len(head):
        while k < len(head) and (head[k:k + 1].isspace() or head[k:k + 1] == b"#"):
            if head[k:k + 1] == b"#":
                k = head.find(b"\n", k) + 1 or len(head)
            else:
                k += 1
        j = k
        while j < len(head) and head[j:j + 1].isdigit():
            j += 1
        if j == k:
            return None
        fields.append(int(head[k:j]))
        k = j
    if len(fields) < 3:
        return None
    w, h, maxval = fields
    channels = 3 if head[:2] == b"P6" else 1
    return k + 1 + w * h * channels * (2 if maxval > 255 else 1)


def image_file_problem(path: Path) -> str | None:
    """Why the image file at `path` is incomplete, or None. JPEG must end with its end-of-image
    marker, PNG with its IEND chunk, binary PGM/PPM must hold the pixels its header declares:
    OpenCV decodes a file cut short (a killed copy or render) into a full-size image whose
    missing part is grey, with only a libjpeg warning on stderr."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(512)
            f.seek(max(0, size - 64))
            tail = f.read()
    except OSError as e:
        return f"unreadable ({e.strerror or e})"
    if head.startswith(JPEG_START):
        if not tail.rstrip(b"\x00").endswith(JPEG_END):   # some writers pad after the marker
            return f"truncated or corrupt JPEG ({size} bytes, no end-of-image marker)"
    elif head.startswith(PNG_SIGNATURE):
        if not tail.endswith(PNG_END):
            return f"truncated or corrupt PNG ({size} bytes, no IEND chunk at the end)"
    elif head[:2] in (b"P5", b"P6"):
        want = _ppm_size(head)
        if want is not None and size < want:
            return f"truncated PGM/PPM ({size} of the {want} bytes its header declares)"
    return None


def read_image_file(path: Path, flags: int, what: str = "image") -> np.ndarray:
    """cv2.imread with the checks it lacks: a missing, unreadable or truncated file is a
    DataError naming it."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} missing")
    problem = image_file_problem(path)
    if problem:
        raise DataError(f"{path}: {what} is a {problem}; copy or render it again" if problem.startswith("trunc")
                        else f"{path}: {what} {problem}")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DataError(f"{path}: {what} unreadable (not an image OpenCV can decode)")
    return img


def load_image(path: Path, gray: bool = True) -> np.ndarray:
    return read_image_file(path, cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)


def load_depth(path: Path, scale: float) -> np.ndarray:
    """16-bit depth PNG -> metres float32 (0 stays 0 = invalid)."""
    d = read_image_file(path, cv2.IMREAD_UNCHANGED, "depth map")
    if d.ndim == 3:  # some writers store 3 identical channels
        d = d[..., 0]
    if d.dtype != np.uint16:
        raise DataError(f"{path}: depth must be a 16-bit PNG, got dtype {d.dtype}")
    return d.astype(np.float32) / np.float32(scale)


def ray_to_z(ray: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Euclidean ray length (m) -> z-depth (m): z = r / sqrt(1 + x^2 + y^2), normalised coords."""
    H, W = ray.shape
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    x = (uu - K[0, 2]) / K[0, 0]
    y = (vv - K[1, 2]) / K[1, 1]
    return (ray / np.sqrt(1 + x * x + y * y)).astype(np.float32)


def associate(a: list[tuple[float, str]], b: list[tuple[float, str]], offset: float = 0.0,
              max_difference: float = 0.02) -> list[tuple[int, int]]:
    """TUM ``associate.py``: greedy closest-first pairs with |t_a - (t_b + offset)| < max_difference.

    Returns index pairs (i into a, j into b), sorted by t_a.
    """
    ta = np.array([x[0] for x in a])
    tb = np.array([x[0] for x in b]) + offset
    cand = []
    for i, t in enumerate(ta):
        js = np.nonzero(np.abs(tb - t) < max_difference)[0]
        cand.extend((abs(tb[j] - t), i, int(j)) for j in js)
    cand.sort()
    used_a, used_b, out = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            out.append((i, j))
    return sorted(out)


def pose_from_tq(t: np.ndarray, q: np.ndarray, order: str) -> np.ndarray:
    """[4, 4] from a translation and a quaternion (normalised; order "xyzw" or "wxyz")."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q)
    if not 0.9 < n < 1.1:
        raise DataError(f"quaternion {q.tolist()} has norm {n:.3f}; wrong column order?")
    R = np.asarray(geometry.quat_to_rotmat(q / n, order), np.float64)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def interpolate_poses(t_gt: np.ndarray, poses: np.ndarray, t_query: np.ndarray,
                      max_gap: float) -> list[np.ndarray | None]:
    """Poses at query times: slerp rotation, lerp translation between the bracketing GT samples.

    Queries outside the GT span, or whose bracketing samples are more than `max_gap` seconds
    apart, get None (ETH3D's evaluator and supereight2 drop such frames too).
    """
    out: list[np.ndarray | None] = []
    for t in t_query:
        k = int(np.searchsorted(t_gt, t))
        if k < len(t_gt) and abs(t_gt[k] - t) < 1e-9:
            out.append(poses[k].copy())
            continue
        if k == 0 or k == len(t_gt) or t_gt[k] - t_gt[k - 1] > max_gap:
            out.append(None)
            continue
        s = (t - t_gt[k - 1]) / (t_gt[k] - t_gt[k - 1])
        R0, R1 = poses[k - 1][:3, :3], poses[k][:3, :3]
        # OpenCV's Rodrigues = SO(3) log / exp in float64 (eager JAX took ~30 ms per frame)
        dphi = cv2.Rodrigues(np.ascontiguousarray(R0.T @ R1))[0]
        T = np.eye(4)
        T[:3, :3] = R0 @ cv2.Rodrigues(s * dphi)[0]
        T[:3, 3] = (1 - s) * poses[k - 1][:3, 3] + s * poses[k][:3, 3]
        out.append(T)
    return out


def read_trajectory(path: Path, order: str = "xyzw", sep: str | None = None,
                    time_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``timestamp tx ty tz q...`` rows -> (t [n] s, camera-to-world poses [n, 4, 4]).

    order "xyzw" (TUM/ETH3D) or "wxyz" (EuRoC, InteriorNet visim)."""
    rows = read_rows(path, 8, sep)
    if not rows:
        raise DataError(f"{path}: no poses")
    vals = np.stack([parse_floats(path, 8, f[:8], line) for line, f in rows])
    norms = np.linalg.norm(vals[:, 4:8], axis=1)
    bad = np.nonzero(~((norms > 0.9) & (norms < 1.1)))[0]
    if len(bad):
        k = int(bad[0])
        raise DataError(f"{path}:{rows[k][0]}: quaternion {vals[k, 4:8].tolist()} has norm {norms[k]:.3f}; "
                        f"wrong column order?")
    # one batched conversion (per-row eager calls took ~10 ms each for 1000s of GT rows)
    R = np.asarray(geometry.quat_to_rotmat(vals[:, 4:8] / norms[:, None], order), np.float64)
    poses = np.tile(np.eye(4), (len(vals), 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = R, vals[:, 1:4]
    t = vals[:, 0] * time_scale
    check_increasing(path, t)
    return t, poses


def read_calibration(path: Path) -> np.ndarray:
    """ETH3D ``calibration.txt``: one line ``fx fy cx cy`` -> K (pixel-centre origin, as OpenCV)."""
    rows = read_rows(path, 4)
    if len(rows) != 1:
        raise DataError(f"{path}: expected one line 'fx fy cx cy', found {len(rows)} data lines")
    fx, fy, cx, cy = parse_floats(path, 4, rows[0][1][:4], rows[0][0])
    if fx <= 0 or fy <= 0:
        raise DataError(f"{path}:{rows[0][0]}: focal lengths must be positive")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def read_extrinsics(path: Path) -> np.ndarray:
    """jaxglue's optional ``camera_imu_extrinsics.txt``: 12 or 16 numbers of T_cam_to_imu (row-major)."""
    vals = np.concatenate([parse_floats(path, 1, f, line) for line, f in read_rows(path, 1)])
    if vals.size not in (12, 16):
        raise DataError(f"{path}: expected 12 or 16 numbers (row-major T_cam_to_imu), got {vals.size}")
    T = np.eye(4)
    T[:3] = vals[:12].reshape(3, 4)
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0:
        raise DataError(f"{path}: the rotation part is not a proper rotation")
    return T


def estimate_gravity(seq: Sequence) -> np.ndarray:
    """Gravity in the GT world frame from the accelerometer and GT orientation (§1.5.3 start).

    g_W ~ -mean_t(R_W_imu(t) f_meas(t)); rescaled to 9.81 m/s^2. Needs IMU and GT poses.
    """
    if seq.imu is None:
        raise DataError(f"{seq.root}: no IMU data to estimate gravity from")
    ts = np.array([f.timestamp for f in seq.frames if f.pose is not None])
    poses = np.stack([f.pose for f in seq.frames if f.pose is not None])
    R_ci = seq.T_cam_to_imu[:3, :3]
    acc = np.stack([np.interp(ts, seq.imu.t, seq.imu.accel[:, c]) for c in range(3)], 1)
    f_world = np.einsum("nij,jk,nk->ni", poses[:, :3, :3], R_ci.T, acc)
    g = -f_world.mean(0)
    return g / np.linalg.norm(g) * 9.81


def require_dir(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise DataError(f"{path}: {what} folder not found")
    return path

