"""Nothing lost, nothing silent: checkpoint saving never destroys what is not a checkpoint,
interrupted saves are repaired, corrupted or malformed checkpoints are refused, and a training
run survives SIGKILL / SIGTERM / double Ctrl-C at any moment and resumes exactly."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import pytest

import jaxglue
from conftest import REPO, tiny_data_cfg, tiny_model
from jaxglue import checkpoint
from jaxglue.model import MatcherConfig
from jaxglue.training import TrainConfig, TrainingError, train

SMALL = MatcherConfig(descriptor_dim=16, model_dim=16, layers=1, sinkhorn_iterations=5)
DEAD_PID = 2 ** 22 + 12345  # above Linux's default pid_max: never a running process


def small(seed=0):
    return jaxglue.init(SMALL, seed)


def leaves(params):
    return [np.asarray(x) for x in jax.tree.leaves(params.variables)]


# ----------------------------------------------------------------------------- save / load

def test_save_refuses_a_folder_that_is_not_a_checkpoint(tmp_path):
    target = tmp_path / "photos"
    target.mkdir()
    (target / "holiday.jpg").write_bytes(b"not yours to delete")
    with pytest.raises(ValueError, match=r"not a jaxglue checkpoint .*holiday\.jpg.*nothing was written"):
        jaxglue.save(small(), target)
    assert (target / "holiday.jpg").read_bytes() == b"not yours to delete"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]  # no temporary left behind


def test_save_refuses_a_file_and_a_checkpoint_with_foreign_files(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("keep me")
    with pytest.raises(ValueError, match="is not a jaxglue checkpoint folder"):
        jaxglue.save(small(), f)
    assert f.read_text() == "keep me"
    ck = jaxglue.save(small(), tmp_path / "model")
    (ck / "README.md").write_text("my notes")
    with pytest.raises(ValueError, match=r"also holds README\.md"):
        jaxglue.save(small(1), ck)
    assert (ck / "README.md").read_text() == "my notes"
    # a checkpoint with only its own files, and an empty folder, are replaced / filled
    (ck / "README.md").unlink()
    jaxglue.save(small(1), ck)
    for a, b in zip(leaves(jaxglue.load(ck)), leaves(small(1))):
        np.testing.assert_array_equal(a, b)
    (tmp_path / "empty").mkdir()
    jaxglue.save(small(), tmp_path / "empty")
    jaxglue.load(tmp_path / "empty")


def test_a_kill_between_the_two_renames_is_recovered(tmp_path):
    ck = jaxglue.save(small(3), tmp_path / "m")
    # what a kill between os.replace(final, old) and os.replace(tmp, final) leaves
    old = tmp_path / f".m.old-{DEAD_PID}"
    os.replace(ck, old)
    tmp = tmp_path / f".m.tmp-{DEAD_PID}-abcd"
    tmp.mkdir()
    (tmp / "partial").write_text("half a checkpoint")
    loaded = jaxglue.load(ck)  # moves the complete previous version back
    for a, b in zip(leaves(loaded), leaves(small(3))):
        np.testing.assert_array_equal(a, b)
    jaxglue.save(small(4), ck)  # and the dead writer's temporary folder is cleaned up
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_a_live_writers_temporary_is_left_alone(tmp_path):
    ck = jaxglue.save(small(), tmp_path / "m")
    busy = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        tmp = tmp_path / f".m.tmp-{busy.pid}-xyz"
        tmp.mkdir()
        jaxglue.save(small(1), ck)
        assert tmp.is_dir()
    finally:
        busy.kill()
        busy.wait()


def test_corrupted_arrays_are_detected(tmp_path):
    ck = jaxglue.save(small(), tmp_path / "m")
    meta = json.loads((ck / "jaxglue.json").read_text())
    assert len(meta["checksums"]) == len(jax.tree.leaves(small().variables))
    name = sorted(meta["checksums"])[0]
    meta["checksums"][name] = "0" * 64  # as if the bytes on disk had changed after saving
    (ck / "jaxglue.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=f"corrupted .*first: {name}"):
        jaxglue.load(ck)
    # flipped bytes in the array files: an error either from orbax's decoder or the checksum
    ck2 = jaxglue.save(small(), tmp_path / "m2")
    data = sorted((p for p in (ck2 / "variables").rglob("*") if p.is_file() and p.stat().st_size > 1000),
                  key=lambda p: -p.stat().st_size)[0]
    raw = bytearray(data.read_bytes())
    for k in range(len(raw) // 3, len(raw) // 3 + 64):
        raw[k] ^= 0xFF
    data.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="path: "):
        jaxglue.load(ck2)


@pytest.mark.parametrize("edit, message", [
    (lambda m: [m], "holds a JSON list"),
    (lambda m: {k: v for k, v in m.items() if k != "model"}, 'no "model" object'),
    (lambda m: {**m, "model": {k: v for k, v in m["model"].items() if k != "sinkhorn_iterations"}},
     r"missing fields \['sinkhorn_iterations'\]"),
    (lambda m: {**m, "model": {**m["model"], "layers": "2"}}, r"MatcherConfig.layers: expected int, got '2'"),
    (lambda m: {**m, "model": {**m["model"], "match_threshold": None}}, "match_threshold: expected float"),
    (lambda m: {**m, "model": {**m["model"], "keypoint_encoder": 1}}, "keypoint_encoder: expected bool"),
    (lambda m: {**m, "format": 7}, "format 7"),
])
def test_malformed_metadata_is_refused_naming_the_field(tmp_path, edit, message):
    ck = jaxglue.save(small(), tmp_path / "m")
    meta = json.loads((ck / "jaxglue.json").read_text())
    (ck / "jaxglue.json").write_text(json.dumps(edit(meta)))
    with pytest.raises(ValueError, match=message):
        jaxglue.load(ck)


def test_truncated_metadata_and_legacy_fields(tmp_path):
    ck = jaxglue.save(small(), tmp_path / "m")
    text = (ck / "jaxglue.json").read_text()
    (ck / "jaxglue.json").write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match="not valid JSON"):
        jaxglue.load(ck)
    # fields added after the first checkpoints take the value those models were trained with
    meta = json.loads(text)
    for k in ("keypoint_scores", "sinkhorn_mode", "compute_dtype"):
        del meta["model"][k]
    (ck / "jaxglue.json").write_text(json.dumps(meta))
    cfg = jaxglue.load(ck, compute_dtype=None).config  # as saved
    assert (cfg.keypoint_scores, cfg.sinkhorn_mode, cfg.compute_dtype) == ("detector", "log", "float32")


def test_the_shipped_model_carries_checksums():
    meta = checkpoint.read_metadata("pretrained")
    assert len(meta["checksums"]) > 10
    jaxglue.load("pretrained")


# ----------------------------------------------------------------------------- training

MODEL = tiny_model()
data_cfg = tiny_data_cfg


def log_rows(wd):
    return [json.loads(x) for x in (wd / "log.jsonl").read_text().splitlines()]


@pytest.mark.slow  # ~70 s (train.py runs); python -m pytest -m slow
def test_max_steps_is_exact_and_resuming_a_finished_run_adds_nothing(tmp_path, cache):
    quiet = dict(progress=False, log=lambda *_: None)
    s = train(MODEL, data_cfg(cache), TrainConfig(batch_size=2, max_steps=0, val_pairs=4), tmp_path / "zero", **quiet)
    assert s["steps"] == 0 and s["stopped"] == "max steps"
    assert json.loads((tmp_path / "zero" / "latest" / "jaxglue.json").read_text())["extra"]["step"] == 0
    tcfg = TrainConfig(batch_size=2, max_steps=2, val_pairs=4, save_every_steps=1)
    assert train(MODEL, data_cfg(cache), tcfg, tmp_path / "two", **quiet)["steps"] == 2
    rows = log_rows(tmp_path / "two")
    before = leaves(jaxglue.load(tmp_path / "two" / "latest"))
    for _ in range(2):
        assert train(MODEL, data_cfg(cache), tcfg, tmp_path / "two", resume=True, **quiet)["steps"] == 2
    assert log_rows(tmp_path / "two") == rows  # nothing trained, validated or logged again
    for a, b in zip(before, leaves(jaxglue.load(tmp_path / "two" / "latest"))):
        np.testing.assert_array_equal(a, b)


def test_a_run_killed_before_its_first_save_resumes(tmp_path, cache):
    wd = tmp_path / "early"
    wd.mkdir()
    cfgs = {"model": dataclasses.asdict(MODEL), "data": dataclasses.asdict(data_cfg(cache)),
            "train": dataclasses.asdict(TrainConfig(batch_size=2, max_steps=1, val_pairs=4))}
    (wd / "config.json").write_text(json.dumps(cfgs))  # config written, then killed: no state
    messages = []
    s = train(MODEL, data_cfg(cache), TrainConfig(batch_size=2, max_steps=1, val_pairs=4), wd, resume=True,
              progress=False, log=messages.append)
    assert s["steps"] == 1 and any("no saved state yet" in m for m in messages)
    (wd / "config.json").write_text('{"model": {"descriptor_dim": 12')  # a torn write
    with pytest.raises(TrainingError, match=r"config\.json is unreadable or not valid JSON"):
        train(MODEL, data_cfg(cache), TrainConfig(batch_size=2, max_steps=1, val_pairs=4), wd, resume=True,
              progress=False, log=lambda *_: None)


def _cli(cache, wd, steps, *extra):
    return [sys.executable, str(REPO / "train.py"), "--cache-dir", str(cache), "--keypoints", "64",
            "--synthetic-sequences", "3", "--synthetic-duration", "1.0", "--max-pairs", "12", "--model-dim", "32",
            "--layers", "1", "--sinkhorn-iterations", "10", "--batch-size", "2", "--val-pairs", "4",
            "--max-steps", str(steps), "--save-every-steps", "1", "--workdir", str(wd), "--no-progress", *extra]


def _saved_step(wd) -> int:
    try:
        meta = json.loads((wd / "state" / "meta.json").read_text())
    except (OSError, json.JSONDecodeError):
        return -1
    return meta["epoch"] * 1000 + meta["batch_in_epoch"]


def _wait_for_progress(p, wd, after: int, timeout=300.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and p.poll() is None and _saved_step(wd) <= after:
        time.sleep(0.05)


def _launch(cmd, env):
    """The process and a list that a reader thread fills with its output lines."""
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, env=env)
    lines: list[str] = []
    t = threading.Thread(target=lambda: lines.extend(iter(p.stdout.readline, "")), daemon=True)
    t.start()
    return p, lines, t


@pytest.mark.slow  # ~2.5 min on 2 cores (five train.py processes); python -m pytest -m slow
def test_sigkill_sigterm_and_double_ctrl_c_at_random_moments_then_exact_resume(tmp_path, cache):
    """SIGKILL at random moments (mid-step, mid-save, mid-validation), a scheduler's SIGTERM
    (handled like Ctrl-C: save, exit 0), a double Ctrl-C (clean abort, exit 130, no "FATAL"),
    and a final --resume: the result equals an uninterrupted run of the same steps."""
    steps = 14
    train(MODEL, data_cfg(cache), TrainConfig(batch_size=2, max_steps=steps, val_pairs=4),
          tmp_path / "straight", progress=False, log=lambda *_: None)
    wd = tmp_path / "faulty"
    rng = random.Random(int(os.environ.get("JAXGLUE_FAULT_SEED", "0")))
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    outcomes = []
    for k, how in enumerate(("kill", "int2", "term", "kill")):
        p, lines, reader = _launch(_cli(cache, wd, steps, *(["--resume"] if k else [])), env)
        _wait_for_progress(p, wd, _saved_step(wd))
        time.sleep(rng.uniform(0.0, 1.0))  # a random moment: mid-step, mid-save or mid-validation
        if how == "kill":
            p.kill()
        elif how == "term":
            p.send_signal(signal.SIGTERM)
        else:
            p.send_signal(signal.SIGINT)
            deadline = time.time() + 120
            while time.time() < deadline and p.poll() is None and not any("SIGINT: saving" in x for x in lines):
                time.sleep(0.02)
            p.send_signal(signal.SIGINT)  # while it validates and saves
        p.wait(timeout=300)
        reader.join(timeout=30)
        out = "".join(lines)
        outcomes.append((how, p.returncode))
        assert "Traceback" not in out and "FATAL" not in out, out
        if how == "term":
            assert p.returncode == 0 and "SIGTERM: saving" in out, out
            assert "done (interrupt)" in out or "done (max steps)" in out, out
            if "done (interrupt)" in out:  # no minutes of test split inside a scheduler's grace period
                assert "test split skipped (interrupted)" in out and "test split (" not in out, out
        if how == "int2":
            assert p.returncode in (0, 130), out
            assert p.returncode == 0 or "SIGINT again: aborting without saving" in out, out
        if "done (max steps)" in out:
            break
    print("fault outcomes:", outcomes)
    final = subprocess.run(_cli(cache, wd, steps, "--resume"), capture_output=True, text=True, cwd=REPO,
                           env=env, timeout=600)
    assert final.returncode == 0, final.stdout + final.stderr
    # the run evaluates its test split when it finishes: in this call, or in an earlier one
    # that reached max steps (then this resume keeps that test.json)
    assert "test split (" in final.stdout + final.stderr or "has nothing left to train" in final.stdout, final.stdout
    assert json.loads((wd / "latest" / "jaxglue.json").read_text())["extra"]["step"] == steps, outcomes
    for a, b in zip(leaves(jaxglue.load(tmp_path / "straight" / "latest")), leaves(jaxglue.load(wd / "latest"))):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert not [p.name for p in wd.iterdir() if p.name.startswith(".")]  # no temporaries left


@pytest.mark.parametrize("flags, message", [
    (["--batch-size", "0"], r"TrainConfig.batch_size \(--batch-size\): expected an int >= 1, got 0"),
    (["--lr", "nan"], r"--lr\): expected a finite number > 0, got nan"),
    (["--dataset", "imagenet"], "unknown dataset 'imagenet'; expected one of synthetic"),
    (["--keypoints", "0"], r"--keypoints\): expected an int >= 1"),
    (["--max-steps", "-1"], r"--max-steps\): expected an int >= 0"),
])
def test_train_cli_rejects_bad_flags_before_any_work(tmp_path, flags, message):
    r = subprocess.run([sys.executable, str(REPO / "train.py"), "--workdir", str(tmp_path / "w"), *flags],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert re.search(message, r.stderr), r.stderr
    assert not (tmp_path / "w").exists()


# ----------------------------------------------------------------------------- file modes

@pytest.mark.parametrize("umask, file_mode, dir_mode", [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700),
                                                        (0o002, 0o664, 0o775)])
def test_written_files_and_folders_follow_the_umask(tmp_path, umask, file_mode, dir_mode):
    """config.json / test.json (write_atomic) and the best/, latest/, state/ folders
    (make_tmp_dir, renamed into place) get the permissions of any file the process creates,
    not mkstemp's / mkdtemp's private 0600 / 0700: another user of a shared machine reads a run."""
    from jaxglue.train_state import TrainState, save_state

    old = os.umask(umask)
    try:
        assert checkpoint.current_umask() == umask
        checkpoint.write_atomic(tmp_path / "config.json", "{}")
        model = jaxglue.save(small(), tmp_path / "best")
        p = small()
        save_state(tmp_path, TrainState(p.variables, {"m": np.zeros(2)}, np.zeros((), np.int32)), {"epoch": 0})
    finally:
        os.umask(old)
    assert (tmp_path / "config.json").stat().st_mode & 0o777 == file_mode
    for folder in (model, tmp_path / "state"):
        assert folder.stat().st_mode & 0o777 == dir_mode, folder
    assert (model / "jaxglue.json").stat().st_mode & 0o777 == file_mode


def test_a_run_folder_from_a_newer_jaxglue_is_refused(tmp_path):
    """config.json records its format_version; a newer one than the code knows is refused on
    --resume, naming both, and a run written before the field existed still resumes."""
    from jaxglue.data.splits import DataConfig
    from jaxglue.train_state import RUN_FORMAT_VERSION, check_workdir, configs_json
    from jaxglue.training import CONFIG_CLASSES

    cfgs = json.loads(json.dumps(configs_json(SMALL, DataConfig(), TrainConfig())))
    assert cfgs["format_version"] == RUN_FORMAT_VERSION == 1
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({**cfgs, "format_version": RUN_FORMAT_VERSION + 1}))
    with pytest.raises(TrainingError, match=r"format_version 2, newer than this jaxglue .* \(format_version 1\)"):
        check_workdir(run, cfgs, True, CONFIG_CLASSES)
    (run / "config.json").write_text(json.dumps({**cfgs, "format_version": "two"}))
    with pytest.raises(TrainingError, match="format_version 'two', expected a positive integer"):
        check_workdir(run, cfgs, True, CONFIG_CLASSES)
    (run / "config.json").write_text(json.dumps({k: v for k, v in cfgs.items() if k != "format_version"}))
    check_workdir(run, cfgs, True, CONFIG_CLASSES)   # written before the field: version 1
