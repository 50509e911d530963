"""Shared fixtures: float64 mode, paths to the real sample data in ../shared/data."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# The training and CLI tests compile the same tiny train / eval steps again and again (each
# train() call and each subprocess jits its own closures). A persistent XLA cache in a private
# temporary folder, removed at exit, lets the repeats load the compiled program instead; the
# subprocesses inherit it through the environment. A folder the user set is used as it is.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _xla_cache = tempfile.mkdtemp(prefix="jaxglue-tests-xla-cache-")
    atexit.register(shutil.rmtree, _xla_cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _xla_cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")

import jax  # noqa: E402  (after the cache settings, which jax reads at import)
import numpy as np
import pytest

# "auto" (the default compute dtype) picks bf16 products on CPUs with bf16 units; the suite
# compares against float32 references, so it pins "auto" to float32 (subprocesses inherit it).
# tests/test_precision.py checks the resolution itself with an explicit environment.
os.environ["JAXGLUE_COMPUTE_DTYPE"] = "float32"


def shared_data_dir() -> Path:
    """Folder of real sample data: $JAXGLUE_SHARED_DATA, else ../shared/data beside the repo."""
    env = os.environ.get("JAXGLUE_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture
def x64():
    """Run the test body with 64-bit JAX types (the float64 reference mode)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture
def shared_data():
    """Path of ../shared/data; the test is skipped with a reason when it is absent."""
    d = shared_data_dir()
    if not d.is_dir():
        pytest.skip(f"real sample data not found at {d} (set JAXGLUE_SHARED_DATA to its folder)")
    return d


@pytest.fixture(scope="session")
def tiny_synthetic_cache(tmp_path_factory):
    """A cache folder shared by the training tests: the tiny synthetic world (3 sequences of
    1 s) is rendered once per session by the first run that needs it.

    Under pytest-xdist (``-n auto``) the workers share one folder in the run's common temporary
    directory (the data layer is safe for concurrent writers): the first worker renders the
    world and mines the tiny pairs under a file lock while the others wait, instead of each
    rendering its own (~1 min per worker on 2 cores)."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return tmp_path_factory.mktemp("tiny-synthetic-cache")
    root = tmp_path_factory.getbasetemp().parent / "tiny-synthetic-cache"  # the run's, not a worker's
    root.mkdir(exist_ok=True)
    from jaxglue.data.splits import build_splits

    with open(root.with_suffix(".lock"), "w") as lock:
        try:
            import fcntl

            fcntl.flock(lock, fcntl.LOCK_EX)
        except ImportError:  # no fcntl (Windows): the workers may render it concurrently, which is safe
            pass
        build_splits(tiny_data_cfg(root), log=lambda *_: None)
    return root


def tiny_model():
    """The matcher the training tests train (SIFT-sized input, 32 dims, one layer)."""
    from jaxglue.model import MatcherConfig

    return MatcherConfig(descriptor_dim=128, model_dim=32, layers=1, sinkhorn_iterations=10)


def tiny_data_cfg(cache):
    """The tiny synthetic training data: 3 sequences of 1 s, 64 keypoints, 12 pairs each."""
    from jaxglue.training import DataConfig

    return DataConfig(cache_dir=str(cache), keypoints=64, synthetic_sequences=3, synthetic_duration_s=1.0,
                      max_pairs=12)


@pytest.fixture
def cache(tiny_synthetic_cache):
    return tiny_synthetic_cache


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_rotation_vectors(rng: np.random.Generator, n: int, max_angle: float = np.pi) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(n, 1))
