"""Training end to end on a tiny synthetic set: files, resume exactness, determinism,
data parallelism on 2 fake CPU devices, and bad input (signals and kills: test_faults.py)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import jaxglue
from conftest import REPO, tiny_data_cfg, tiny_model
from jaxglue.model import MatcherConfig
from jaxglue.training import DataConfig, TrainConfig, TrainingError, train

MODEL = tiny_model()
data_cfg = tiny_data_cfg


def run(tmp_path, cache, name, steps, resume=False, **kw):
    tcfg = TrainConfig(batch_size=2, max_steps=steps, val_pairs=4, **kw)
    return train(MODEL, data_cfg(cache), tcfg, tmp_path / name, resume=resume, progress=False, log=lambda *_: None)


def weights(path):
    return jax.tree.leaves(jaxglue.load(path).variables)


def test_run_writes_checkpoints_logs_and_plot(tmp_path, cache):
    summary = run(tmp_path, cache, "a", 3)
    wd = tmp_path / "a"
    for name in ("config.json", "state/meta.json", "latest/jaxglue.json", "best/jaxglue.json", "log.jsonl", "curves.png"):
        assert (wd / name).is_file(), name
    assert summary["steps"] == 3 and summary["stopped"] == "max steps"
    row = json.loads((wd / "log.jsonl").read_text().splitlines()[-1])
    for key in ("train_loss", "val_loss", "val_precision", "val_recall", "val_f1", "sigma", "epoch_s", "pairs_per_s"):
        assert key in row
    assert np.array(row["sigma"]).shape == (1, 2)
    params = jaxglue.load(wd / "best")
    assert params.config == MODEL
    assert not [p for p in wd.iterdir() if p.name.startswith(".")]  # no temporary leftovers


@pytest.mark.slow  # ~16 s (a whole tiny training run); python -m pytest -m slow
def test_relative_workdir(tmp_path, cache, monkeypatch):
    """`python train.py` uses a relative default workdir (runs/...); orbax needs absolute paths."""
    monkeypatch.chdir(tmp_path)
    tcfg = TrainConfig(batch_size=2, max_steps=1, val_pairs=4)
    train(MODEL, data_cfg(cache), tcfg, "runs/rel", progress=False, log=lambda *_: None)
    assert (tmp_path / "runs" / "rel" / "state" / "meta.json").is_file()
    train(MODEL, data_cfg(cache), dataclasses.replace(tcfg, max_steps=2), "runs/rel", resume=True,
          progress=False, log=lambda *_: None)
    assert json.loads((tmp_path / "runs" / "rel" / "log.jsonl").read_text().splitlines()[-1])["step"] == 2
    # config.json holds the budget of the latest session, not the first one's
    assert json.loads((tmp_path / "runs" / "rel" / "config.json").read_text())["train"]["max_steps"] == 2


def test_resume_continues_exactly_and_runs_are_deterministic(tmp_path, cache):
    run(tmp_path, cache, "straight", 6)
    run(tmp_path, cache, "split", 3)
    run(tmp_path, cache, "split", 6, resume=True)
    for a, b in zip(weights(tmp_path / "straight" / "latest"), weights(tmp_path / "split" / "latest")):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    run(tmp_path, cache, "again", 6)
    for a, b in zip(weights(tmp_path / "straight" / "latest"), weights(tmp_path / "again" / "latest")):
        np.testing.assert_array_equal(a, b)


def test_bad_input(tmp_path, cache):
    with pytest.raises(ValueError, match="unknown dataset 'imagenet'"):
        DataConfig(dataset="imagenet")
    with pytest.raises(TrainingError, match="--data-root: give one folder per non-synthetic dataset"):
        train(MODEL, DataConfig(dataset="eth3d"), TrainConfig(), tmp_path / "x", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrainingError, match="no sequence folders found"):
        train(MODEL, DataConfig(dataset="eth3d", data_root=str(tmp_path / "empty")), TrainConfig(),
              tmp_path / "x", progress=False, log=lambda *_: None)
    run(tmp_path, cache, "exists", 1)
    with pytest.raises(TrainingError, match="already holds a run; pass --resume"):
        run(tmp_path, cache, "exists", 1)
    with pytest.raises(TrainingError, match=r"trained with other train settings \(lr\)"):
        run(tmp_path, cache, "exists", 2, resume=True, lr=1e-3)
    # the product dtype is how a run computes, not what it trains: a resume may change it
    from jaxglue.training import CONFIG_CLASSES, check_workdir

    saved = json.loads((tmp_path / "exists" / "config.json").read_text())
    check_workdir(tmp_path / "exists", {**saved, "model": {**saved["model"], "compute_dtype": "bfloat16"}}, True,
                  CONFIG_CLASSES)
    with pytest.raises(TrainingError, match=r"trained with other model settings \(layers\)"):
        check_workdir(tmp_path / "exists", {**saved, "model": {**saved["model"], "layers": 5}}, True, CONFIG_CLASSES)
    # a run written before a data field existed resumes when the field keeps its default ...
    old = {**saved, "data": {k: v for k, v in saved["data"].items() if k != "prior_dropout"}}
    (tmp_path / "exists" / "config.json").write_text(json.dumps(old))
    check_workdir(tmp_path / "exists", saved, True, CONFIG_CLASSES)
    with pytest.raises(TrainingError, match=r"trained with other data settings \(prior_dropout\)"):
        check_workdir(tmp_path / "exists", {**saved, "data": {**saved["data"], "prior_dropout": 0.25}}, True,
                      CONFIG_CLASSES)
    for bad in (1.0, -0.1, True):
        with pytest.raises(ValueError, match="--prior-dropout"):
            DataConfig(prior_dropout=bad)
    with pytest.raises(ValueError, match="--epipolar-labels"):
        DataConfig(epipolar_labels="yes")
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="--synthetic-max-pairs"):
            DataConfig(synthetic_max_pairs=bad)
    with pytest.raises(ValueError, match="synthetic_random_camera"):
        DataConfig(synthetic_random_camera=1)
    with pytest.raises(ValueError, match="--synthetic-max-pairs.*does not include"):
        DataConfig(dataset="tum", synthetic_max_pairs=50)
    with pytest.raises(ValueError, match="--texture-dir.*does not include"):   # not silently unused
        DataConfig(dataset="tum,eth3d", synthetic_texture_dir="cache/photos")
    with pytest.raises(TrainingError, match="holds no run"):
        run(tmp_path, cache, "nothing", 1, resume=True)


def test_nan_loss_stops_naming_the_step(tmp_path, cache):
    with pytest.raises(TrainingError, match=r"loss is (nan|inf) at step \d+ \(epoch 0, batch \d+\)"):
        run(tmp_path, cache, "nan", 20, lr=1e30)
    # nothing written from a bad state: the state on disk is the step-0 one saved at the start
    assert json.loads((tmp_path / "nan" / "state" / "meta.json").read_text())["batch_in_epoch"] == 0
    assert not (tmp_path / "nan" / "latest").exists()


TWO_DEVICES = textwrap.dedent("""
    import os, sys, json
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax, numpy as np
    sys.path.insert(0, {tests!r})
    from jaxglue.model import MatcherConfig, init_variables
    from jaxglue.training import TrainConfig, TrainState, make_optimizer, make_train_step, device_mesh, shard
    from jaxglue.training import build_splits, DataConfig
    from jaxglue.data.pairs import iterate_batches
    assert jax.device_count() == 2, jax.devices()
    mcfg = MatcherConfig(descriptor_dim=128, model_dim=32, layers=1, sinkhorn_iterations=10)
    tcfg = TrainConfig(batch_size=4)
    splits = build_splits(DataConfig(cache_dir={cache!r}, keypoints=64, synthetic_sequences=3,
                                     synthetic_duration_s=1.0, max_pairs=12), log=lambda *_: None)
    batch = next(iterate_batches(splits["train"].example, len(splits["train"]), 4, 64, shuffle=False))
    import optax
    tx = optax.sgd(1e-3)  # plain SGD: Adam's first step (~lr * sign(g)) would amplify rounding
    out = []
    for devices in (jax.devices()[:1], jax.devices()):
        mesh = device_mesh(devices)
        v = init_variables(mcfg, jax.random.PRNGKey(0))
        state = shard(TrainState(v, tx.init(v), np.zeros((), np.int32)), mesh, False)
        step = make_train_step(mcfg, tcfg, tx, mesh)
        b = shard(batch, mesh, True)
        assert len(b.pairs.kpts0.sharding.device_set) == len(devices)
        state, loss = step(state, b)
        out.append((float(loss), [np.asarray(x) for x in jax.tree.leaves(state.variables)]))
    (l1, w1), (l2, w2) = out
    assert abs(l1 - l2) <= 2 * np.spacing(np.float32(l1)), (l1, l2)  # float32 rounding: 2 ulps
    err = max(float(np.abs(a - b).max()) for a, b in zip(w1, w2))
    assert err < 2.5e-7, err  # two float32 ulps at 1: the two reductions round differently
    from jaxglue.training import TrainingError, train
    try:
        train(mcfg, DataConfig(cache_dir={cache!r}), TrainConfig(batch_size=3), {wd!r}, progress=False)
        raise SystemExit("batch size 3 on 2 devices was accepted")
    except TrainingError as e:
        assert "must be a multiple of the 2 devices" in str(e), e
    print("OK", l1, l2, err)
