"""Training: datasets by name, the jitted data-parallel train step, checkpoints, resume, logs.

``train.py`` only parses arguments into the config dataclasses below and calls :func:`train`.

Run folder (``--workdir``)::

    config.json      model / data / training configs of the run (a --resume rewrites it with its budget)
    state/           full training state (weights, Adam moments, step, epoch, position, best
                     validation loss, patience counter): what --resume continues from
    latest/, best/   models (jaxglue.save format) loadable by jaxglue.load and evaluate.py
    log.jsonl        one line per epoch: losses, validation P/R/F1 at 0.2, sigma per layer, time
    curves.png       the curves, drawn at the end

Every folder is written under a temporary name and renamed into place, so a kill at any
moment leaves the previous complete checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, PartitionSpec as P

from jaxglue import checkpoint, losses, viz
from jaxglue.baselines import mutual_nearest_neighbour
from jaxglue.convert import with_assignment_prior, with_descriptor_dim, with_descriptor_skip, with_prior
from jaxglue.data import DataError
from jaxglue.data.splits import DataConfig, build_splits
from jaxglue.data.pairs import TrainingBatch, iterate_batches
from jaxglue.metrics import MatchCounts, match_counts
from jaxglue.model import MatcherConfig, MatcherParams, extract_matches, forward, init_variables, sigmas
from jaxglue.parallel import any_process, barrier, device_mesh, gather, process_slice, shard, to_host
from jaxglue.precision import describe_compute_dtype
# the run folder's I/O lives in train_state; TrainState / TrainingError stay importable from here
from jaxglue.train_state import (TrainingError, TrainState, append_log_row, check_workdir, configs_json,  # noqa: F401
                                 has_state, load_state, read_log, save_state)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    loss: str = "projection"          # "projection" | "matching"
    lr: float = 1e-4
    batch_size: int = 8
    epochs: int = 300
    patience: int = 20
    max_minutes: float | None = None  # wall-clock budget of the training loop
    max_steps: int | None = None      # stop after this many steps (tests, smoke runs)
    val_pairs: int = 200              # validation subset size (fixed, for speed)
    seed: int = 0
    projection_th: float = 3.0
    projection_margin: float = 10.0
    sigma_lr_multiplier: float = 100.0
    # examples per gradient chunk on each device: the local batch is processed in chunks of
    # this many pairs (lax.scan, gradients summed), which keeps the [N, M] attention and
    # Sinkhorn arrays cache-sized; 1.2x faster than the whole batch of 8 at once on a 2-core
    # CPU, same gradients up to float rounding. 0 = the whole local batch at once.
    microbatch: int = 2
    # the training state (workdir/state) is also saved inside epochs, after the step that
    # passes either interval (0 = off), so a kill or a scheduler's SIGTERM loses little work
    save_every_minutes: float = 10.0
    save_every_steps: int = 0

    def __post_init__(self):
        def need(ok, field, flag, what):
            if not ok:
                raise ValueError(f"TrainConfig.{field} ({flag}): expected {what}, got {getattr(self, field)!r}")

        def real(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

        def count(x):
            return isinstance(x, int) and not isinstance(x, bool)

        need(self.loss in ("projection", "matching"), "loss", "--loss", "'projection' or 'matching'")
        need(real(self.lr) and self.lr > 0, "lr", "--lr", "a finite number > 0")
        need(count(self.batch_size) and self.batch_size >= 1, "batch_size", "--batch-size", "an int >= 1")
        need(count(self.epochs) and self.epochs >= 1, "epochs", "--epochs", "an int >= 1")
        need(count(self.patience) and self.patience >= 1, "patience", "--patience", "an int >= 1")
        need(self.max_minutes is None or (real(self.max_minutes) and self.max_minutes > 0),
             "max_minutes", "--max-minutes", "a finite number of minutes > 0, or None")
        need(self.max_steps is None or (count(self.max_steps) and self.max_steps >= 0),
             "max_steps", "--max-steps", "an int >= 0, or None")
        need(count(self.val_pairs) and self.val_pairs >= 1, "val_pairs", "--val-pairs", "an int >= 1")
        need(count(self.seed) and self.seed >= 0, "seed", "--seed", "an int >= 0")
        need(real(self.projection_th), "projection_th", "projection_th", "a finite number")
        need(real(self.projection_margin) and self.projection_margin > 0, "projection_margin",
             "projection_margin", "a finite number > 0")
        need(real(self.sigma_lr_multiplier) and self.sigma_lr_multiplier > 0, "sigma_lr_multiplier",
             "--sigma-lr-multiplier", "a finite number > 0")
        need(count(self.microbatch) and self.microbatch >= 0, "microbatch", "microbatch", "an int >= 0")
        need(real(self.save_every_minutes) and self.save_every_minutes >= 0, "save_every_minutes",
             "--save-every-minutes", "a finite number >= 0 (0 = off)")
        need(count(self.save_every_steps) and self.save_every_steps >= 0, "save_every_steps",
             "--save-every-steps", "an int >= 0 (0 = off)")


CONFIG_CLASSES = {"data": DataConfig, "train": TrainConfig}   # check_workdir fills fields a saved config predates


# ----------------------------------------------------------------------------- step

# log-scale scalars: the prior's (widths, the assignment prior's weight and dof) and the
# descriptor skip's scale
PRIOR_LOG_PARAMS = ("log_sigma", "log_assignment_prior", "log_descriptor_skip")


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam; the prior's log-parameters (:data:`PRIOR_LOG_PARAMS`) get `sigma_lr_multiplier` x
    the learning rate, since Adam moves a log-parameter by ~lr per step and they would
    otherwise barely change."""
    if cfg.sigma_lr_multiplier == 1.0:
        return optax.adam(cfg.lr)

    def labels(variables):
        return jax.tree_util.tree_map_with_path(
            lambda path, _: "sigma" if any(getattr(k, "key", None) in PRIOR_LOG_PARAMS for k in path) else "rest",
            variables)

    return optax.multi_transform({"rest": optax.adam(cfg.lr), "sigma": optax.adam(cfg.lr * cfg.sigma_lr_multiplier)},
                                 labels)


