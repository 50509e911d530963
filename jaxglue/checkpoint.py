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

import hashlib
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
from jaxglue.precision import CONFIG_DTYPES
from jaxglue.version import __version__

FORMAT = 1
META = "jaxglue.json"

# weights that ship inside the package (jaxglue/weights/<name>/, a saved model folder each):
# jaxglue.load(name) reads them; "pretrained" is the default model: the recipe the cross-scene
# runs chose (docs/cross_scene.md), trained on both rooms (sift-fast-syn). Until 2026-12-24 it
# was sift-prior-l2 (4-px NMS keypoints, point priors), which stays loadable by that name.
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
PRETRAINED = {
    "pretrained": "sift-fast-syn",
    "sift-prior-l2": "sift-prior-l2",
    "orb-prior-l2": "orb-prior-l2",   # ORB-256 features (ORB-SLAM front ends)
    # SIFT raw top-N, a prior with a stated covariance, the prior also in the assignment scores
    "sift-cov-ap": "sift-cov-ap",
    # sift-cov-ap's recipe after homography pre-training, with the descriptor skip: the full
    # recipe the cross-scene runs chose (docs/cross_scene.md)
    "sift-homog-skip": "sift-homog-skip",
    # sift-homog-skip fine-tuned with every training frame also at 0.5x and 2x per side
    # (--train-scales 0.5,2), the camera variety the cross-scene runs chose
    "sift-scales": "sift-scales",
    # sift-scales' recipe at half the width (model_dim 128): half the match time where the
    # products run in float32 (CPUs without bf16 units), for a small F1 cost (docs/speed.md)
    "sift-fast": "sift-fast",
    # sift-fast fine-tuned 500 steps with a fifth of its pairs from the random-camera synthetic
    # world textured with the training frames (the camera variety the cross-scene runs chose)
    "sift-fast-syn": "sift-fast-syn",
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


def model_folder(path: str | os.PathLike) -> Path:
    """The model folder that `path` names: itself when it holds a saved model (:data:`META`),
    a shipped model's folder for its name, or a training run's ``best/`` model (else
    ``latest/``) for a run folder. Anything else comes back as given (``load`` then says
    what is missing)."""
    p = resolve(path)
    if not (p / META).is_file():
        for sub in ("best", "latest"):
            if (p / sub / META).is_file():
                return p / sub
    return p


def training_data_config(path: str | os.PathLike) -> dict:
    """The data settings (``DataConfig`` as saved) the model that `path` names (as
    :func:`model_folder`) was trained with; {} for a model without that record (converted
    weights, older saves)."""
    meta = read_metadata(model_folder(path))
    configs = meta.get("extra", {}).get("configs")
    data = configs.get("data") if isinstance(configs, dict) else None
    return data if isinstance(data, dict) else {}


def trained_with_prior_covariance(path: str | os.PathLike) -> bool:
    """Whether the model that `path` names was trained with priors that state their covariance
    (``train.py --prior-covariance``), as its saved training config records."""
    return bool(training_data_config(path).get("prior_covariance", False))


def current_umask() -> int:
    """The process's umask, read without changing it where Linux shows it (/proc/self/status);
    elsewhere set and restored at once."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: str | os.PathLike, text: str) -> None:
    """Write a small text file so that a crash leaves the old or the new content, never a
    truncated file (temporary sibling, fsync, rename). The file gets the permissions of any
    file this process creates (0666 less the umask), not mkstemp's private 0600."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-{os.getpid()}-", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~current_umask())
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _pid_alive(pid: int) -> bool:
    if pid <= 0:  # not a pid we wrote (os.kill(0 or -1) would address process groups): keep it
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _leftovers(final: Path, kind: str) -> list[tuple[Path, int]]:
    """Hidden siblings ``.NAME.<kind>-PID...`` left by an interrupted save, with their writer's pid."""
    out = []
    if not final.parent.is_dir():
        return out
    prefix = f".{final.name}.{kind}-"
    for p in final.parent.iterdir():
        if p.name.startswith(prefix):
            pid = p.name[len(prefix):].split("-")[0]
            out.append((p, int(pid) if pid.isdigit() else -1))
    return out


def recover(final: str | os.PathLike) -> Path:
    """Repair what an interrupted :func:`atomic_replace` left next to `final`.

    A kill between its two renames leaves the complete previous folder under
    ``.NAME.old-PID`` and nothing under ``NAME``: it is moved back. Leftover temporary folders
    (``.NAME.tmp-PID-*``) of processes that no longer run, and stale ``.old`` copies next to a
    present `final`, are removed. Returns `final` as a Path."""
    final = Path(final)
    for p, pid in _leftovers(final, "tmp"):
        if pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    olds = sorted((p for p, pid in _leftovers(final, "old") if pid == os.getpid() or not _pid_alive(pid)),
                  key=lambda p: p.stat().st_mtime)
    if olds and not final.exists():
        os.replace(olds.pop(), final)  # the newest complete previous version
    for p in olds:
        shutil.rmtree(p, ignore_errors=True)
    return final


def atomic_replace(tmp: Path, final: Path) -> None:
    """Move the complete folder `tmp` to `final`, replacing an existing one by renames only
    (at every moment either the old or the new folder is complete under `final`'s name, up to
    the instant between the two renames, when the old one sits under a hidden name that
    :func:`recover` moves back)."""
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def make_tmp_dir(final: Path) -> Path:
    """A fresh hidden temporary folder next to `final` whose name records this process's pid
    (so that a later :func:`recover` can tell a dead writer's leftovers from a live one's).
    It gets the permissions of any folder this process creates (0777 less the umask), not
    mkdtemp's private 0700, since it becomes the final folder."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-{os.getpid()}-", dir=final.parent))
    os.chmod(tmp, 0o777 & ~current_umask())
    return tmp


CHECKPOINT_ENTRIES = {META, "variables"}


def check_replaceable(path: Path) -> None:
    """Refuse to replace anything at `path` but a jaxglue checkpoint made of nothing but its
    own files (saving replaces the whole folder). ValueError naming what is there."""
    if not os.path.lexists(path):
        return
    if not path.is_dir() or path.is_symlink():
        raise ValueError(f"path: {path} exists and is not a jaxglue checkpoint folder (a file or link); "
                         f"nothing was written; choose another path or remove it yourself")
    entries = {p.name for p in path.iterdir()}
    if not entries:
        return  # an empty folder holds nothing to lose
    if META not in entries:
        raise ValueError(f"path: {path} exists and is not a jaxglue checkpoint (no {META}; it holds "
                         f"{_listing(entries)}); nothing was written; choose another path")
    try:
        meta = json.loads((path / META).read_text())
        ok = isinstance(meta, dict) and meta.get("format") == FORMAT
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        ok = False
    if not ok:
        raise ValueError(f"path: {path / META} is not a readable jaxglue checkpoint of format {FORMAT}; "
                         f"nothing was written; choose another path")
    other = entries - CHECKPOINT_ENTRIES
    if other:
        raise ValueError(f"path: the checkpoint folder {path} also holds {_listing(other)}, which saving "
                         f"over it would delete; nothing was written; move them or choose another path")


def _listing(names) -> str:
    names = sorted(names)
    return ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")


def _leaf_name(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def checksums(variables) -> dict[str, str]:
    """sha256 of every array of a variables tree (dtype, shape and bytes), by '/'-joined path."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(variables)[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
        out[_leaf_name(path)] = h.hexdigest()
    return out


def verify_checksums(variables, expected: dict, where: Path) -> None:
    """ValueError naming the first array whose bytes differ from what was saved."""
    got = checksums(variables)
    if set(got) != set(expected):
        raise ValueError(f"path: the arrays in {where} are not the saved ones "
                         f"(missing {sorted(set(expected) - set(got))[:3]}, extra {sorted(set(got) - set(expected))[:3]})")
    bad = sorted(k for k in got if got[k] != expected[k])
    if bad:
        raise ValueError(f"path: {len(bad)} array(s) in {where} are corrupted (checksum mismatch, first: "
                         f"{bad[0]}); restore the checkpoint from a copy or retrain")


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
    """Write `params` (weights + config, plus JSON-able `extra` metadata) to the folder `path`.

    `path` must not exist, be an empty folder, or be a jaxglue checkpoint holding only its own
    files (it is then replaced atomically); anything else raises ValueError and nothing is
    written. The metadata records a sha256 of every array, verified by :func:`load`."""

    if not isinstance(params, MatcherParams):
        raise ValueError(f"params: expected MatcherParams, got {type(params).__name__}")
    path = Path(path).absolute()
    try:
        extra_json = json.loads(json.dumps(extra or {}, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"extra: expected JSON-serialisable metadata without NaN/inf ({e})") from e
    path.parent.mkdir(parents=True, exist_ok=True)
    recover(path)
    check_replaceable(path)
    tmp = make_tmp_dir(path)
    try:
        variables = jax.tree.map(np.asarray, params.variables)
        ckptr = checkpointer()
        ckptr.save(tmp / "variables", variables)
        ckptr.wait_until_finished()
        ckptr.close()
        meta = {"format": FORMAT, "jaxglue_version": __version__,
                "model": json.loads(params.config.to_json()), "extra": extra_json,
                "checksums": checksums(variables)}
        (tmp / META).write_text(json.dumps(meta, indent=2, sort_keys=True))
        atomic_replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def read_metadata(path: str | os.PathLike) -> dict:
    """The JSON metadata of a saved model; ValueError if `path` is not a jaxglue checkpoint."""
    path = resolve(path)
    if not path.exists():
        recover(path.absolute())  # a save killed between its two renames
    meta_file = path / META
    if not path.is_dir():
        raise ValueError(f"path: no checkpoint folder at {path}")
    if not meta_file.is_file():
        raise ValueError(f"path: {path} is not a jaxglue checkpoint (no {META})")
    try:
        meta = json.loads(meta_file.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"path: {meta_file} is not valid JSON ({e})") from e
    if not isinstance(meta, dict):
        raise ValueError(f"path: {meta_file} holds a JSON {type(meta).__name__}, expected an object "
                         f'{{"format": {FORMAT}, "model": {{...}}, ...}}')
    if meta.get("format") != FORMAT:
        raise ValueError(f"path: {path} has checkpoint format {meta.get('format')!r}; this jaxglue "
                         f"reads format {FORMAT}")
    if not isinstance(meta.get("model"), dict):
        raise ValueError(f"path: {meta_file} has no \"model\" object (the MatcherConfig); not a complete "
                         f"jaxglue checkpoint")
    for key, kind in (("extra", dict), ("checksums", dict)):
        if key in meta and not isinstance(meta[key], kind):
            raise ValueError(f"path: {meta_file}: \"{key}\" must be a JSON object, got {type(meta[key]).__name__}")
    return meta


def _saved_shapes(folder: Path) -> dict | None:
    """{tree path: shape} of the arrays orbax's index says `folder` holds; None if the index is
    missing or unreadable. (A fresh checkpointer: one whose restore failed may be unusable.)"""
    ckptr = checkpointer()
    try:
        tree = ckptr.metadata(folder).item_metadata.tree
        flat = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: hasattr(x, "shape"))[0]
    except Exception:  # noqa: BLE001 - no index, or one orbax cannot parse
        return None
    finally:
        ckptr.close()
    out = {jax.tree_util.keystr(k): tuple(v.shape) for k, v in flat if hasattr(v, "shape")}
    return out or None


def _restore_failure(path: Path, abstract, error: Exception) -> str:
    """What a failed restore of path/variables means: the weights are damaged (missing or cut
    files, no index), or they are intact but of another architecture than the saved config."""
    folder = path / "variables"
    detail = f"{type(error).__name__}: {str(error)[:300]}"
    fix = "restore the folder from a copy, or save or train the model again"
    if not folder.is_dir():
        return f"path: the checkpoint {path} is damaged: its weights folder {folder} is missing; {fix}"
    saved = _saved_shapes(folder.absolute())
    if saved is None:
        return (f"path: the checkpoint {path} is damaged: the index of its weights in {folder} (orbax's "
                f"_METADATA, manifest.ocdbt) is missing or unreadable; {fix} ({detail})")
    want = {jax.tree_util.keystr(k): tuple(v.shape)
            for k, v in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    if saved != want:
        diff = sorted(k for k in set(saved) | set(want) if saved.get(k) != want.get(k))
        return (f"path: weights in {folder} do not match the saved config in {path / META} (first of "
                f"{len(diff)} differing arrays: {diff[0]}: saved {saved.get(diff[0])}, config "
                f"{want.get(diff[0])}); the config file was edited or belongs to another model")
    return (f"path: the checkpoint {path} is damaged: an array file in {folder} is missing, truncated or "
            f"corrupt (the index lists every array of the config); {fix} ({detail})")


def load(path: str | os.PathLike, compute_dtype: str | None = "auto") -> MatcherParams:
    """Load weights and config saved by :func:`save`, a training run's best model (its folder,
    as ``train.py`` writes it; see :func:`model_folder`), or a shipped model by name:
    ``load("pretrained")`` (see :data:`PRETRAINED`).

    compute_dtype: the matrix-product dtype the loaded model runs with: "auto" (bf16 where the
    CPU has bf16 units, else float32; :func:`jaxglue.precision.resolve_compute_dtype`),
    "float32", "bfloat16", or None for the saved config's (what it was trained with). The
    weights are float32 in every case.
    """
    if compute_dtype is not None and compute_dtype not in CONFIG_DTYPES:
        raise ValueError(f"compute_dtype: expected one of {CONFIG_DTYPES} or None, got {compute_dtype!r}")
    path = model_folder(path).absolute()
    meta = read_metadata(path)
    try:
        config = MatcherConfig.from_dict(meta["model"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"path: the model config in {path / META} is invalid: {e}") from e
    abstract = jax.eval_shape(lambda: init_variables(config, jax.random.PRNGKey(0)))
    ckptr = checkpointer()
    try:
        variables = ckptr.restore(path / "variables", abstract)
    except Exception as e:  # noqa: BLE001 - orbax raises many types for a mismatched tree
        raise ValueError(_restore_failure(path, abstract, e)) from e
    finally:
        ckptr.close()
    if "checksums" in meta:  # checkpoints written before jaxglue recorded checksums have none
        verify_checksums(variables, meta["checksums"], path / "variables")
    params = MatcherParams(variables, config)
    return params if compute_dtype is None else params.with_compute_dtype(compute_dtype)
