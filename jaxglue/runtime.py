"""Process-level settings that change how fast a front end runs, not what it computes.

:func:`tune_allocator` keeps freed memory in the C heap for reuse. OpenCV's SIFT allocates its
scale-space pyramid afresh for every image (about 70 MB for a 640x480 frame: the 2x upsampled
first octave alone is 11 float images of 1280x960). With glibc's defaults those blocks are
mapped from the OS and returned after each image, so every frame zero-fills ~17 000 new pages
(minor page faults), which costs as much as the filtering itself on a virtual machine. With a
high mmap threshold and trim threshold the same blocks are reused from frame to frame.

Measured (2-core AMD EPYC, AVX2 only, a shared host, ``benchmarks/allocator_speed.py``):
``jaxglue.features.extract`` of a TUM frame (SIFT top-512, raw) in a front end's loop went
from ~18 000 page faults per frame to none, and from 77-87 ms to 40-45 ms; the model's match
is level at N = 512.

The settings are process-wide, so the library never applies them by itself: the command-line
tools call :func:`tune_allocator` at start-up (``--no-tune-allocator`` turns it off), and an
application calls it once if it wants the same. Only glibc (Linux) has these knobs; elsewhere
it does nothing and says so. Memory the process frees stays reserved by it (up to
``trim_threshold_mb`` of free heap before any is given back), so its resident size grows by
about one frame's working set.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import sys

# mallopt parameter numbers (glibc malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8


@dataclasses.dataclass(frozen=True)
class AllocatorSettings:
    """What :func:`tune_allocator` did: ``applied`` False with ``reason`` where it could not."""

    applied: bool
    mmap_threshold_mb: int
    trim_threshold_mb: int
    reason: str = ""
    arenas: int | None = None

    def describe(self) -> str:
        if self.applied:
            arenas = f", at most {self.arenas} arena(s)" if self.arenas else ""
            return (f"glibc malloc: mmap threshold {self.mmap_threshold_mb} MB, trim threshold "
                    f"{self.trim_threshold_mb} MB{arenas} (freed memory reused)")
        return f"allocator defaults ({self.reason})"


_applied: AllocatorSettings | None = None


def _glibc():
    if not sys.platform.startswith("linux"):
        return None, f"not Linux ({sys.platform})"
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError as e:
        return None, f"no C library to load ({e})"
    if not hasattr(libc, "mallopt") or not hasattr(libc, "gnu_get_libc_version"):
        return None, "the C library is not glibc"
    return libc, ""


def tune_allocator(mmap_threshold_mb: int = 256, trim_threshold_mb: int = 512,
                   arenas: int | None = None) -> AllocatorSettings:
    """Raise glibc's mmap and trim thresholds so that large blocks freed by one frame (SIFT's
    pyramid) are reused by the next instead of being unmapped and faulted in again.

    mmap_threshold_mb: blocks up to this size come from the heap (glibc's default: 128 KB,
    growing dynamically to at most 32 MB). trim_threshold_mb: free heap kept before returning
    any to the OS (default 128 KB, dynamic). Returns what was done; on a C library other than
    glibc nothing is changed (``applied`` False). Calling it again with other values applies them.

    arenas: at most this many malloc arenas (None: glibc's default, 8 per core). A thread's own
    arena grows in sub-heaps of at most 64 MB, so larger blocks allocated off the main thread
    (XLA's buffers at N = 2048) are mapped from the OS whatever the threshold; with 1 every
    thread shares the main heap. Takes effect for threads that have not allocated yet.
    """
    global _applied
    for name, v in (("mmap_threshold_mb", mmap_threshold_mb), ("trim_threshold_mb", trim_threshold_mb)):
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 4096:
            raise ValueError(f"tune_allocator: {name} expected an int in [1, 4096] (MB), got {v!r}")
    if arenas is not None and (isinstance(arenas, bool) or not isinstance(arenas, int) or arenas < 1):
        raise ValueError(f"tune_allocator: arenas expected None or an int >= 1, got {arenas!r}")
    if trim_threshold_mb < mmap_threshold_mb:
        raise ValueError(f"tune_allocator: trim_threshold_mb ({trim_threshold_mb}) must be at least "
                         f"mmap_threshold_mb ({mmap_threshold_mb}), or freed blocks are given back at once")
    libc, why = _glibc()
    if libc is None:
        _applied = AllocatorSettings(False, mmap_threshold_mb, trim_threshold_mb, why)
        return _applied
    ok = (libc.mallopt(M_MMAP_THRESHOLD, mmap_threshold_mb << 20) == 1
          and libc.mallopt(M_TRIM_THRESHOLD, trim_threshold_mb << 20) == 1
          and (arenas is None or libc.mallopt(M_ARENA_MAX, arenas) == 1))
    _applied = AllocatorSettings(ok, mmap_threshold_mb, trim_threshold_mb,
                                 "" if ok else "glibc refused the values (mallopt returned 0)", arenas)
    return _applied


def allocator_settings() -> AllocatorSettings:
    """What this process's last :func:`tune_allocator` call did (defaults when never called)."""
    return _applied or AllocatorSettings(False, 0, 0, "tune_allocator() not called")
