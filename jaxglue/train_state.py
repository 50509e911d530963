"""A training run folder on disk: the resumable state, config.json checks, and log.jsonl.

Layout and guarantees are in :mod:`jaxglue.training`; every write here is atomic (a temporary
folder or file renamed into place) or, for the log, an fsynced append that repairs a line torn
by a kill."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from jaxglue import checkpoint
from jaxglue.model import MatcherConfig
from jaxglue.version import __version__

# config.json's layout; a run folder written by a newer jaxglue (a larger number) is refused
RUN_FORMAT_VERSION = 1


class TrainState(NamedTuple):
    variables: Any
    opt_state: Any
    step: jax.Array


class TrainingError(RuntimeError):
    """A run that cannot start or continue (the message says why and what to do)."""


def save_state(workdir: Path, state: TrainState, meta: dict) -> None:
    """Full training state for --resume, written atomically to workdir/state."""
    final = Path(workdir).absolute() / "state"
    checkpoint.recover(final)
    tmp = checkpoint.make_tmp_dir(final)
    try:
        ck = checkpoint.checkpointer()
        ck.save(tmp / "tree", jax.tree.map(np.asarray, {"variables": state.variables,
                                                        "opt_state": state.opt_state, "step": state.step}))
        ck.wait_until_finished()
        ck.close()
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
        checkpoint.atomic_replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def has_state(workdir: Path) -> bool:
    """Whether workdir holds a saved training state (after repairing an interrupted save)."""
    return (checkpoint.recover(Path(workdir).absolute() / "state") / "meta.json").is_file()


def _read_json(path: Path, what: str) -> dict:
    try:
        out = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TrainingError(f"{what}: {path} is unreadable or not valid JSON ({e}); it was not written by a "
                            f"complete jaxglue save") from e
    if not isinstance(out, dict):
        raise TrainingError(f"{what}: {path} holds a JSON {type(out).__name__}, expected an object")
    return out


def load_state(workdir: Path, template: TrainState) -> tuple[TrainState, dict]:
    """The state saved by :func:`save_state`, restored into the structure of `template`."""
    path = Path(workdir).absolute() / "state"
    if not has_state(workdir):
        raise TrainingError(f"--resume: no training state in {workdir} (state/meta.json missing)")
    meta = _read_json(path / "meta.json", "--resume")
    need = {"epoch": int, "batch_in_epoch": int, "bad_epochs": int, "elapsed_s": (int, float)}
    for key, kind in need.items():
        if not isinstance(meta.get(key), kind) or isinstance(meta.get(key), bool):
            raise TrainingError(f"--resume: {path / 'meta.json'}: field {key!r} missing or not a number")
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype),
                            {"variables": template.variables, "opt_state": template.opt_state, "step": template.step})
    ck = checkpoint.checkpointer()
    try:
        tree = ck.restore(path / "tree", abstract)
    except Exception as e:  # noqa: BLE001
        raise TrainingError(f"--resume: the state in {path} does not match this model config ({e})") from e
    finally:
        ck.close()
    return TrainState(tree["variables"], tree["opt_state"], tree["step"]), meta


def configs_json(mcfg, dcfg, tcfg) -> dict:
    """The run's config.json content: the model, data and training configs as dictionaries."""
    return {"format_version": RUN_FORMAT_VERSION, "model": dataclasses.asdict(mcfg), "data": dataclasses.asdict(dcfg),
            "train": dataclasses.asdict(tcfg)}


def check_workdir(workdir: Path, cfgs: dict, resume: bool, config_classes: dict) -> None:
    """Refuse a --workdir that is not ours, a new run over an old one, or a resume with other
    settings (budget, save and dtype fields may change). config_classes: {"data": DataConfig,
    "train": TrainConfig}, whose defaults fill fields a saved config predates."""
    cfg_file = checkpoint.recover(workdir / "config.json")
    if not cfg_file.is_file():
        if resume:
            raise TrainingError(f"--resume: {workdir} holds no run (no config.json)")
        if workdir.exists() and any(workdir.iterdir()):
            raise TrainingError(f"--workdir: {workdir} is not empty and holds no jaxglue run; choose another folder")
        return
    old = _read_json(cfg_file, "--workdir")
    version = old.get("format_version", 1)   # runs written before the field existed are version 1
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise TrainingError(f"--workdir: {cfg_file} has format_version {version!r}, expected a positive integer")
    if version > RUN_FORMAT_VERSION:
        raise TrainingError(f"--workdir: {cfg_file} has format_version {version}, newer than this jaxglue "
                            f"{__version__} knows (format_version {RUN_FORMAT_VERSION}); resume it with the "
                            f"jaxglue that wrote it, or a newer one")
    if not resume:
        raise TrainingError(f"--workdir: {workdir} already holds a run; pass --resume to continue it, "
                            f"or choose another --workdir (nothing was overwritten)")
    skip = {"epochs", "patience", "max_minutes", "max_steps",  # may change on resume
            "save_every_minutes", "save_every_steps",
            "compute_dtype"}  # how products run (logged), not what is trained: a run goes on in either
    for part in ("model", "data", "train"):
        saved = old.get(part, {})
        if part == "model":  # fields added since the run was written take their defaults
            try:
                saved = json.loads(json.dumps(dataclasses.asdict(MatcherConfig.from_dict(saved))))
            except (TypeError, ValueError):
                pass  # reported as a difference below
        else:
            cls = config_classes[part]
            added = {f.name: f.default for f in dataclasses.fields(cls) if f.name not in saved}
            saved = json.loads(json.dumps({**added, **saved}))
        a = {k: v for k, v in saved.items() if k not in skip}
        b = {k: v for k, v in json.loads(json.dumps(cfgs[part])).items() if k not in skip}
        if a != b:
            diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            raise TrainingError(f"--resume: {workdir} was trained with other {part} settings ({', '.join(diff)}); "
                                f"resume with the same settings or start a new --workdir")


def append_log_row(path: Path, row: dict) -> None:
    """Append one JSON line; a line torn by an earlier kill is ended first so rows never merge."""
    with open(path, "ab+") as f:
        f.seek(0, os.SEEK_END)
        torn = False
        if f.tell() > 0:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
        f.write((("\n" if torn else "") + json.dumps(row) + "\n").encode())
        f.flush()
        os.fsync(f.fileno())


def read_log(path: Path) -> list[dict]:
    """The rows of a run's log.jsonl, skipping a line torn by a kill (and any non-row line)."""
    rows = []
    for line in Path(path).read_text(errors="replace").splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "step" in row:
            rows.append(row)
    return rows