def per_example_loss(log_P: jax.Array, tcfg: TrainConfig, batch: TrainingBatch) -> jax.Array:
    """[B] loss of each pair under ``tcfg.loss``."""
    p = batch.pairs
    if tcfg.loss == "projection":
        return losses.projection_loss(log_P, batch.dist, batch.gt_matches0, batch.gt_matches1, p.mask0, p.mask1,
                                      tcfg.projection_th, tcfg.projection_margin)
    if tcfg.loss == "matching":
        return losses.matching_loss(log_P, batch.gt_matches0, batch.gt_matches1, p.mask0, p.mask1)
    raise ValueError(f"TrainConfig.loss: expected 'projection' or 'matching', got {tcfg.loss!r}")


def loss_fn(variables, model_cfg: MatcherConfig, tcfg: TrainConfig, batch: TrainingBatch) -> jax.Array:
    log_P = forward(MatcherParams(variables, model_cfg), batch.pairs)
    return jnp.mean(per_example_loss(log_P, tcfg, batch))


def _chunk_size(local_batch: int, microbatch: int) -> int:
    return local_batch if microbatch <= 0 else math.gcd(local_batch, microbatch)


def _chunks(tree, size: int):
    """[b, ...] leaves -> [b // size, size, ...] (the scan axis first)."""
    return jax.tree.map(lambda x: x.reshape(x.shape[0] // size, size, *x.shape[1:]), tree)


def chunked_value_and_grad(variables, model_cfg: MatcherConfig, tcfg: TrainConfig, batch: TrainingBatch):
    """Mean loss and gradient over `batch`, computed `tcfg.microbatch` examples at a time."""
    size = _chunk_size(batch.gt_matches0.shape[0], tcfg.microbatch)
    grad_fn = jax.value_and_grad(loss_fn)
    if size == batch.gt_matches0.shape[0]:
        return grad_fn(variables, model_cfg, tcfg, batch)

    def body(carry, chunk):
        loss, grads = grad_fn(variables, model_cfg, tcfg, chunk)
        return (carry[0] + loss, jax.tree.map(jnp.add, carry[1], grads)), None

    chunks = _chunks(batch, size)
    count = batch.gt_matches0.shape[0] // size
    zero = (jnp.zeros((), jnp.float32), jax.tree.map(jnp.zeros_like, variables))
    (loss, grads), _ = jax.lax.scan(body, zero, chunks)
    return loss / count, jax.tree.map(lambda g: g / count, grads)


def make_train_step(model_cfg: MatcherConfig, tcfg: TrainConfig, tx, mesh: Mesh | None = None) -> Callable:
    """jit(state, batch) -> (state, loss): data parallel over `mesh` (default: all devices).

    Each device computes the gradient of its share of the batch (shard_map, in chunks of
    ``tcfg.microbatch``); the gradients are averaged over devices (pmean) and every device
    applies the same Adam update to its replica of the parameters."""
    mesh = device_mesh() if mesh is None else mesh

    def local_grads(variables, batch):
        loss, grads = chunked_value_and_grad(variables, model_cfg, tcfg, batch)
        return jax.lax.pmean(loss, "data"), jax.lax.pmean(grads, "data")

    # check_vma=False: the scan carry starts replicated and becomes device-varying
    sharded_grads = jax.shard_map(local_grads, mesh=mesh, in_specs=(P(), P("data")), out_specs=(P(), P()),
                                  check_vma=False)

    def step(state: TrainState, batch: TrainingBatch):
        loss, grads = sharded_grads(state.variables, batch)
        updates, opt_state = tx.update(grads, state.opt_state, state.variables)
        return TrainState(optax.apply_updates(state.variables, updates), opt_state, state.step + 1), loss

    return jax.jit(step, donate_argnums=0)


def make_eval_step(model_cfg: MatcherConfig, tcfg: TrainConfig) -> Callable:
    """jit(variables, batch) -> (per-example loss [B], matches0 [B, N]), in chunks of
    ``tcfg.microbatch`` examples (lax.map) like the train step."""

    def ev(variables, batch: TrainingBatch):
        log_P = forward(MatcherParams(variables, model_cfg), batch.pairs)
        m0, _, _, _ = extract_matches(log_P, batch.pairs.mask0, batch.pairs.mask1, model_cfg.match_threshold)
        return per_example_loss(log_P, tcfg, batch), m0

    def chunked(variables, batch: TrainingBatch):
        B = batch.gt_matches0.shape[0]
        size = _chunk_size(B, tcfg.microbatch)
        if size == B:
            return ev(variables, batch)
        per, m0 = jax.lax.map(lambda c: ev(variables, c), _chunks(batch, size))
        return per.reshape(B), m0.reshape(B, *m0.shape[2:])

    return jax.jit(chunked)


# ----------------------------------------------------------------------------- loop

VAL_DRAW = 7919  # the fixed prior-noise draw of validation (training draws depend on the epoch)


def evaluate_split(eval_step, variables, ds, tcfg: TrainConfig, n: int, mesh: Mesh, draw: int | None = VAL_DRAW) -> dict:
    """Mean loss and P/R/F1 (at the model's threshold) over a dataset; `draw` picks the
    prior-noise draw of datasets built with ``prior_noise`` (others use their own prior)."""
    if len(ds) == 0:
        return {"loss": float("nan"), "precision": 0.0, "recall": 0.0, "f1": 0.0, "pairs": 0}
    total, count, counts = 0.0, 0, MatchCounts(0, 0, 0)
    bs = max(tcfg.batch_size // mesh.size * mesh.size, mesh.size)
    for b in iterate_batches(ds.example, len(ds), bs, n, shuffle=False, drop_last=False, draw=draw):
        real = len(b.gt_matches0)
        if real % mesh.size:  # pad the last batch to the device count (repeats, not counted)
            reps = mesh.size - real % mesh.size
            b = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], reps, 0)]), b)
        # every process builds the whole (small) batch, feeds its slice and gathers the outputs
        per, m0 = eval_step(variables, shard(process_slice(b), mesh, True))
        per, m0 = gather(per)[:real], gather(m0)[:real]
        total += float(per.sum())
        count += real
        for k in range(real):
            counts = counts + match_counts(m0[k], b.gt_matches0[k], b.pairs.mask0[k])
    return {"loss": total / count, "precision": counts.precision, "recall": counts.recall, "f1": counts.f1,
            "pairs": count}


