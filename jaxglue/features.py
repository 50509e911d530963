"""Keypoints and descriptors with OpenCV: SIFT (default) or ORB, top-N by response after NMS.

For training, each image gets exactly N keypoints: when the detector finds fewer, the rest
are uniformly random positions (score 0) whose descriptors are computed there, as the paper
pads SuperPoint keypoints. Any user-supplied (kpts, desc) works with the matcher too; only
``descriptor_dim`` must agree with the model (SIFT 128, ORB 256 bits as +-1/16 floats).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import NamedTuple

import cv2
import numpy as np

EXTRACTORS = ("sift", "orb")
DESCRIPTOR_DIM = {"sift": 128, "orb": 256}
ORB_BORDER = 32  # ORB cannot describe keypoints closer than this to the border


SIFT_CONTRAST_THRESHOLD = 0.04  # OpenCV's default contrastThreshold


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    extractor: str = "sift"
    max_keypoints: int = 512
    nms_radius: float = 4.0      # px; 0 disables
    fill_random: bool = False    # pad to exactly max_keypoints with random keypoints
    # SIFT's contrastThreshold. A lower one fills frames where the default finds fewer than N
    # (blur, low texture) with the next strongest; on textured frames its top N is nearly always
    # the default's (261 of 267 real frames: SIFT's pre-threshold lets a few other extrema in)
    contrast_threshold: float = SIFT_CONTRAST_THRESHOLD
    # when contrast_threshold leaves fewer than max_keypoints, detect again at this lower
    # threshold and keep its top N (0 = off). Frames with enough keypoints keep exactly the
    # features of contrast_threshold and its cost; the others cost a second detection
    fill_contrast_threshold: float = 0.0

    def __post_init__(self):
        if self.extractor not in EXTRACTORS:
            raise ValueError(f"FeatureConfig.extractor: expected one of {EXTRACTORS}, got {self.extractor!r}")
        if self.max_keypoints < 1:
            raise ValueError(f"FeatureConfig.max_keypoints: expected >= 1, got {self.max_keypoints}")
        c = self.contrast_threshold
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not (0 < c < 1):
            raise ValueError(f"FeatureConfig.contrast_threshold: expected a number in (0, 1) (SIFT's "
                             f"contrastThreshold, default {SIFT_CONTRAST_THRESHOLD}), got {c!r}")
        if self.extractor != "sift" and c != SIFT_CONTRAST_THRESHOLD:
            raise ValueError(f"FeatureConfig.contrast_threshold: a SIFT setting; extractor is {self.extractor!r}")
        f = self.fill_contrast_threshold
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not (f == 0 or 0 < f < c):
            raise ValueError(f"FeatureConfig.fill_contrast_threshold: expected 0 (off) or a number in (0, "
                             f"contrast_threshold = {c}), got {f!r}")
        if self.extractor != "sift" and f:
            raise ValueError(f"FeatureConfig.fill_contrast_threshold: a SIFT setting; extractor is {self.extractor!r}")

    @property
    def descriptor_dim(self) -> int:
        return DESCRIPTOR_DIM[self.extractor]

    def key(self) -> str:
        """Short hash of the settings, for cache folder names (a setting at its default that
        older versions did not have is left out, so their caches keep their names)."""
        d = dataclasses.asdict(self)
        for name, default in (("contrast_threshold", SIFT_CONTRAST_THRESHOLD), ("fill_contrast_threshold", 0.0)):
            if d[name] == default:
                del d[name]
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]


def config_for(model, max_keypoints: int | None = None) -> FeatureConfig:
    """The FeatureConfig that `model` (a shipped name such as "pretrained", or a model / run
    folder) was trained with: its extractor, NMS radius and, unless `max_keypoints` is given,
    its keypoint count. Random fill-in (a training device) is off; SIFT's contrast thresholds
    are OpenCV's (training has no setting for them).

    Use it so that the keypoints a model sees are the kind it learned: ``pretrained`` takes the
    detector's raw top-N (``nms_radius`` 0), ``sift-prior-l2`` 4-px NMS (this module's default).
    A model without a training record (converted weights) is an error: pass a FeatureConfig."""
    from jaxglue.checkpoint import training_data_config

    d = training_data_config(model)
    if not d:
        raise ValueError(f"model {model!r}: no training record (converted or older weights); build a "
                         f"FeatureConfig for the keypoints it expects")
    # a field missing from an older record had, in training, the default it was introduced with
    return FeatureConfig(
        extractor=d.get("extractor", FeatureConfig.extractor),
        max_keypoints=int(max_keypoints if max_keypoints is not None else d.get("keypoints", FeatureConfig.max_keypoints)),
        nms_radius=float(d.get("nms_radius", FeatureConfig.nms_radius)))


class Features(NamedTuple):
    """kpts [N, 2] float32 pixels, desc [N, C] float32 (unit norm), scores [N] in [0, 1],
    random [N] bool (True for fill-in keypoints)."""

    kpts: np.ndarray
    desc: np.ndarray
    scores: np.ndarray
    random: np.ndarray


def nms(pts: np.ndarray, response: np.ndarray, radius: float, limit: int | None = None) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression (strongest first) within `radius` px;
    with `limit`, the first `limit` of them (the suppression stops there: same result as
    slicing the full one, for less work)."""
    order = np.argsort(-response, kind="stable")
    if radius <= 0 or len(pts) == 0:
        return order[:limit]
    # plain Python floats and a dict of grid cells of side `radius`: per point a few float
    # operations instead of NumPy scalar indexing (~5x faster for ~2000 detections)
    xs, ys = pts[order, 0].astype(np.float64).tolist(), pts[order, 1].astype(np.float64).tolist()
    cxs = np.floor(pts[order, 0] / radius).astype(np.int64).tolist()
    cys = np.floor(pts[order, 1] / radius).astype(np.int64).tolist()
    grid: dict[tuple[int, int], list[tuple[float, float]]] = {}
    keep: list[int] = []
    r2 = radius * radius
    want = len(order) if limit is None else limit
    for rank in range(len(order)):
        if len(keep) >= want:
            break
        x, y, cx, cy = xs[rank], ys[rank], cxs[rank], cys[rank]
        free = True
        for cell in (grid.get((cx + i, cy + j)) for i in (-1, 0, 1) for j in (-1, 0, 1)):
            if cell:
                for qx, qy in cell:
                    if (qx - x) * (qx - x) + (qy - y) * (qy - y) < r2:
                        free = False
                        break
                if not free:
                    break
        if free:
            keep.append(rank)
            grid.setdefault((cx, cy), []).append((x, y))
    return order[np.array(keep, np.int64)]