""")


@pytest.mark.slow  # ~24 s (a subprocess with two CPU devices)
def test_two_device_step_equals_one_device_step(cache, tmp_path):
    script = TWO_DEVICES.format(tests=str(REPO / "tests"), cache=str(cache), wd=str(tmp_path / "bs"))
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr[-3000:]


def test_cli_reports_bad_dataset():
    r = subprocess.run([sys.executable, str(REPO / "train.py"), "--dataset", "imagenet"], capture_output=True,
                       text=True, timeout=120, cwd=REPO)
    assert r.returncode == 2 and "unknown dataset 'imagenet'" in r.stderr


@pytest.mark.slow  # ~50 s (two training runs, the second from the first's weights); python -m pytest -m slow
def test_init_from_checkpoint_switches_on_the_prior(tmp_path, cache):
    plain = MatcherConfig(descriptor_dim=128, model_dim=32, layers=1, heads=4, attention="none",
                          sinkhorn_iterations=10)
    src = jaxglue.save(jaxglue.init(plain, 3), tmp_path / "plain")
    tcfg = TrainConfig(batch_size=2, max_steps=2, val_pairs=4)
    train(MODEL, data_cfg(cache), tcfg, tmp_path / "tuned", init_from=str(src), progress=False, log=lambda *_: None)
    tuned = jaxglue.load(tmp_path / "tuned" / "latest")
    assert tuned.config.attention == "probabilistic" and tuned.config.heads == 4
    # a model without the assignment prior gains it when the run asks for it
    ap = dataclasses.replace(MODEL, assignment_prior=True)
    train(ap, data_cfg(cache), tcfg, tmp_path / "ap", init_from=str(tmp_path / "tuned" / "latest"), progress=False,
          log=lambda *_: None)
    with_ap = jaxglue.load(tmp_path / "ap" / "latest")
    assert with_ap.config.assignment_prior and "log_assignment_prior" in with_ap.variables["params"]
    # and one without the descriptor skip gains that (the scale trains at the prior's rate)
    skip = dataclasses.replace(ap, descriptor_skip=True, descriptor_skip_init=5.0)
    train(skip, data_cfg(cache), tcfg, tmp_path / "skip", init_from=str(tmp_path / "ap" / "latest"), progress=False,
          log=lambda *_: None)
    with_skip = jaxglue.load(tmp_path / "skip" / "latest")
    assert with_skip.config.descriptor_skip and with_skip.config.assignment_prior
    a = float(np.exp(with_skip.variables["params"]["log_descriptor_skip"]))
    assert np.isfinite(a) and a != pytest.approx(5.0, rel=1e-6)
    with pytest.raises(TrainingError, match="--init: path: no checkpoint folder"):
        train(MODEL, data_cfg(cache), tcfg, tmp_path / "bad", init_from=str(tmp_path / "nope"), progress=False)


TWO_PROCESSES = textwrap.dedent("""
    import sys, json
    import jax, numpy as np, optax
    pid = int(sys.argv[1])
    jax.distributed.initialize("localhost:{port}", num_processes=2, process_id=pid)
    from jaxglue.model import MatcherConfig, init_variables
    from jaxglue.training import (DataConfig, TrainConfig, TrainState, build_splits, device_mesh, make_train_step,
                                  process_slice, shard, to_host, train)
    from jaxglue.data.pairs import iterate_batches
    assert jax.process_count() == 2 and jax.device_count() == 2 and jax.local_device_count() == 1
    mcfg = MatcherConfig(descriptor_dim=128, model_dim=32, layers=1, sinkhorn_iterations=10)
    dcfg = DataConfig(cache_dir={cache!r}, keypoints=64, synthetic_sequences=3, synthetic_duration_s=1.0, max_pairs=12)
    splits = build_splits(dcfg, log=lambda *_: None)
    batch = next(iterate_batches(splits["train"].example, len(splits["train"]), 4, 64, shuffle=False))
    tx = optax.sgd(1e-3)
    v = init_variables(mcfg, jax.random.PRNGKey(0))
    mesh = device_mesh()
    state = shard(TrainState(v, tx.init(v), np.zeros((), np.int32)), mesh, False)
    state, loss = make_train_step(mcfg, TrainConfig(batch_size=4), tx)(state, shard(process_slice(batch), mesh, True))
    if pid == 0:
        np.savez({out!r}, loss=float(to_host(loss)), *[np.asarray(x) for x in jax.tree.leaves(to_host(state.variables))])
    train(mcfg, dcfg, TrainConfig(batch_size=2, max_steps=3, val_pairs=4), {wd!r}, progress=False,
          log=lambda *_: None)
    print("OK", pid)