def mutual_nn_split(ds, n: int) -> dict:
    """Mutual-nearest-neighbour descriptor matching on the same keypoints (the baseline)."""

    counts = MatchCounts(0, 0, 0)
    for k in range(len(ds)):
        ex = ds.example(k, n)
        m0 = mutual_nearest_neighbour(ex.pair.desc0, ex.pair.desc1, ex.pair.mask0, ex.pair.mask1)
        counts = counts + match_counts(m0, ex.gt_matches0, ex.pair.mask0)
    return {"precision": counts.precision, "recall": counts.recall, "f1": counts.f1, "pairs": len(ds)}


def _initial_params(path: str, requested: MatcherConfig, log) -> tuple[MatcherParams, MatcherConfig]:
    """Weights to start from (--init). The checkpoint's architecture wins over the model flags;
    a no-prior model (e.g. imported SuperGlue) is switched to the requested prior mode."""
    try:
        params = checkpoint.load(path)
    except ValueError as e:
        raise TrainingError(f"--init: {e}") from e
    params = params.with_compute_dtype(requested.compute_dtype)  # a run setting, not architecture
    if not params.config.uses_prior and requested.uses_prior:
        params = with_prior(params, requested.attention, requested.sigma_init)
        log(f"--init: {path} has no prior; switched to attention={requested.attention!r} for fine-tuning")
    if requested.assignment_prior and not params.config.assignment_prior:
        params = with_assignment_prior(params, requested.assignment_prior_weight_init,
                                       requested.assignment_prior_dof_init)
        log(f"--init: {path} has no assignment prior; added it (weight {requested.assignment_prior_weight_init:g}, "
            f"dof {requested.assignment_prior_dof_init:g}) for fine-tuning")
    if requested.descriptor_skip and not params.config.descriptor_skip:
        params = with_descriptor_skip(params, requested.descriptor_skip_init)
        log(f"--init: {path} has no descriptor skip; added it (scale {requested.descriptor_skip_init:g}) for fine-tuning")
    if params.config.descriptor_dim != requested.descriptor_dim:
        # e.g. an ORB model started from a SIFT one: all but the descriptor input projection carry over
        old_dim = params.config.descriptor_dim
        params, fresh = with_descriptor_dim(params, requested.descriptor_dim)
        log(f"--init: {path} takes {old_dim}-dim descriptors, the extractor gives {requested.descriptor_dim}: "
            f"every other weight is reused; initialised fresh: {', '.join(fresh) or 'none'}"
            + ("; the descriptor input projection is dropped" if old_dim != params.config.model_dim
               and requested.descriptor_dim == params.config.model_dim else ""))
    if params.config != requested:
        log(f"--init: using the architecture of {path}: {params.config}")
    return params, params.config


