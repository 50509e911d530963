"""jaxglue.runtime.tune_allocator: freed large blocks are reused instead of being faulted in
again (each case in its own process: the setting is process-wide)."""

import subprocess
import sys
import textwrap

import pytest

from jaxglue.runtime import _glibc, tune_allocator

# 64 MB blocks: above glibc's largest dynamic mmap threshold (32 MB), so by default every one is
# mapped from the OS, zero-filled page by page and unmapped on free (as SIFT's pyramid is)
PROBE = textwrap.dedent("""
    import ctypes, resource, sys
    import jaxglue
    s = jaxglue.tune_allocator() if sys.argv[1] == "tuned" else jaxglue.runtime.allocator_settings()
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
    n = 64 << 20
    def block():
        p = libc.malloc(n)
        libc.memset(p, 1, n)
        libc.free(p)
    block()
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(4):
        block()
    print(s.applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
""")


def _faults(mode: str) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    applied, faults = out.stdout.split()
    return applied == "True", int(faults)


@pytest.mark.skipif(_glibc()[0] is None, reason="tune_allocator acts on glibc only: " + _glibc()[1])
def test_tuned_allocator_reuses_freed_blocks_instead_of_faulting_them_in_again():
    applied_default, default = _faults("default")
    applied, tuned = _faults("tuned")
    assert applied and not applied_default
    # untuned: ~16 000 faults per 64 MB block (none where the kernel backs it with huge pages);
    # tuned: the block stays in the heap and is reused, so ~none
    assert tuned <= max(default // 20, 200), (default, tuned)
    if default > 4 * 8000:
        assert tuned < 1000


def test_tune_allocator_refuses_values_that_cannot_work():
    for kw in ({"mmap_threshold_mb": 0}, {"mmap_threshold_mb": True}, {"trim_threshold_mb": 10 ** 6},
               {"mmap_threshold_mb": 64, "trim_threshold_mb": 32}, {"mmap_threshold_mb": 1.5}, {"arenas": 0},
               {"arenas": True}):
        with pytest.raises(ValueError, match="tune_allocator"):
            tune_allocator(**kw)


def test_allocator_settings_say_what_was_done():
    import jaxglue

    out = subprocess.run([sys.executable, "-c", "import jaxglue; print(jaxglue.runtime.allocator_settings().describe()); "
                          "print(jaxglue.tune_allocator(64, 128).describe()); print(jaxglue.tune_allocator(arenas=1).describe())"], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out[0] == "allocator defaults (tune_allocator() not called)"
    if _glibc()[0] is not None:
        assert out[1].startswith("glibc malloc: mmap threshold 64 MB, trim threshold 128 MB (")
        assert out[2].startswith("glibc malloc: mmap threshold 256 MB, trim threshold 512 MB, at most 1 arena(s)")
    assert jaxglue.tune_allocator is tune_allocator
