"""Data parallelism: a 1-D device mesh, sharding host batches over it, and the few
multi-process collectives training needs (each a no-op with one process)."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


def device_mesh(devices=None) -> Mesh:
    """1-D data-parallel mesh over `devices` (default: every device of every process)."""
    return Mesh(np.array(jax.devices() if devices is None else devices), ("data",))


def shard(tree, mesh: Mesh, batch_axis: bool):
    """Put a pytree of host arrays on the mesh: split the leading (batch) axis over the
    devices, or replicate. With several processes each passes its own slice of the batch
    (:func:`process_slice`) and identical replicated values; JAX assembles the global array."""
    spec = NamedSharding(mesh, P("data") if batch_axis else P())
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(spec, np.asarray(x)), tree)


def process_slice(tree, index: int | None = None, count: int | None = None):
    """This process's share of a global batch (leading axis split evenly into `count` parts)."""
    index = jax.process_index() if index is None else index
    count = jax.process_count() if count is None else count
    if count == 1:
        return tree

    def cut(x):
        per = len(x) // count
        return x[index * per:(index + 1) * per]

    return jax.tree.map(cut, tree)


def to_host(tree):
    """NumPy copies of replicated device arrays (also of arrays spanning several processes)."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def gather(x) -> np.ndarray:
    """The global value of a batch-sharded array on every process."""
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def any_process(flag: bool) -> bool:
    """True on every process when `flag` is True on any (stop decisions must agree)."""
    if jax.process_count() == 1:
        return flag
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.array([flag]))))