@contextlib.contextmanager
def _graceful_stop(log, workdir: Path):
    """While inside: the first Ctrl-C / SIGTERM sets ``stop["flag"]`` (the loop finishes its
    step, saves and exits cleanly); a second one leaves at once (every checkpoint on disk is
    complete). Handlers are installed only in the main thread and restored on exit."""
    stop = {"flag": False}

    def on_signal(signum, frame):
        name = signal.Signals(signum).name
        if stop["flag"]:
            log(f"{name} again: aborting without saving; the last saved state is in {workdir / 'state'}")
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(128 + signum)
        stop["flag"] = True
        log(f"{name}: saving the current state, then stopping (Ctrl-C again to abort)")

    handled = (signal.SIGINT, signal.SIGTERM)
    old_handlers = {sig: signal.signal(sig, on_signal) for sig in handled} if _main_thread() else {}
    try:
        yield stop
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)


def _test_split(eval_step, variables, ds, tcfg: TrainConfig, n: int, mesh: Mesh, log) -> dict:
    """The best model and mutual NN on the test split (logged)."""
    test = {"model": evaluate_split(eval_step, shard(variables, mesh, False), ds, tcfg, n, mesh),
            "mutual_nn": mutual_nn_split(ds, n)}
    m, b = test["model"], test["mutual_nn"]
    log(f"test split ({m['pairs']} pairs): model P {m['precision']:.3f} R {m['recall']:.3f} F1 {m['f1']:.3f} | "
        f"mutual NN P {b['precision']:.3f} R {b['recall']:.3f} F1 {b['f1']:.3f}")
    return test


