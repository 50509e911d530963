"""Homography pairs: HPatches sequences, and random homographies of any image folder.

HPatches (``data_specs/hpatches.md``): ``<seq>/1.ppm ... 6.ppm`` and ``H_1_k`` (3x3 text,
x_k ~ H_1_k x_1); ``i_*`` folders change illumination, ``v_*`` viewpoint. Pairs are (1, k).

The prior of a homography pair is the true H perturbed by noise (the paper's "noisy
homography prior"): the images of the four image corners under H are moved by Gaussian noise
of ``corner_noise_px`` and H is refitted to them.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from jaxglue.data.common import DataError, load_image, parse_floats, read_rows, require_dir


class HomographyPair(NamedTuple):
    """image0, image1: paths (or None for generated warps); H: [3, 3] x_1 ~ H x_0."""

    name: str
    image0: Path
    image1: Path | None
    H: np.ndarray


@dataclasses.dataclass(frozen=True)
class RandomHomographyConfig:
    max_angle_deg: float = 25.0
    scale: tuple[float, float] = (0.75, 1.3)
    max_perspective: float = 4e-4
    max_shift_frac: float = 0.1


def read_homography_file(path: Path) -> np.ndarray:
    rows = read_rows(path, 3)
    if len(rows) != 3:
        raise DataError(f"{path}: expected 3 rows of 3 numbers, got {len(rows)} rows")
    H = np.stack([parse_floats(path, 3, f[:3], line) for line, f in rows])
    if abs(np.linalg.det(H)) < 1e-12:
        raise DataError(f"{path}: homography is singular")
    return H


def read_hpatches(root: Path) -> list[HomographyPair]:
    """Pairs (1, k) of every HPatches sequence below `root` (or of `root` itself)."""
    root = require_dir(root, "HPatches")

    def is_seq(p: Path) -> bool:
        return (p / "1.ppm").is_file() and any(p.glob("H_1_*"))

    seqs = [root] if is_seq(root) else sorted(p for p in root.iterdir() if p.is_dir() and is_seq(p))
    if not seqs:
        raise DataError(f"{root}: no HPatches sequences (folders with 1.ppm and H_1_k)")
    pairs = []
    for s in seqs:
        for hf in sorted(s.glob("H_1_*"), key=lambda p: int(p.name.split("_")[-1])):
            k = int(hf.name.split("_")[-1])
            img = s / f"{k}.ppm"
            if not img.is_file():
                raise DataError(f"{s}: {hf.name} has no image {img.name}")
            pairs.append(HomographyPair(f"{s.name}/1-{k}", s / "1.ppm", img, read_homography_file(hf)))
    return pairs


def random_homography(rng: np.random.Generator, size: tuple[int, int],
                      cfg: RandomHomographyConfig = RandomHomographyConfig()) -> np.ndarray:
    """A random rotation/scale/shift/perspective about the image centre. size = (H, W)."""
    h, w = size
    c = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    a = np.deg2rad(rng.uniform(-cfg.max_angle_deg, cfg.max_angle_deg))
    s = np.exp(rng.uniform(*np.log(cfg.scale)))
    R = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1]])
    P = np.eye(3)
    P[2, :2] = rng.uniform(-cfg.max_perspective, cfg.max_perspective, 2)
    T = np.eye(3)
    T[:2, 2] = rng.uniform(-cfg.max_shift_frac, cfg.max_shift_frac, 2) * [w, h]
    return np.linalg.inv(c) @ T @ P @ R @ c


def perturb_homography(H: np.ndarray, size0: tuple[int, int], rng: np.random.Generator,
                       corner_noise_px: float) -> np.ndarray:
    """H refitted after moving the images of image 0's corners by N(0, corner_noise_px^2)."""
    h, w = size0
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    warped = cv2.perspectiveTransform(corners[None], H)[0]
    noisy = warped + rng.normal(0, corner_noise_px, warped.shape)
    Hn = cv2.getPerspectiveTransform(corners.astype(np.float32), noisy.astype(np.float32))
    return Hn / Hn[2, 2]


def warp_image(image: np.ndarray, H: np.ndarray) -> np.ndarray:
    """image warped by H into a canvas of the same size (x_1 ~ H x_0)."""
    h, w = image.shape[:2]
    return cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def random_pairs_from_folder(folder: Path, per_image: int = 1, seed: int = 0,
                             cfg: RandomHomographyConfig = RandomHomographyConfig()) -> list[HomographyPair]:
    """Generated pairs (image, its random warp) for every image in `folder` (jpg/png/ppm)."""
    folder = require_dir(folder, "image")
    imgs = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".ppm"))
    if not imgs:
        raise DataError(f"{folder}: no images (.png/.jpg/.ppm)")
    rng = np.random.default_rng(seed)
    out = []
    for p in imgs:
        img = load_image(p)
        for k in range(per_image):
            out.append(HomographyPair(f"{p.stem}/rand{k}", p, None, random_homography(rng, img.shape[:2], cfg)))
    return out


