"""The command-line entry points exist and parse their arguments."""

from __future__ import annotations

import re
import subprocess
import sys

import jaxglue
from conftest import REPO


def run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / script), *args], capture_output=True,
                          text=True, timeout=120, cwd=REPO)


def test_evaluate_needs_a_checkpoint_or_dataset():
    r = run("evaluate.py")
    assert r.returncode == 2 and "--ckpt" in r.stderr


def test_help_works():
    for script in ("train.py", "evaluate.py"):
        r = run(script, "--help")
        assert r.returncode == 0 and "usage" in r.stdout
        if script == "train.py":   # what a kill costs is said where a user looks
            text = " ".join(r.stdout.split())
            assert "What a kill loses: the steps since the last save" in text
            assert "Ctrl-C or SIGTERM saves first and loses nothing" in text
        else:
            assert "--protocol" in r.stdout


def test_version_matches_pyproject():
    text = (REPO / "pyproject.toml").read_text()
    assert re.search(r'^version = "([^"]+)"', text, re.M).group(1) == jaxglue.__version__


def test_ctrl_c_during_start_up_exits_130_with_one_line(tmp_path):
    """SIGINT while train.py is still importing JAX and loading data: exit status 130 and one
    line on stderr, no KeyboardInterrupt traceback (the training loop has its own handler).
    Two moments: a signal that lands inside a callback where Python ignores exceptions (JAX's
    garbage-collector hook, seen at ~1.5 s) must end the run as well."""
    import signal
    import time

    for k, delay in enumerate((1.0, 1.5, 2.5)):
        p = subprocess.Popen([sys.executable, str(REPO / "train.py"), "--workdir", str(tmp_path / f"run{k}"),
                              "--cache-dir", str(tmp_path / "cache"), "--no-progress"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
        time.sleep(delay)   # past the interpreter's start, inside the imports (they take seconds)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 130, (delay, p.returncode, err[-2000:])
        assert err.strip().splitlines() == ["interrupted (Ctrl-C) outside the training loop; every file on disk "
                                            "is complete"], (delay, err[-2000:])
        assert not (tmp_path / f"run{k}").exists()


def test_prior_covariance_follows_what_the_model_was_trained_with(tmp_path):
    """evaluate.py and the tracker state the prior's covariance by default exactly when the
    model was trained with it (the shipped "pretrained" was, sift-prior-l2 was not); a flag
    given either way wins."""
    import importlib.util

    from jaxglue.track.__main__ import prior_covariance_default

    spec = importlib.util.spec_from_file_location("evaluate_cli", REPO / "evaluate.py")
    ev = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ev)
    assert ev._all_trained_with_covariance(["pretrained"])
    assert ev._all_trained_with_covariance(["pretrained", "sift-cov-ap"])
    assert not ev._all_trained_with_covariance(["pretrained", "sift-prior-l2"])
    assert not ev._all_trained_with_covariance([])
    assert not ev._all_trained_with_covariance([str(tmp_path / "missing")])   # reported by the run itself
    assert ev.parse_args(["--ckpt", "pretrained"]).prior_covariance is None
    assert ev.parse_args(["--ckpt", "pretrained", "--no-prior-covariance"]).prior_covariance is False

    assert prior_covariance_default(None, "imu", ["jaxglue", "mnn"], "pretrained")
    assert not prior_covariance_default(None, "imu", ["jaxglue"], "sift-prior-l2")
    assert not prior_covariance_default(None, "imu", ["mnn", "guided7"], "pretrained")   # no model runs
    assert not prior_covariance_default(None, "constant-velocity", ["jaxglue"], "pretrained")  # no covariance
    assert prior_covariance_default(True, "imu", ["jaxglue"], "sift-prior-l2")
    assert not prior_covariance_default(False, "imu", ["jaxglue"], "pretrained")
