"""Keypoint-count buckets and padding, shared by ``jaxglue.match``, the prior builders and the
data loaders: compiled code is reused for every keypoint count within a bucket."""

from __future__ import annotations

import numpy as np

BUCKETS: tuple[int, ...] = (32, 64, 128, 256, 512, 768, 1024, 1536, 2048, 3072, 4096)


def bucket_size(n: int) -> int:
    """Smallest bucket >= n (multiples of 1024 beyond the largest bucket)."""
    for b in BUCKETS:
        if n <= b:
            return b
    return int(np.ceil(n / 1024) * 1024)


def padded_sizes(n_A: int, n_B: int, pad_to: int | None = None) -> tuple[int, int]:
    """(rows A, rows B) to pad two keypoint sets of N_A / N_B rows to: their buckets, or both
    `pad_to` when given (one compiled shape for every count up to it, so a SLAM front end's
    latency and compilations do not depend on how many keypoints a frame has)."""
    if pad_to is None:
        return bucket_size(n_A), bucket_size(n_B)
    if isinstance(pad_to, bool) or not isinstance(pad_to, (int, np.integer)) or pad_to < max(n_A, n_B, 1):
        raise ValueError(f"pad_to: expected an int >= the larger keypoint count ({max(n_A, n_B)}), "
                         f"got {pad_to!r}")
    return int(pad_to), int(pad_to)


def pad_rows(x, n: int, value=0) -> np.ndarray:
    """[K, ...] -> [n, ...] (n >= K), new rows filled with `value` (a scalar or an array of the
    row shape, e.g. an identity matrix)."""
    x = np.asarray(x)
    if n < x.shape[0]:
        raise ValueError(f"cannot pad {x.shape[0]} rows to {n}")
    fill = np.broadcast_to(np.asarray(value, x.dtype), (n - x.shape[0], *x.shape[1:]))
    return np.concatenate([x, fill], 0)


def pad_square(x, n: int, m: int) -> np.ndarray:
    """[K, L] -> [n, m] zero-padded (n >= K, m >= L)."""
    x = np.asarray(x)
    return np.pad(x, [(0, n - x.shape[0]), (0, m - x.shape[1])])