def _load_splits(dcfg: DataConfig, tcfg: TrainConfig, mesh: Mesh, main: bool, log):
    """(splits, validation subset). Process 0 renders / mines first; the others then read its
    caches (or build their own). A dataset that yields no run is a TrainingError."""
    if not main:
        barrier("jaxglue-data")
    try:
        splits = build_splits(dcfg, log)
    except DataError as e:  # a run that cannot start: say why, as every other start failure
        raise TrainingError(str(e)) from e
    if main:
        barrier("jaxglue-data")
    val = splits["val"] if len(splits["val"]) else splits["train"]
    val = val.subset(min(tcfg.val_pairs, len(val)), tcfg.seed) if len(val) > tcfg.val_pairs else val
    log(f"pairs: {len(splits['train'])} train, {len(splits['val'])} val (using {len(val)}), "
        f"{len(splits['test'])} test; {mesh.size} device(s)"
        + (f" in {jax.process_count()} processes" if jax.process_count() > 1 else ""))
    return splits, val


def _start_state(mcfg: MatcherConfig, tcfg: TrainConfig, tx, init_params: MatcherParams | None, workdir: Path,
                 cfgs: dict, resume: bool, main: bool, log) -> tuple[TrainState, dict, bool]:
    """(state, meta, resume): a fresh state (from --init weights or a seeded init), or the saved
    one on --resume; writes config.json (the budget in force) and, for a new run, the step-0
    state, so that --resume works from the first moment."""
    variables = init_params.variables if init_params is not None else init_variables(mcfg, jax.random.PRNGKey(tcfg.seed))
    state = TrainState(variables, tx.init(variables), jnp.zeros((), jnp.int32))
    meta = {"epoch": 0, "batch_in_epoch": 0, "best_val": None, "bad_epochs": 0, "elapsed_s": 0.0}
    if main:
        workdir.mkdir(parents=True, exist_ok=True)
    if resume and not has_state(workdir):
        # killed after writing config.json, before the step-0 state was saved: nothing was lost
        log(f"--resume: {workdir} holds no saved state yet (stopped before its first save); starting at step 0")
        resume = False
    if resume:
        state, meta = load_state(workdir, state)
        log(f"resumed at step {int(state.step)}, epoch {meta['epoch']}, batch {meta['batch_in_epoch']}")
    if main:  # on resume check_workdir allowed only budget / save / dtype changes: record those in force
        checkpoint.write_atomic(workdir / "config.json", json.dumps(cfgs, indent=2))
        if not resume:
            save_state(workdir, to_host(state), meta)
    return state, meta, resume


def _save_epoch(workdir: Path, host_state: TrainState, params: MatcherParams, meta: dict, improved: bool,
                extra: dict) -> None:
    """best/ (when the validation loss improved), latest/ and state/ at an epoch end or a stop."""
    if improved:
        checkpoint.save(params, workdir / "best", extra=extra)
    checkpoint.save(params, workdir / "latest", extra=extra)
    save_state(workdir, host_state, meta)


def _log_epoch(workdir: Path | None, log, params: MatcherParams, v: dict, meta: dict, tcfg: TrainConfig, *,
               epoch: int, complete: bool, step: int, losses: list[float], seconds: float) -> None:
    """One log.jsonl row (workdir None: not this process's to write) and the epoch's log line."""
    sig = sigmas(params)
    row = {"epoch": epoch, "complete": complete, "step": step,
           "train_loss": float(np.mean(losses)) if losses else None,
           "val_loss": v["loss"], "val_precision": v["precision"], "val_recall": v["recall"],
           "val_f1": v["f1"], "sigma": None if sig is None else np.asarray(sig).round(5).tolist(),
           "epoch_s": round(seconds, 1), "elapsed_s": round(meta["elapsed_s"], 1),
           "pairs_per_s": round(len(losses) * tcfg.batch_size / max(seconds, 1e-9), 2)}
    if workdir is not None:
        append_log_row(workdir / "log.jsonl", row)
    log(f"epoch {epoch}: train {row['train_loss'] if row['train_loss'] is None else round(row['train_loss'], 4)} "
        f"val {v['loss']:.4f} P {v['precision']:.3f} R {v['recall']:.3f} F1 {v['f1']:.3f}"
        + ("" if sig is None else " sigma " + str([[float(f"{x:.3g}") for x in r] for r in np.asarray(sig)])))


