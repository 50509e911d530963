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


def test_version_matches_pyproject():
    text = (REPO / "pyproject.toml").read_text()
    assert re.search(r'^version = "([^"]+)"', text, re.M).group(1) == jaxglue.__version__
