"""The whole evaluate.py job: checkpoints, the data config and pairs to evaluate on, the methods,
the run and its outputs."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np

from jaxglue import checkpoint
from jaxglue.data import DataError
from jaxglue.data.splits import DATASETS, SYNTHETIC_ONLY_FIELDS, ConcatDataset, DataConfig, Subset, build_splits
from jaxglue.evaluation.config import EvalConfig, EvaluationError
from jaxglue.evaluation.report import write_outputs
from jaxglue.evaluation.run import baseline_methods, evaluate, model_method, two_pass_method
from jaxglue.features import DESCRIPTOR_DIM
from jaxglue.model import MatcherParams
from jaxglue.precision import cpu_info, describe_compute_dtype, resolve_compute_dtype
from jaxglue.version import __version__


# ----------------------------------------------------------------------------- checkpoints + data

def resolve_checkpoint(path: str | Path) -> tuple[str, MatcherParams, dict]:
    """(row name, params, metadata) of a model folder (jaxglue.json inside) or of a training
    run folder (its best/ model, else latest/). EvaluationError with what was expected."""
    try:
        p = checkpoint.model_folder(path)  # a folder, a run folder, or a shipped model name ("pretrained")
    except ValueError as e:
        raise EvaluationError(f"--ckpt: {e}") from e
    if not p.exists():
        raise EvaluationError(f"--ckpt: {p} does not exist (nor is it a shipped model: "
                              f"{', '.join(checkpoint.PRETRAINED)})")
    if not (p / checkpoint.META).is_file():
        raise EvaluationError(f"--ckpt: {p} is neither a jaxglue model folder (with {checkpoint.META}) nor a "
                              f"training run folder (with best/ or latest/)")
    try:
        meta = checkpoint.read_metadata(p)
        params = checkpoint.load(p)
    except ValueError as e:
        raise EvaluationError(f"--ckpt: {e}") from e
    name = p.parent.name if p.name in ("best", "latest") else (str(path) if str(path) in checkpoint.PRETRAINED else p.name)
    if p.name == "latest":
        name += "/latest"
    return name, params, meta


def data_config_for(metas: list[dict], overrides: dict):
    """The DataConfig to evaluate on: the first checkpoint's training data settings (same
    synthetic world, features and cache), with the given overrides (None = keep)."""
    base: dict = {}
    for m in metas:
        d = m.get("extra", {}).get("configs", {}).get("data")
        if d:
            base = {k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(DataConfig)}}
            break
    trained_on = base.get("dataset")
    if overrides.get("dataset") and overrides["dataset"] != trained_on:
        base.pop("data_root", None)  # the training data's folder belongs to the other dataset
    # every split is scored with SuperGlue's depth-only labels, whatever a model trained with
    base["epipolar_labels"] = False
    # and on the native cameras (or --resize's): a model's extra training resolutions would
    # otherwise add scaled copies to the train split that --split train / all score
    base["train_scales"] = None
    base.update({k: v for k, v in overrides.items() if v is not None})
    if "dataset" not in base:
        raise EvaluationError("--dataset: required when no checkpoint records its training data")
    unknown = [n for n in str(base["dataset"]).split(",") if n.strip() not in DATASETS]
    if unknown:
        raise EvaluationError(f"--dataset: unknown dataset {unknown[0]!r}; expected one of {', '.join(DATASETS)}, "
                              f"or several joined by commas")
    if "synthetic" not in [n.strip() for n in base["dataset"].split(",")]:
        for k in SYNTHETIC_ONLY_FIELDS:  # the training mix's, not this data's
            base.pop(k, None)
    needs_root = [n for n in base["dataset"].split(",") if n.strip() != "synthetic"]
    if needs_root and not base.get("data_root"):
        raise EvaluationError(f"--data-root: required for --dataset {base['dataset']}")
    return DataConfig(**base)


def evaluation_pairs(dcfg, split: str, limit: int | None, log=print):
    """The pairs of `split` ("train" | "val" | "test" | "all") with at most `limit` of them
    (evenly spaced, deterministic)."""
    which = ("train", "val", "test") if split == "all" else (split,)
    try:
        splits = build_splits(dcfg, log, which=which, require_train=False)
    except DataError as e:
        raise EvaluationError(str(e)) from e
    parts = [splits[s] for s in which]
    ds = parts[0] if len(parts) == 1 else ConcatDataset([p for part in parts for p in part.parts])
    if len(parts) > 1:
        ds.failures = [f for part in parts for f in part.failures]
    if len(ds) == 0 and not ds.failures:
        hint = (" (datasets with fewer than 3 sequences are split by frames: the last 20 % or --test-frames "
                "are the test split; --split all evaluates the train, val and test splits together)" if split != "all" else "")
        raise EvaluationError(f"no pairs with ground truth in the {split} split of {dcfg.dataset}{hint}; pairs need "
                              f"GT poses and depth (overlap >= 0.3, >= 50 GT matches) or homographies")
    if limit is not None and len(ds) > limit:
        idx = np.unique(np.linspace(0, len(ds) - 1, limit).round().astype(int))
        sub = Subset(ds, idx)
        sub.failures = ds.failures
        ds = sub
    return ds


def with_compute_dtypes(loaded: list[tuple[str, MatcherParams, dict]], ckpts: list[str],
                        compute_dtypes: Sequence[str] | None):
    """Each checkpoint once per requested compute dtype (None = as loaded: "auto"); rows get a
    " [bfloat16]"-style suffix when the dtype is not the one the model was trained with.
    Returns (loaded, ckpts)."""
    if not compute_dtypes:
        return loaded, ckpts
    out, paths = [], []
    for (name, params, meta), c in zip(loaded, ckpts):
        for dt in dict.fromkeys(compute_dtypes):
            try:
                p = params.with_compute_dtype(dt)
            except ValueError as e:
                raise EvaluationError(f"--compute-dtype: {e}") from e
            trained = meta.get("model", {}).get("compute_dtype", "float32")
            out.append((name if dt == trained else f"{name} [{dt}]", p, meta))
            paths.append(c)
    return out, paths


def evaluate_checkpoints(ckpts: list[str], data_overrides: dict, split: str, limit: int | None,
                         cfg: EvalConfig, out_dir: Path, progress: bool = True, log=print,
                         compute_dtypes: Sequence[str] | None = None) -> tuple[dict, dict]:
    """The whole ``evaluate.py`` job: load, build pairs, run, write. Returns (results, paths).

    compute_dtypes: run every checkpoint in each of these matrix-product dtypes (one row each);
    None = each in the dtype it was saved with.
    """
    if limit is not None and (not isinstance(limit, int) or limit < 1):
        raise EvaluationError(f"--limit: expected at least 1 pair, got {limit!r}")
    if split not in ("test", "val", "train", "all"):
        raise EvaluationError(f"--split: expected test, val, train or all, got {split!r}")
    loaded, ckpts = with_compute_dtypes([resolve_checkpoint(c) for c in ckpts], ckpts, compute_dtypes)
    if cfg.prior_gate is not None:
        loaded = [(n, p.with_prior_gate(cfg.prior_gate), m) for n, p, m in loaded]
    names = [n for n, _, _ in loaded]
    names = [n if names.count(n) == 1 else f"{n} [{k}]" for k, n in enumerate(names)]
    # the protocol fixes keypoints and label rules, whatever the checkpoints trained with
    dcfg = data_config_for([m for _, _, m in loaded], {**data_overrides, **cfg.rules.data_overrides()})
    for (_, params, _), n in zip(loaded, names):
        want = DESCRIPTOR_DIM[dcfg.extractor]
        if params.config.descriptor_dim != want:
            raise EvaluationError(f"--ckpt {n}: the model takes {params.config.descriptor_dim}-dim descriptors but "
                                  f"the {dcfg.extractor} features have {want}; evaluate models of one extractor together")
    ds = evaluation_pairs(dcfg, split, limit, log)
    log(f"protocol {cfg.protocol}: {cfg.rules.summary}")
    log(f"evaluating {len(ds)} {split} pairs of {dcfg.dataset}"
        + (f" ({len(ds.failures)} unreadable)" if getattr(ds, "failures", None) else "")
        + f" with {len(names)} checkpoint(s) and {len(cfg.guided_radii) + 2} baselines")
    for line in dict.fromkeys(f"{n}: {describe_compute_dtype(p.config.compute_dtype)}" for n, (_, p, _) in zip(names, loaded)):
        log(line)
    methods = [model_method(n, p) for n, (_, p, _) in zip(names, loaded)]
    if cfg.without_prior:
        methods += [model_method(f"{n} prior=None", p, use_prior=False)
                    for n, (_, p, _) in zip(names, loaded) if p.config.uses_prior]
    if cfg.two_pass:
        # the first pass's matches that feed RANSAC: those the evaluation counts (--threshold, else the model's)
        for n, (_, p, _) in zip(names, loaded):
            if p.config.uses_prior:
                methods.append(two_pass_method(f"{n} two-pass", p, cfg.threshold))
                methods.append(two_pass_method(f"{n} two-pass +depth", p, cfg.threshold, with_depth=True))
    methods += baseline_methods(cfg)
    res = evaluate(methods, ds, cfg, out_dir, progress, log)
    meta = {"jaxglue_version": __version__, "dataset": dcfg.dataset, "split": split, "protocol": cfg.protocol,
            "cpu": cpu_info().describe(),
            "data": dataclasses.asdict(dcfg),
            "checkpoints": {n: {"path": str(Path(c).absolute()), "model": dataclasses.asdict(p.config),
                                "compute_dtype_used": resolve_compute_dtype(p.config.compute_dtype),
                                "prior_gate_used": p.config.prior_gate,
                                "step": m.get("extra", {}).get("step")}
                            for n, c, (_, p, m) in zip(names, ckpts, loaded)}}
    paths = write_outputs(res, cfg, out_dir, meta)
    return res, paths