def _detector(cfg: FeatureConfig):
    if cfg.extractor == "sift":
        return cv2.SIFT_create(contrastThreshold=float(cfg.contrast_threshold))
    return cv2.ORB_create(nfeatures=max(4 * cfg.max_keypoints, 2000), edgeThreshold=ORB_BORDER,
                          patchSize=31, fastThreshold=10)


def _describe(det, image, kps, extractor):
    kps, desc = det.compute(image, kps)
    return kps, _unit_descriptors(desc, extractor)


def _unit_descriptors(desc, extractor: str) -> np.ndarray:
    """OpenCV descriptors [N, ...] (or None) -> float32 [N, C] of unit norm."""
    if desc is None:
        return np.zeros((0, DESCRIPTOR_DIM[extractor]), np.float32)
    if extractor == "orb":
        bits = np.unpackbits(desc, axis=1).astype(np.float32)
        return (2 * bits - 1) / 16.0  # +-1 / sqrt(256): unit norm
    d = desc.astype(np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)


def _sift_top_n(image: np.ndarray, n: int, contrast_threshold: float = SIFT_CONTRAST_THRESHOLD):
    """cv2.SIFT_create(n, contrastThreshold=...).detectAndCompute(image), its keypoints (and descriptor rows) put back
    in the order SIFT lists all its detections (x, then y, then size descending, then angle:
    OpenCV's de-duplication sort), which ``retainBest`` shuffles. The stable top-N by response
    taken from that order is then the one taken from every detection, ties included."""
    kps, desc = cv2.SIFT_create(n, contrastThreshold=float(contrast_threshold)).detectAndCompute(image, None)
    if not kps:
        return kps, desc
    x, y = np.array([k.pt for k in kps], np.float32).T
    size = np.array([k.size for k in kps], np.float32)
    angle = np.array([k.angle for k in kps], np.float32)
    order = np.lexsort((angle, -size, y, x))
    return [kps[i] for i in order], desc[order]