def train(mcfg: MatcherConfig, dcfg: DataConfig, tcfg: TrainConfig, workdir: Path, resume: bool = False,
          init_from: str | None = None, progress: bool = True, log=print, retest: bool = False) -> dict:
    """Train; returns a summary (best validation loss, steps, times). Raises TrainingError.

    A resumed run with nothing left to train (its epochs done, early-stopped, or its step /
    time budget spent) keeps the test split it already has in test.json unless `retest`."""
    workdir = Path(workdir).absolute()  # orbax needs absolute paths
    init_params = None
    if init_from:
        init_params, mcfg = _initial_params(init_from, mcfg, log)
    cfgs = configs_json(mcfg, dcfg, tcfg)
    main = jax.process_index() == 0   # with several processes only process 0 writes and logs
    if not main:
        log, progress = (lambda *_: None), False
    check_workdir(workdir, cfgs, resume, CONFIG_CLASSES)
    barrier("jaxglue-workdir-checked")  # before process 0 writes config.json
    if mcfg.descriptor_dim != {"sift": 128, "orb": 256}[dcfg.extractor]:
        raise TrainingError(f"model descriptor_dim {mcfg.descriptor_dim} does not match the {dcfg.extractor} "
                            f"descriptors ({ {'sift': 128, 'orb': 256}[dcfg.extractor] })")
    mesh = device_mesh()
    if tcfg.batch_size % mesh.size:
        raise TrainingError(f"--batch-size {tcfg.batch_size} must be a multiple of the {mesh.size} devices")
    splits, val = _load_splits(dcfg, tcfg, mesh, main, log)
    log(describe_compute_dtype(mcfg.compute_dtype))
    tx = make_optimizer(tcfg)
    state, meta, resume = _start_state(mcfg, tcfg, tx, init_params, workdir, cfgs, resume, main, log)
    state = shard(to_host(state), mesh, False)
    best_variables = checkpoint.load(workdir / "best").variables if resume and (workdir / "best").is_dir() else None
    train_step = make_train_step(mcfg, tcfg, tx, mesh)
    eval_step = make_eval_step(mcfg, tcfg)

    t_start = time.perf_counter() - meta["elapsed_s"]
    steps_per_epoch = len(splits["train"]) // tcfg.batch_size
    if steps_per_epoch == 0:
        raise TrainingError(f"only {len(splits['train'])} training pairs: fewer than --batch-size {tcfg.batch_size}")
    reason = "epochs"
    step = int(to_host(state.step))
    first_step = step
    early_stopped = resume and meta["bad_epochs"] >= tcfg.patience   # a finished run: no more epochs
    if early_stopped:
        reason = f"early stop ({tcfg.patience} epochs without validation improvement)"
    last_save = {"t": time.perf_counter(), "step": step}

    def save_due() -> bool:
        by_steps = tcfg.save_every_steps > 0 and step - last_save["step"] >= tcfg.save_every_steps
        by_time = tcfg.save_every_minutes > 0 and time.perf_counter() - last_save["t"] >= 60 * tcfg.save_every_minutes
        return by_steps or by_time

    def save_periodic() -> None:
        meta["elapsed_s"] = time.perf_counter() - t_start
        if main:
            save_state(workdir, to_host(state), meta)
        last_save.update(t=time.perf_counter(), step=step)

    with _graceful_stop(log, workdir) as stop:
        from tqdm import tqdm

        while meta["epoch"] < tcfg.epochs and not early_stopped:
            epoch = meta["epoch"]
            it = iterate_batches(splits["train"].example, len(splits["train"]), tcfg.batch_size, dcfg.keypoints,
                                 shuffle=True, seed=tcfg.seed * 100003 + epoch,
                                 part=(jax.process_index(), jax.process_count()), draw=epoch,
                                 start=meta["batch_in_epoch"])
            bar = tqdm(total=steps_per_epoch, initial=meta["batch_in_epoch"], desc=f"epoch {epoch}",
                       disable=not progress, dynamic_ncols=True)
            losses_epoch, t_epoch = [], time.perf_counter()
            for k, batch in enumerate(it, start=meta["batch_in_epoch"]):
                # stop checks come before the step: --max-steps N trains exactly N steps in all,
                # and resuming a finished run trains none
                out_of_time = tcfg.max_minutes is not None and time.perf_counter() - t_start > 60 * tcfg.max_minutes
                out_of_steps = tcfg.max_steps is not None and step >= tcfg.max_steps
                if any_process(stop["flag"] or out_of_time or out_of_steps):
                    stop["flag"] = any_process(stop["flag"])
                    out_of_time = any_process(out_of_time)
                    reason = "interrupt" if stop["flag"] else ("time budget" if out_of_time else "max steps")
                    break
                t0 = time.perf_counter()
                state, loss = train_step(state, shard(batch, mesh, True))
                loss = float(to_host(loss))
                step += 1
                if not math.isfinite(loss):
                    raise TrainingError(f"loss is {loss} at step {step} (epoch {epoch}, batch {k}); "
                                        f"stopped; the last good checkpoint is {workdir / 'state'}")
                losses_epoch.append(loss)
                meta["batch_in_epoch"] = k + 1
                bar.set_postfix(loss=f"{loss:.3f}", pairs_s=f"{tcfg.batch_size / (time.perf_counter() - t0):.1f}")
                bar.update(1)
                if meta["batch_in_epoch"] < steps_per_epoch and any_process(save_due()):
                    save_periodic()
            else:  # the epoch's batches ran out; with a stop pending, say why at its end
                if stop["flag"] or (tcfg.max_steps is not None and step >= tcfg.max_steps):
                    reason = "interrupt" if stop["flag"] else "max steps"
            bar.close()
            epoch_done = meta["batch_in_epoch"] >= steps_per_epoch
            if epoch_done:
                meta["epoch"], meta["batch_in_epoch"] = epoch + 1, 0
            if not losses_epoch and not epoch_done and meta["best_val"] is not None:
                break  # stopped before any step of this call: everything is saved already
            # validation + checkpoints at every epoch end and whenever the run stops
            v = evaluate_split(eval_step, state.variables, val, tcfg, dcfg.keypoints, mesh)
            host_state = to_host(state)   # every process (a gather); only process 0 writes
            params = MatcherParams(host_state.variables, mcfg)
            improved = meta["best_val"] is None or v["loss"] < meta["best_val"]
            if epoch_done:
                meta["bad_epochs"] = 0 if improved else meta["bad_epochs"] + 1
            if improved:
                meta["best_val"] = v["loss"]
                best_variables = params.variables
            meta["elapsed_s"] = time.perf_counter() - t_start
            if main:
                _save_epoch(workdir, host_state, params, meta, improved, {"step": step, "val": v, "configs": cfgs})
            last_save.update(t=time.perf_counter(), step=step)
            _log_epoch(workdir if main else None, log, params, v, meta, tcfg, epoch=epoch, complete=epoch_done,
                       step=step, losses=losses_epoch, seconds=time.perf_counter() - t_epoch)
            if reason != "epochs":
                break
            if meta["bad_epochs"] >= tcfg.patience:
                reason = f"early stop ({tcfg.patience} epochs without validation improvement)"
                break
    if main:
        viz.plot_curves(read_log(workdir / "log.jsonl") if (workdir / "log.jsonl").is_file() else [],
                        workdir / "curves.png", mcfg.match_threshold)
    test = None
    have_test = (workdir / "test.json").is_file()
    if step == first_step and have_test and not retest:
        # a resumed run with nothing left to train: its best model and test split are unchanged
        test = json.loads((workdir / "test.json").read_text())
        log(f"the run is finished ({reason}) and has nothing left to train; its test split is in "
            f"{workdir / 'test.json'} (--retest runs it again)")
    elif reason == "interrupt" and len(splits["test"]):
        # a scheduler's SIGTERM leaves seconds, not the minutes a test split takes; the test
        # split of a stopped run would also describe a model that is still training
        log("test split skipped (interrupted); it runs when the run finishes, e.g. after --resume")
    elif len(splits["test"]) and best_variables is not None:
        test = _test_split(eval_step, best_variables, splits["test"], tcfg, dcfg.keypoints, mesh, log)
        if main:
            checkpoint.write_atomic(workdir / "test.json", json.dumps(test, indent=2))
    summary = {"stopped": reason, "test": test, "steps": int(to_host(state.step)), "epochs": meta["epoch"], "best_val_loss": meta["best_val"],
               "elapsed_s": round(time.perf_counter() - t_start, 1), "workdir": str(workdir)}
    log(f"done ({reason}): {summary['steps']} steps, best val loss {meta['best_val']}; best model in {workdir / 'best'}")
    return summary


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
