"""Input validation at the library's boundaries.

Every public function of the functional core calls these helpers on its inputs. Shape checks
always run (shapes are static, also under `jit`). Value checks (NaN/inf, unit quaternions,
increasing timestamps, ...) need concrete values, so they run only when the argument is not
a JAX tracer: an eager call with NumPy or JAX arrays gets a `ValueError` naming the argument,
while a call traced inside the user's own `jit` skips them and relies on each function's
documented in-graph behaviour (masking, never NaN).
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np

Dim = int | str | None  # an exact size, a named size that must agree across arguments, or any


def is_concrete(x: Any) -> bool:
    """True when `x` holds values that can be inspected on the host (not a tracer)."""
    return not isinstance(x, jax.core.Tracer)


def _fmt_shape(shape: Sequence[Dim]) -> str:
    return "[" + ", ".join("..." if d is Ellipsis else ("*" if d is None else str(d)) for d in shape) + "]"


def check_shape(name: str, x: Any, expected: Sequence[Any], dims: dict[str, int] | None = None) -> dict[str, int]:
    """Check `x.shape` against `expected`.

    Args:
      name: argument name used in the error message.
      x: array-like with a `.shape` (NumPy, JAX array or tracer).
      expected: sequence of dims; an int must match exactly, a str binds a named size that must
        agree with earlier uses in `dims`, None matches anything. A leading `...` allows any
        number of leading batch dims.
      dims: named sizes bound so far (updated in place and returned).

    Raises:
      ValueError naming the argument, the expected and the actual shape.
    """
    dims = {} if dims is None else dims
    shape = tuple(np.shape(x))
    exp = list(expected)
    batch = bool(exp) and exp[0] is Ellipsis
    if batch:
        exp = exp[1:]
        ok_rank = len(shape) >= len(exp)
        tail = shape[len(shape) - len(exp):] if ok_rank else shape
    else:
        ok_rank = len(shape) == len(exp)
        tail = shape
    if not ok_rank:
        raise ValueError(f"{name}: expected shape {_fmt_shape(expected)}, got {list(shape)}")
    for want, got in zip(exp, tail):
        if want is None:
            continue
        if isinstance(want, str):
            if want in dims and dims[want] != got:
                raise ValueError(
                    f"{name}: expected shape {_fmt_shape(expected)} with {want}={dims[want]} "
                    f"(from another argument), got {list(shape)}")
            dims[want] = got
        elif want != got:
            raise ValueError(f"{name}: expected shape {_fmt_shape(expected)}, got {list(shape)}")
    return dims


def check_floating(name: str, x: Any) -> None:
    """Require a floating-point dtype (float32 or float64)."""
    dtype = np.dtype(x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype)
    if dtype.kind != "f":
        raise ValueError(f"{name}: expected a floating-point array (float32/float64), got dtype {dtype}")


def check_finite(name: str, x: Any) -> None:
    """Raise if a concrete `x` holds NaN or inf (skipped for tracers)."""
    if not is_concrete(x):
        return
    a = np.asarray(x)
    if a.dtype.kind in "fc":
        bad = ~np.isfinite(a)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name}: contains {int(bad.sum())} non-finite value(s) (NaN/inf), "
                             f"first at index {idx}")


def check_nonempty(name: str, x: Any, axis: int = 0, what: str = "keypoints") -> None:
    """Raise if `x` has size 0 along `axis` (e.g. an empty keypoint set)."""
    n = np.shape(x)[axis]
    if n == 0:
        raise ValueError(f"{name}: empty set of {what} (size 0 along axis {axis}); "
                         f"at least one is required")


def check_unit_quaternion(name: str, q: Any, tol: float = 1e-3) -> None:
    """Raise if a concrete quaternion array [..., 4] has a norm farther than `tol` from 1."""
    if not is_concrete(q):
        return
    n = np.linalg.norm(np.asarray(q, dtype=np.float64), axis=-1)
    bad = np.abs(n - 1.0) > tol
    if np.any(bad):
        first = np.asarray(n).reshape(-1)[np.argmax(np.asarray(bad).reshape(-1))]
        raise ValueError(f"{name}: quaternion norm {first:.6g} is not 1 (tolerance {tol}); "
                         f"check the component order (xyzw vs wxyz) and the columns read")


def check_increasing(name: str, t: Any, mask: Any = None) -> None:
    """Raise if concrete timestamps [M] (restricted to `mask`) are not strictly increasing."""
    if not (is_concrete(t) and (mask is None or is_concrete(mask))):
        return
    a = np.asarray(t, dtype=np.float64)
    if mask is not None:
        a = a[np.asarray(mask, dtype=bool)]
    d = np.diff(a)
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0))
        raise ValueError(f"{name}: timestamps must be strictly increasing; "
                         f"{name}[{k + 1}] = {a[k + 1]!r} <= {name}[{k}] = {a[k]!r}")


def check_prefix_mask(name: str, mask: Any) -> None:
    """Raise if a concrete boolean mask [M] is not of the form [True]*n + [False]*(M-n)."""
    if not is_concrete(mask):
        return
    m = np.asarray(mask, dtype=bool)
    n = int(m.sum())
    if not (m[:n].all() and not m[n:].any()):
        raise ValueError(f"{name}: padding mask must mark a prefix of valid samples "
                         f"(valid samples first, padding last)")


def check_intrinsics(name: str, K: Any) -> None:
    """Require a pinhole matrix [..., 3, 3] with positive focal lengths and last row [0, 0, 1]."""
    check_shape(name, K, (..., 3, 3))
    check_floating(name, K)
    check_finite(name, K)
    if is_concrete(K):
        k = np.asarray(K, dtype=np.float64)
        if np.any(k[..., 0, 0] <= 0) or np.any(k[..., 1, 1] <= 0):
            raise ValueError(f"{name}: focal lengths fx = K[0,0] and fy = K[1,1] must be > 0")
        if not np.allclose(k[..., 2, :], [0.0, 0.0, 1.0]):
            raise ValueError(f"{name}: last row of an intrinsics matrix must be [0, 0, 1]")


def _rotation_defect(R: np.ndarray) -> tuple[float, bool]:
    """(max |R^T R - I|, any det <= 0) of rotation matrices [..., 3, 3]."""
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(initial=0.0)
    return float(err), bool(np.any(np.linalg.det(R) <= 0))


def check_pose(name: str, T: Any, tol: float = 1e-3) -> None:
    """Require an SE(3) matrix [..., 4, 4]: orthonormal rotation with det +1, last row [0,0,0,1]."""
    check_shape(name, T, (..., 4, 4))
    check_floating(name, T)
    check_finite(name, T)
    if is_concrete(T):
        t = np.asarray(T, dtype=np.float64)
        err, flipped = _rotation_defect(t[..., :3, :3])
        if err > tol or flipped:
            raise ValueError(f"{name}: the 3x3 rotation block is not a proper rotation "
                             f"(max |R^T R - I| = {err:.3g}, tolerance {tol})")
        if not np.allclose(t[..., 3, :], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f"{name}: last row of an SE(3) matrix must be [0, 0, 0, 1]")


def check_rotation(name: str, R: Any, tol: float = 1e-3) -> None:
    """Require a rotation matrix [..., 3, 3] (orthonormal, det +1)."""
    check_shape(name, R, (..., 3, 3))
    check_floating(name, R)
    check_finite(name, R)
    if is_concrete(R):
        err, flipped = _rotation_defect(np.asarray(R, dtype=np.float64))
        if err > tol or flipped:
            raise ValueError(f"{name}: not a proper rotation matrix (max |R^T R - I| = {err:.3g})")


MAX_DEPTH_M = 1000.0  # anything deeper is a unit error (raw uint16 sensor values, millimetres)


def check_depth(name: str, depth: Any) -> None:
    """Require a float depth map [H, W] in metres (0 = invalid). NaN and +-inf are invalid
    pixels too (several drivers write +inf for "no return"); they are masked where depth is
    sampled (geometry.sample_depth), so only finite values are checked for raw sensor units."""
    check_shape(name, depth, (None, None))
    dtype = np.dtype(depth.dtype if hasattr(depth, "dtype") else np.asarray(depth).dtype)
    if dtype.kind != "f":
        raise ValueError(f"{name}: expected float z-depth in metres, got dtype {dtype} "
                         f"(divide raw sensor values by the depth scale, e.g. 5000 for TUM/ETH3D)")
    if is_concrete(depth):
        d = np.asarray(depth)
        finite = d[np.isfinite(d)]
        mx = float(finite.max()) if finite.size else 0.0
        if mx > MAX_DEPTH_M:
            raise ValueError(f"{name}: depth values up to {mx:.4g} m look like raw sensor units; "
                             f"pass metres")