""")


@pytest.mark.slow  # ~2 min on 2 cores (two jax.distributed processes); python -m pytest -m slow
def test_two_processes_match_one_process(cache, tmp_path):
    """Multi-host data parallelism, on one machine: 2 processes x 1 CPU device (gloo collectives)."""
    import socket

    import optax

    from jaxglue.data.pairs import iterate_batches
    from jaxglue.model import init_variables
    from jaxglue.training import TrainState, build_splits, device_mesh, make_train_step, shard

    # the reference: one process, one device, same batch and SGD step
    splits = build_splits(data_cfg(cache), log=lambda *_: None)   # also fills the cache for the workers
    batch = next(iterate_batches(splits["train"].example, len(splits["train"]), 4, 64, shuffle=False))
    tx = optax.sgd(1e-3)
    v = init_variables(MODEL, jax.random.PRNGKey(0))
    mesh = device_mesh(jax.devices()[:1])
    state = shard(TrainState(v, tx.init(v), np.zeros((), np.int32)), mesh, False)
    state, loss = make_train_step(MODEL, TrainConfig(batch_size=4), tx, mesh)(state, shard(batch, mesh, True))
    ref = [np.asarray(x) for x in jax.tree.leaves(state.variables)]

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    script = TWO_PROCESSES.format(port=port, cache=str(cache), out=str(tmp_path / "step.npz"), wd=str(tmp_path / "mh"))
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": ""}
    procs = [subprocess.Popen([sys.executable, "-c", script, str(i)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, env=env) for i in range(2)]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    for p, o in zip(procs, outs):
        assert p.returncode == 0 and "OK" in o, o[-3000:]
    got = np.load(tmp_path / "step.npz")
    assert abs(float(got["loss"]) - float(loss)) <= 2 * np.spacing(np.float32(loss))  # 2 float32 ulps
    err = max(float(np.abs(got[f"arr_{k}"] - r).max()) for k, r in enumerate(ref))
    assert err < 1e-6, err
    # the 2-process train() run wrote one consistent run folder (process 0 only) ...
    wd = tmp_path / "mh"
    for name in ("config.json", "state/meta.json", "latest/jaxglue.json", "best/jaxglue.json", "log.jsonl"):
        assert (wd / name).is_file(), name
    rows = [json.loads(x) for x in (wd / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["step"] == 3
    # ... with the losses of the same run in one process on one device
    run(tmp_path, cache, "single", 3)
    single = json.loads((tmp_path / "single" / "log.jsonl").read_text().splitlines()[0])
    np.testing.assert_allclose(rows[0]["train_loss"], single["train_loss"], rtol=1e-4)
    np.testing.assert_allclose(rows[0]["val_loss"], single["val_loss"], rtol=1e-4)


@pytest.mark.slow  # ~25 s (whole-batch and chunked gradients compiled); python -m pytest -m slow
def test_chunked_gradient_equals_whole_batch_gradient(cache):
    """TrainConfig.microbatch changes the schedule, not the numbers."""
    from jaxglue.data.pairs import iterate_batches
    from jaxglue.model import init_variables
    from jaxglue.training import build_splits, chunked_value_and_grad

    splits = build_splits(data_cfg(cache), log=lambda *_: None)
    batch = next(iterate_batches(splits["train"].example, len(splits["train"]), 4, 64, shuffle=False))
    v = init_variables(MODEL, jax.random.PRNGKey(1))
    grads = jax.jit(chunked_value_and_grad, static_argnums=(1, 2))
    ref_loss, ref = grads(v, MODEL, TrainConfig(microbatch=0), batch)
    for mb in (2, 3):  # 3 does not divide 4: chunks of gcd(4, 3) = 1
        loss, g = grads(v, MODEL, TrainConfig(microbatch=mb), batch)
        np.testing.assert_allclose(float(loss), float(ref_loss), rtol=1e-5)
        top = max(float(np.abs(b).max()) for b in jax.tree.leaves(ref))
        for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(ref)):
            # float32 summation order only; some leaves (key biases) have an exactly-zero gradient
            scale = max(float(np.abs(b).max()), 1e-3 * top)
            assert float(np.abs(a - b).max()) <= 1e-4 * scale


def test_resuming_a_finished_run_keeps_its_test_split_unless_asked(tmp_path, cache):
    """A run with nothing left to train (here: its step budget spent) is not evaluated on the
    test split again at every --resume; retest=True (train.py --retest) does it."""
    import os

    wd = tmp_path / "fin"
    run(tmp_path, cache, "fin", 2)
    assert (wd / "test.json").is_file()
    first = (wd / "test.json").read_text()
    os.utime(wd / "test.json", (0, 0))
    lines = []
    tcfg = TrainConfig(batch_size=2, max_steps=2, val_pairs=4)
    summary = train(MODEL, data_cfg(cache), tcfg, wd, resume=True, progress=False, log=lines.append)
    assert any("has nothing left to train" in x and "--retest" in x for x in lines), lines
    assert not any(x.startswith("test split (") for x in lines), lines
    assert (wd / "test.json").stat().st_mtime == 0 and summary["test"] == json.loads(first)
    lines.clear()
    train(MODEL, data_cfg(cache), tcfg, wd, resume=True, progress=False, log=lines.append, retest=True)
    assert any(x.startswith("test split (") for x in lines) and (wd / "test.json").stat().st_mtime > 0
    assert json.loads((wd / "test.json").read_text()) == json.loads(first)   # same model, same numbers
