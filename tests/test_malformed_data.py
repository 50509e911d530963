"""Readers on malformed dataset folders: every defect is a DataError that names the file (and
line) and what was expected; nothing is silently read as NaN, inf or a wrong resolution."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import REPO
from jaxglue.data import DataError, read_eth3d, read_tum
from test_data_readers import write_tum_like


def _replace_line(path, k, text):
    """Replace the k-th data line (0-based, comments and blanks skipped) of a list file."""
    lines = path.read_text().splitlines()
    data = [i for i, x in enumerate(lines) if x.strip() and not x.startswith("#")]
    lines[data[k]] = text(lines[data[k]])
    path.write_text("\n".join(lines) + "\n")


def _field(i, value):
    return lambda line: " ".join(value if n == i else f for n, f in enumerate(line.split()))


CASES = [
    # (file, data line, edit, expected message)
    ("groundtruth.txt", 3, _field(1, "nan"), r"groundtruth\.txt:\d+: field 2 is 'nan'; expected a finite number"),
    ("groundtruth.txt", 0, _field(0, "inf"), r"groundtruth\.txt:\d+: field 1 is 'inf'"),
    ("groundtruth.txt", 2, _field(7, "-inf"), r"groundtruth\.txt:\d+: field 8 is '-inf'"),
    ("associated.txt", 1, _field(0, "nan"), r"associated\.txt:\d+: field 1 is 'nan'"),
    ("associated.txt", 1, _field(2, "1e999"), r"associated\.txt:\d+: field 2 is '1e999'"),
    ("calibration.txt", 0, _field(2, "NaN"), r"calibration\.txt:1: field 3 is 'NaN'"),
    ("imu.txt", 5, _field(4, "inf"), r"imu\.txt:\d+: field 5 is 'inf'"),
    ("imu.txt", 5, _field(1, "abc"), r"imu\.txt:\d+: expected numbers"),
    ("groundtruth.txt", 1, lambda line: line.split()[0], r"groundtruth\.txt:\d+: expected at least 8 fields"),
]


@pytest.mark.parametrize("name, k, edit, message", CASES, ids=[f"{c[0]}-{c[3][:30]}" for c in CASES])
def test_non_finite_and_malformed_values_name_file_and_line(tmp_path, name, k, edit, message):
    root = write_tum_like(tmp_path / "seq")
    _replace_line(root / name, k, edit)
    with pytest.raises(DataError, match=message):
        read_eth3d(root)


def test_rgb_list_timestamps_are_checked_when_associating(tmp_path):
    root = write_tum_like(tmp_path / "seq", with_assoc=False)
    _replace_line(root / "rgb.txt", 2, _field(0, "nan"))
    with pytest.raises(DataError, match=r"rgb\.txt:\d+: field 1 is 'nan'"):
        read_eth3d(root)


def test_a_depth_map_of_another_resolution_is_an_error(tmp_path):
    root = write_tum_like(tmp_path / "seq")
    s = read_eth3d(root)[0]
    cv2.imwrite(str(s.frames[2].depth), np.full((24, 32), 5000, np.uint16))
    with pytest.raises(DataError, match=r"depth map is 32x24 \(W x H\) but the sequence's images are 64x48"):
        s.depth(2)
    s.depth(1)  # the other frames are fine
    cv2.imwrite(str(s.frames[3].image), np.zeros((50, 64, 3), np.uint8))
    with pytest.raises(DataError, match=r"image is 64x50 .* images are 64x48"):
        s.image(3)


def test_a_pair_with_a_bad_depth_map_is_recorded_as_a_failure(tmp_path):
    from jaxglue.data.pairs import FeatureCache, PairConfig, mine_pairs
    from jaxglue.features import FeatureConfig

    root = write_tum_like(tmp_path / "seq", n=6)
    s = read_eth3d(root)[0]
    cv2.imwrite(str(s.frames[2].depth), np.full((24, 32), 5000, np.uint16))
    failures = []
    feats = FeatureCache(tmp_path / "cache", "eth3d", FeatureConfig(max_keypoints=64, fill_random=True))
    mine_pairs(s, "eth3d", feats, PairConfig(max_pairs=20, min_matches=0, min_overlap=0.0, max_gap=5, motion="gt"),
               tmp_path / "cache", failures=failures)
    bad = [f for f in failures if "depth map is 32x24" in f[1]]
    assert bad and all("000002" in name for name, _ in bad), failures


def test_missing_pieces_name_the_folder_and_the_missing_file(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"empty: no sequence folders found: neither it nor a subfolder holds "
                                        r"calibration\.txt, rgb/ \(it lacks calibration\.txt, rgb/; it has no subfolders\)"):
        read_eth3d(tmp_path / "empty")
    root = write_tum_like(tmp_path / "data" / "seq")
    (root / "calibration.txt").unlink()
    with pytest.raises(DataError, match=r"data: no sequence folders found.*e\.g\. seq/ lacks calibration\.txt"):
        read_eth3d(tmp_path / "data")
    with pytest.raises(DataError, match=r"e\.g\. seq/ lacks rgb\.txt"):
        (root / "rgb.txt").unlink()
        read_tum(tmp_path / "data")
    root2 = write_tum_like(tmp_path / "noframes" / "seq")
    (root2 / "associated.txt").write_text("# nothing associated\n")
    with pytest.raises(DataError, match=r"seq: the sequence has no frames"):
        read_eth3d(root2)
    with pytest.raises(DataError, match=r"missing: dataset folder not found"):
        read_eth3d(tmp_path / "missing")
    shutil.rmtree(root2 / "rgb")
    with pytest.raises(DataError, match="rgb/"):
        read_eth3d(tmp_path / "noframes")


@pytest.mark.parametrize("flags, message", [
    (["--threshold", "1.5"], r"EvalConfig.threshold \(--threshold\): expected a match confidence in \[0, 1\)"),
    (["--limit", "0", "--dataset", "synthetic"], r"--limit: expected at least 1 pair, got 0"),
    (["--dataset", "imagenet"], r"unknown dataset 'imagenet'; expected one of"),
    (["--guided-radius", "-3"], r"--guided-radius\): expected radii > 0"),
])
def test_evaluate_cli_rejects_bad_flags(tmp_path, flags, message):
    r = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--out", str(tmp_path / "o"),
                        "--cache-dir", str(tmp_path / "c"), "--no-progress", *flags],
                       capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert re.search(message, r.stderr), r.stderr[-2000:]


def test_synthetic_generation_never_replaces_a_folder_it_did_not_write(tmp_path):
    from jaxglue.data.synthetic import SyntheticConfig, generate

    mine = tmp_path / "synthetic_000_000"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    with pytest.raises(DataError, match="not generated by jaxglue .* refusing to replace it"):
        generate(tmp_path, SyntheticConfig(sequences=1, duration_s=0.2))
    assert (mine / "thesis.tex").read_text() == "years of work"


def _cut(path):
    b = path.read_bytes()
    path.write_bytes(b[: len(b) // 2])


def test_truncated_images_and_depth_maps_are_errors_naming_the_file(tmp_path):
    """OpenCV decodes a JPEG / PNG cut to half its bytes into a full-size image whose missing
    part is grey; the readers check the end marker (JPEG EOI, PNG IEND, PGM/PPM pixel count)."""
    from jaxglue.data.common import load_image

    root = write_tum_like(tmp_path / "seq")
    seq = read_eth3d(root)[0]
    rgb = sorted((root / "rgb").iterdir())
    _cut(rgb[2])
    with pytest.raises(DataError, match=rf"{re.escape(str(rgb[2]))}: image is a truncated or corrupt PNG"):
        seq.image(2)
    seq.image(1)   # the others still load
    _cut(sorted((root / "depth").iterdir())[3])
    with pytest.raises(DataError, match=r"depth map is a truncated or corrupt PNG"):
        seq.depth(3)
    img = np.random.default_rng(0).integers(0, 255, (60, 80, 3), np.uint8)
    for ext, name in (("jpg", "JPEG"), ("ppm", "PGM/PPM")):
        p = tmp_path / f"photo.{ext}"
        cv2.imwrite(str(p), img)
        assert load_image(p).shape == (60, 80)
        _cut(p)
        if ext == "jpg":
            assert cv2.imread(str(p)) is not None      # what OpenCV alone would hand on
        with pytest.raises(DataError, match=rf"photo\.{ext}: image is a truncated.* {re.escape(name)}"):
            load_image(p)


def test_a_cut_synthetic_frame_makes_the_sequence_incomplete(cache):
    """The synthetic cache's completeness check reads every frame's end marker: a sequence with
    one truncated JPEG is rendered again instead of being trained on grey."""
    from conftest import tiny_data_cfg
    from jaxglue.data.synthetic import SyntheticConfig, _is_complete, generate

    d = tiny_data_cfg(cache)
    cfg = SyntheticConfig(sequences=d.synthetic_sequences, duration_s=d.synthetic_duration_s, seed=d.seed)
    src = generate(cache / "synthetic" / f"seed{d.seed}", cfg)[0]   # the tiny world (rendered once)
    copy = cache.parent / f"cut-{src.name}-{__import__('os').getpid()}"
    shutil.copytree(src, copy)
    try:
        assert _is_complete(copy, cfg)
        _cut(sorted((copy / "rgb").iterdir())[1])
        assert not _is_complete(copy, cfg)
    finally:
        shutil.rmtree(copy)


@pytest.mark.parametrize("list_file", ["associated.txt", "rgb.txt"])
def test_list_entries_that_leave_the_dataset_folder_are_refused(tmp_path, monkeypatch, list_file):
    """associated.txt / rgb.txt naming '../x' or an absolute path would read files the dataset
    does not hold: a DataError naming the list file, unless allowed (argument or environment)."""
    from jaxglue.data.tum_format import ALLOW_OUTSIDE_ENV

    root = write_tum_like(tmp_path / "seq", with_assoc=list_file == "associated.txt")
    outside = tmp_path / "elsewhere.png"
    shutil.copy(sorted((root / "rgb").iterdir())[0], outside)
    for entry in ("../elsewhere.png", str(outside)):
        text = (root / list_file).read_text()
        first = [x for x in text.splitlines() if x.strip() and not x.startswith("#")][0]
        (root / list_file).write_text(text.replace(first, first.replace(first.split()[1], entry, 1), 1))
        monkeypatch.delenv(ALLOW_OUTSIDE_ENV, raising=False)
        with pytest.raises(DataError, match=rf"{list_file}.*{re.escape(repr(entry))} leaves the dataset folder"):
            read_eth3d(root)
        seq = read_eth3d(root, allow_outside_paths=True)[0]
        assert seq.frames[0].image.resolve() == outside.resolve()
        monkeypatch.setenv(ALLOW_OUTSIDE_ENV, "1")
        read_eth3d(root)
        (root / list_file).write_text(text)


def test_a_cache_written_for_another_sequence_of_the_same_name_is_refused(tmp_path):
    from jaxglue.data.pairs import FeatureCache, PairConfig, mine_pairs
    from jaxglue.features import FeatureConfig

    # Two datasets, each with a sequence folder named "seq" but other frames: the cache is
    # keyed by that name, so the second must not read the first's features or pair lists.
    a = read_eth3d(write_tum_like(tmp_path / "a" / "seq", n=6))[0]
    b = read_eth3d(write_tum_like(tmp_path / "b" / "seq", n=5))[0]
    assert a.name == b.name == "seq"
    cache = tmp_path / "cache"
    cfg = FeatureConfig(max_keypoints=64, fill_random=True)
    FeatureCache(cache, "eth3d", cfg).get(a, 0)
    with pytest.raises(DataError, match=r"holds another sequence named 'seq'.*pass another --cache-dir"):
        FeatureCache(cache, "eth3d", cfg).get(b, 0)
    with pytest.raises(DataError, match=r"holds another sequence named 'seq'"):
        mine_pairs(b, "eth3d", FeatureCache(cache, "eth3d", cfg), PairConfig(max_pairs=4, min_matches=0,
                   min_overlap=0.0, max_gap=2, motion="gt"), cache)
    # The same sequence moved to another folder keeps its cache: the same features come back.
    moved = tmp_path / "moved" / "seq"
    shutil.copytree(tmp_path / "a" / "seq", moved)
    feats_a, _ = FeatureCache(cache, "eth3d", cfg).get(a, 0)
    feats_moved, _ = FeatureCache(cache, "eth3d", cfg).get(read_eth3d(moved)[0], 0)
    np.testing.assert_array_equal(feats_a.kpts, feats_moved.kpts)
