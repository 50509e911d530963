"""Saving and loading matcher weights with their config (orbax-checkpoint).

A saved model is a folder::

    PATH/
      jaxglue.json     {"format": 1, "jaxglue_version": ..., "model": {MatcherConfig}, "extra": {...}}
      variables/       orbax StandardCheckpointer tree of the Flax variables

Saving is atomic: everything is written to a temporary sibling folder that replaces PATH
with a rename only once complete, so a crash at any moment leaves either the old or the new
checkpoint, never a mixture.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxglue.model import MatcherConfig, MatcherParams, init_variables

FORMAT = 1
META = "jaxglue.json"

# weights that ship inside the package (jaxglue/weights/<name>/, a saved model folder each):
# jaxglue.load(name) reads them; "pretrained" is the default model
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
PRETRAINED = {
    "pretrained": "sift-prior-l2",
    "sift-prior-l2": "sift-prior-l2",
}


def resolve(path: str | os.PathLike) -> Path:
    """A folder path, or the folder of a shipped model name (:data:`PRETRAINED`) when no such
    path exists. ValueError for a name whose weights are not installed."""
    p = Path(path)
    if p.exists() or str(path) not in PRETRAINED:
        return p
    folder = WEIGHTS_DIR / PRETRAINED[str(path)]
    if not (folder / META).is_file():
        raise ValueError(f"path: the shipped model {str(path)!r} is not installed (expected {folder}); "
                         f"reinstall jaxglue or pass a checkpoint folder")
    return folder


def atomic_replace(tmp: Path, final: Path) -> None:
    """Move the complete folder `tmp` to `final`, replacing an existing one by renames only
    (at every moment either the old or the new folder is complete under `final`'s name, up to
    the instant between the two renames, when the old one sits under a hidden name)."""
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def checkpointer() -> ocp.StandardCheckpointer:
    """An orbax checkpointer that reads and writes from this process alone: jaxglue saves host
    (NumPy) copies, and in a multi-process run only process 0 writes, so orbax must not wait
    for the other processes at its barriers."""
    if jax.process_count() == 1:
        return ocp.StandardCheckpointer()
    me = jax.process_index()
    return ocp.StandardCheckpointer(
        multiprocessing_options=ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me}))


def save(params: MatcherParams, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> Path:
    """Write `params` (weights + config, plus JSON-able `extra` metadata) to the folder `path`."""
    from jaxglue import __version__

    if not isinstance(params, MatcherParams):
        raise ValueError(f"params: expected MatcherParams, got {type(params).__name__}")
    path = Path(path).absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        variables = jax.tree.map(np.asarray, params.variables)
        ckptr = checkpointer()
        ckptr.save(tmp / "variables", variables)
        ckptr.wait_until_finished()
        ckptr.close()
        meta = {"format": FORMAT, "jaxglue_version": __version__,
                "model": json.loads(params.config.to_json()), "extra": extra or {}}
        (tmp / META).write_text(json.dumps(meta, indent=2, sort_keys=True))
        atomic_replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def read_metadata(path: str | os.PathLike) -> dict:
    """The JSON metadata of a saved model; ValueError if `path` is not a jaxglue checkpoint."""
    path = resolve(path)
    meta_file = path / META
    if not path.is_dir():
        raise ValueError(f"path: no checkpoint folder at {path}")
    if not meta_file.is_file():
        raise ValueError(f"path: {path} is not a jaxglue checkpoint (no {META})")
    try:
        meta = json.loads(meta_file.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"path: {meta_file} is not valid JSON ({e})") from e
    if meta.get("format") != FORMAT:
        raise ValueError(f"path: {path} has checkpoint format {meta.get('format')!r}; this jaxglue "
                         f"reads format {FORMAT}")
    return meta


def load(path: str | os.PathLike) -> MatcherParams:
    """Load weights and config saved by :func:`save` (or by ``train.py``), or a shipped model
    by name: ``load("pretrained")`` (see :data:`PRETRAINED`)."""
    path = resolve(path).absolute()
    meta = read_metadata(path)
    config = MatcherConfig.from_dict(meta["model"])
    abstract = jax.eval_shape(lambda: init_variables(config, jax.random.PRNGKey(0)))
    ckptr = checkpointer()
    try:
        variables = ckptr.restore(path / "variables", abstract)
    except Exception as e:  # noqa: BLE001 - orbax raises many types for a mismatched tree
        raise ValueError(f"path: weights in {path / 'variables'} do not match the saved config "
                         f"({type(e).__name__}: {e})") from e
    finally:
        ckptr.close()
    return MatcherParams(variables, config)