class HomographyDataset:
    """Training/evaluation examples of homography pairs, in the layout of ``PairDataset``.

    Features of both images are cached (``cache_dir/features/<dataset>/<settings>/``, one file per
    pair named by the pair, its images' paths and its H); the
    prior uses the true H perturbed by ``corner_noise_px`` (seeded per pair), the GT the true H;
    with a ``draw``, a ``prior_dropout`` share of the examples comes without a prior.
    """

    def __init__(self, pairs: list[HomographyPair], dataset: str, feat_cfg, cache_dir: Path,
                 corner_noise_px: float = 10.0, seed: int = 0, prior_dropout: float = 0.0):
        if not pairs:
            raise DataError(f"{dataset}: no homography pairs")
        self.pairs, self.dataset, self.feat_cfg = pairs, dataset, feat_cfg
        self.dir = Path(cache_dir) / "features" / dataset / feat_cfg.key()
        self.corner_noise_px, self.seed, self.prior_dropout = corner_noise_px, seed, float(prior_dropout)

    def __len__(self) -> int:
        return len(self.pairs)

    def images(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        p = self.pairs[k]
        img0 = load_image(p.image0)
        if p.image1 is None:
            return img0, warp_image(img0, p.H)
        img1 = load_image(p.image1)
        return img0, img1

    def _cache_name(self, k: int) -> str:
        """File name of pair k's features: its name plus a hash of its images' paths and its H.

        A name alone is not unique: two folders can hold ``00001.jpg``, and a generated warp's H
        depends on the image's place in its folder (one seeded generator draws them in order), so
        the same image in another folder gets another warp.
        """
        p = self.pairs[k]
        h = hashlib.sha1()
        for image in (p.image0, p.image1):
            h.update(str(Path(image).resolve() if image is not None else None).encode() + b"\0")
        h.update(np.asarray(p.H, np.float64).tobytes())
        return f"{p.name.replace('/', '__')}-{h.hexdigest()[:10]}.npz"

    def features(self, k: int):
        from jaxglue.data.pairs import _atomic_save_npz
        from jaxglue.features import Features, extract

        path = self.dir / self._cache_name(k)
        if path.is_file():
            with np.load(path) as f:
                return (Features(f["k0"], f["d0"], f["s0"], f["r0"]), Features(f["k1"], f["d1"], f["s1"], f["r1"]),
                        tuple(f["size0"]), tuple(f["size1"]))
        img0, img1 = self.images(k)
        rng = np.random.default_rng([self.seed, k])
        f0, f1 = extract(img0, self.feat_cfg, rng), extract(img1, self.feat_cfg, rng)
        _atomic_save_npz(path, k0=f0.kpts, d0=f0.desc, s0=f0.scores, r0=f0.random,
                         k1=f1.kpts, d1=f1.desc, s1=f1.scores, r1=f1.random,
                         size0=np.array(img0.shape[:2]), size1=np.array(img1.shape[:2]))
        return f0, f1, tuple(img0.shape[:2]), tuple(img1.shape[:2])

    def noisy_H(self, k: int, size0, draw: int | None = None) -> np.ndarray:
        """The prior's H of pair k: a fixed draw, or another one per `draw` (training epochs)."""
        rng = np.random.default_rng([self.seed, k, 1] if draw is None else [self.seed, k, 2, int(draw)])
        return perturb_homography(self.pairs[k].H, size0, rng, self.corner_noise_px)

    def example(self, k: int, n: int, draw: int | None = None):
        from jaxglue.data.pairs import compact_gt, drops_prior, pad_example
        from jaxglue.groundtruth import gt_from_homography
        from jaxglue.prior import prior_from_homography

        f0, f1, s0, s1 = self.features(k)
        H = self.pairs[k].H
        pr = prior_from_homography(f0.kpts, f1.kpts, self.noisy_H(k, s0, draw), s0, s1)
        gt = gt_from_homography(f0.kpts, f1.kpts, H, s0, s1)
        if drops_prior(self.prior_dropout, self.seed, k, draw):
            pr = pr.without_predictions().numpy()
        return pad_example(f0, f1, pr, compact_gt(gt), s0, s1, n)

    def eval_pair(self, k: int):
        """Pair k unpadded, for evaluation (DataError if an image cannot be read)."""
        from jaxglue.data.pairs import EvalPair
        from jaxglue.groundtruth import gt_from_homography

        f0, f1, s0, s1 = self.features(k)
        p = self.pairs[k]
        gt = gt_from_homography(f0.kpts, f1.kpts, p.H, s0, s1)

        def images():
            a, b = self.images(k)
            return cv2.cvtColor(a, cv2.COLOR_GRAY2BGR), cv2.cvtColor(b, cv2.COLOR_GRAY2BGR)

        return EvalPair(p.name, "homography", f0, f1, tuple(int(x) for x in s0), tuple(int(x) for x in s1),
                        np.asarray(gt.matches0), f"H with {self.corner_noise_px:g} px corner noise", images,
                        H_gt=np.asarray(p.H, np.float64), H_prior=self.noisy_H(k, s0),
                        gt_matches1=np.asarray(gt.matches1))