def _detect_and_keep(image: np.ndarray, cfg: FeatureConfig, det):
    """Keypoints (cv2.KeyPoint list) and unit descriptors [N, C] of the top max_keypoints after
    NMS, in the order extract() returns them."""
    if cfg.extractor == "sift" and cfg.nms_radius <= 0:
        # the top-N by response is all that is kept: SIFT keeps it itself before describing
        # (about 2.5x fewer descriptors on a 640x480 frame, ~20 % of the extraction time);
        # the same keypoints and descriptors in the same order as describing every detection
        kps, desc_all = _sift_top_n(image, cfg.max_keypoints, cfg.contrast_threshold)
    elif cfg.extractor == "sift":
        # one scale-space pyramid: describing every detection costs less than compute()
        # building the pyramid again for the kept ones (the descriptors are identical)
        kps, desc_all = det.detectAndCompute(image, None)
    else:  # ORB describes fewer than it detects (border): describe the kept ones only
        kps, desc_all = det.detect(image, None), None
    pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    resp = np.array([k.response for k in kps], np.float32)
    keep = nms(pts, resp, cfg.nms_radius, cfg.max_keypoints)
    kps = [kps[i] for i in keep]
    if desc_all is not None:
        return kps, _unit_descriptors(desc_all[keep], cfg.extractor)
    return _describe(det, image, kps, cfg.extractor)


def extract(image: np.ndarray, cfg: FeatureConfig = FeatureConfig(),
            rng: np.random.Generator | None = None) -> Features:
    """Detect and describe keypoints of a uint8 image ([H, W] gray or [H, W, 3] BGR)."""
    if image is None or image.ndim not in (2, 3) or image.size == 0:
        raise ValueError(f"image: expected a non-empty [H, W] or [H, W, 3] array, got "
                         f"{None if image is None else image.shape}")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        raise ValueError(f"image: expected uint8, got {image.dtype}")
    H, W = image.shape
    det = _detector(cfg)
    kps, desc = _detect_and_keep(image, cfg, det)
    if cfg.fill_contrast_threshold and len(kps) < cfg.max_keypoints:
        # too few at the usual threshold (blur, low texture): the frame's top N at the lower one
        low = dataclasses.replace(cfg, contrast_threshold=cfg.fill_contrast_threshold, fill_contrast_threshold=0.0)
        kps, desc = _detect_and_keep(image, low, _detector(low))
    pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    resp = np.array([k.response for k in kps], np.float32)
    scores = resp / resp.max() if len(resp) and resp.max() > 0 else np.ones_like(resp)
    random = np.zeros(len(pts), bool)
    n_fill = cfg.max_keypoints - len(pts) if cfg.fill_random else 0
    if n_fill > 0:
        rng = rng or np.random.default_rng(0)
        m = ORB_BORDER + 1 if cfg.extractor == "orb" else 4
        size = float(np.median([k.size for k in kps])) if kps else 8.0
        fill_pts, fill_desc = np.zeros((0, 2), np.float32), np.zeros((0, cfg.descriptor_dim), np.float32)
        for _ in range(5):  # the descriptor may drop a few positions: draw again
            need = n_fill - len(fill_pts)
            if need <= 0:
                break
            xy = rng.uniform([m, m], [W - 1 - m, H - 1 - m], (need, 2)).astype(np.float32)
            rk = [cv2.KeyPoint(float(x), float(y), size) for x, y in xy]
            rk, rd = _describe(det, image, rk, cfg.extractor)
            fill_pts = np.concatenate([fill_pts, np.array([k.pt for k in rk], np.float32).reshape(-1, 2)])
            fill_desc = np.concatenate([fill_desc, rd])
        fill_pts, fill_desc = fill_pts[:n_fill], fill_desc[:n_fill]
        pts = np.concatenate([pts, fill_pts])
        desc = np.concatenate([desc, fill_desc])
        scores = np.concatenate([scores, np.zeros(len(fill_pts), np.float32)])
        random = np.concatenate([random, np.ones(len(fill_pts), bool)])
    return Features(pts.astype(np.float32), desc.astype(np.float32), scores.astype(np.float32), random)
