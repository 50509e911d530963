"""ONNX and StableHLO export: round trips against jaxglue.match, padding invariance, shapes,
the CLI and its folder safety, and docs/export.md's onnxruntime-only example on the TUM sample."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import jaxglue
from jaxglue import export as ex

ort = pytest.importorskip("onnxruntime", reason="the export extra is not installed: pip install -e '.[export]'")
pytest.importorskip("jax2onnx", reason="the export extra is not installed: pip install -e '.[export]'")

REPO = Path(__file__).resolve().parents[1]
SIZE = (480, 640)


def _session(path_or_bytes):
    so = ort.SessionOptions()
    so.log_severity_level = 3  # onnxruntime warns about every unused initializer of the If branches
    return ort.InferenceSession(path_or_bytes, so, providers=["CPUExecutionProvider"])


def _pair(rng, nA, nB, C=128):
    """A pair with structure: B holds noisy copies of A's first keypoints and descriptors."""
    k = min(nA, nB)
    lo, hi = (5, 5), (SIZE[1] - 5, SIZE[0] - 5)
    kA = rng.uniform(lo, hi, (nA, 2)).astype(np.float32)
    kB = np.concatenate([kA[:k] + rng.normal(0, 1.5, (k, 2)), rng.uniform(lo, hi, (nB - k, 2))]).astype(np.float32)
    dA = rng.normal(size=(nA, C)).astype(np.float32)
    dB = np.concatenate([dA[:k] + 0.3 * rng.normal(size=(k, C)), rng.normal(size=(nB - k, C))]).astype(np.float32)
    dA /= np.linalg.norm(dA, axis=1, keepdims=True)
    dB /= np.linalg.norm(dB, axis=1, keepdims=True)
    # a prior from slightly wrong predictions, some rows invalid
    vA, vB = rng.random(nA) > 0.2, rng.random(nB) > 0.2
    prior = jaxglue.prior_from_warps(kA, kB, kA + 2.0, vA, kB - 2.0, vB, SIZE, SIZE)
    return (kA, kB), (dA, dB), prior


def _feeds(params, n, kpts, desc, prior, threshold=None):
    """The exported program's inputs: the pair padded to n, as a caller in C++ would."""
    return ex.feeds(params, n, kpts, desc, prior, SIZE, threshold=threshold)


def test_feeds_follow_the_input_specs(params, rng):
    """ex.feeds gives every input of input_specs, in its order, shape and dtype; a prior model
    without a prior gets no valid rows; keypoints beyond the bucket are a clear error."""
    kpts, desc, prior = _pair(rng, 30, 20)
    for p in (prior, None):
        f = ex.feeds(params, 32, kpts, desc, p, SIZE)
        specs = ex.input_specs(params, 32)
        assert list(f) == [s.name for s in specs]
        for s in specs:
            assert f[s.name].shape == s.shape and f[s.name].dtype == np.dtype(s.dtype), s.name
        assert f["mask0"].sum() == 30 and f["mask1"].sum() == 20
    assert not f["valid_A"].any() and not f["valid_B"].any()
    with pytest.raises(ValueError, match="do not fit bucket n=16"):
        ex.feeds(params, 16, kpts, desc, prior, SIZE)


def _crop_log_assignment(la, nA, nB):
    return np.concatenate([np.concatenate([la[:nA, :nB], la[:nA, -1:]], 1),
                           np.concatenate([la[-1:, :nB], la[-1:, -1:]], 1)], 0)


@pytest.fixture(scope="module")
def params():
    # a small prior model with a sharp assignment: trained-like enough that many matches pass;
    # exports run the fixed Sinkhorn count, which jaxglue.match runs with sinkhorn_tolerance 0
    cfg = jaxglue.MatcherConfig(model_dim=32, layers=1, sinkhorn_iterations=20, match_threshold=0.01,
                                bin_score_init=-2.0, sinkhorn_tolerance=0.0)
    return jaxglue.init(cfg, 3)


@pytest.fixture(scope="module")
def exported(params, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "matcher"
    manifest = ex.export(params, out, ("onnx", "stablehlo"), (32, 64), log_assignment=True, source="test")
    return out, manifest


def _check_against_match(params, outs: dict, kpts, desc, prior):
    nA, nB = len(kpts[0]), len(kpts[1])
    ref = jaxglue.match(params, kpts, desc, prior, image_size=SIZE, return_log_assignment=True)
    assert outs["finite"]
    np.testing.assert_array_equal(outs["matches0"][:nA], ref.matches0)
    np.testing.assert_array_equal(outs["matches1"][:nB], ref.matches1)
    assert np.all(outs["matches0"][nA:] == -1) and np.all(outs["matches1"][nB:] == -1)
    np.testing.assert_allclose(outs["matching_scores0"][:nA], ref.matching_scores0, atol=1e-5)
    la = _crop_log_assignment(outs["log_assignment"], nA, nB)
    # -1e9 sentinels and -inf compare as "both far below anything"
    both_low = (la < -1e8) & (ref.log_assignment < -1e8)
    assert np.max(np.abs(np.where(both_low, 0.0, la - ref.log_assignment))) < 1e-4
    return int((ref.matches0 >= 0).sum())


def test_onnx_round_trip_equals_match(params, exported, rng):
    out, manifest = exported
    sess = _session(str(out / "matcher_n64.onnx"))
    names = [s["name"] for s in manifest["inputs"]["64"]]
    assert [i.name for i in sess.get_inputs()] == names
    assert [o.name for o in sess.get_outputs()] == [s["name"] for s in manifest["outputs"]["64"]]
    matched = 0
    for nA, nB in ((60, 50), (33, 64), (64, 1)):
        kpts, desc, prior = _pair(rng, nA, nB)
        feeds = _feeds(params, 64, kpts, desc, prior)
        outs = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feeds)))
        if nB == 1:  # too few keypoints for 5 matches: equality only
            ref = jaxglue.match(params, kpts, desc, prior, image_size=SIZE)
            np.testing.assert_array_equal(outs["matches0"][:nA], ref.matches0)
            continue
        matched += _check_against_match(params, outs, kpts, desc, prior)
    assert matched >= 10  # the comparison is about real matches


@pytest.mark.slow  # ~20 s; the chunks themselves: test_match_api's large-attention test; python -m pytest -m slow
def test_onnx_of_attention_in_row_chunks_equals_match(params, rng, monkeypatch):
    """Buckets of 1536 keypoints and more run attention in row chunks (a loop); their export
    must hold it too. The chunk limits are lowered so that a 64-keypoint bucket takes that path
    (another compute-dtype spelling of the same model retraces it)."""
    from jaxglue import attention
    monkeypatch.setattr(attention, "CHUNK_ROWS", 16)
    monkeypatch.setattr(attention, "CHUNK_MIN_ELEMENTS", 1)
    chunked = params.with_compute_dtype("float32")
    model = ex.to_onnx(chunked, 64, log_assignment=True)
    # one Loop per attention call (1 layer x 2 steps x 2 images) beside Sinkhorn's
    assert sum(n.op_type == "Loop" for n in model.graph.node) == 1 + 4
    sess = _session(model.SerializeToString())
    kpts, desc, prior = _pair(rng, 60, 50)
    outs = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, _feeds(chunked, 64, kpts, desc, prior))))
    assert _check_against_match(chunked, outs, kpts, desc, prior) >= 5


def _geometric_pair(rng, n):
    """A pair seen by two cameras with depth and a known motion (for covariance and epipolar priors)."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(2.0, 5.0, n)], 1)
    g = jaxglue.geometry
    T_AB = np.asarray(g.se3(g.so3_exp(np.array([0.02, -0.03, 0.01])), np.array([0.08, -0.02, 0.03])), np.float64)
    XB = X @ T_AB[:3, :3].T + T_AB[:3, 3]
    kA = (X[:, :2] / X[:, 2:] * 500 + (320, 240)).astype(np.float32)
    kB = (XB[:, :2] / XB[:, 2:] * 500 + (320, 240) + rng.normal(0, 0.5, (n, 2))).astype(np.float32)
    dA = rng.normal(size=(n, 128)).astype(np.float32)
    dB = dA + 0.5 * rng.normal(size=(n, 128)).astype(np.float32)
    dA /= np.linalg.norm(dA, axis=1, keepdims=True)
    dB /= np.linalg.norm(dB, axis=1, keepdims=True)
    return (kA, kB), (dA, dB), X[:, 2].astype(np.float32), XB[:, 2].astype(np.float32), K, T_AB


@pytest.mark.parametrize("kind", ["covariance", "epipolar"])
def test_onnx_metric_priors_equal_match(params, exported, rng, kind):
    """A prior with per-row metrics (covariance widths, epipolar lines) exports: the ONNX program
    fed the Prior's metric_AB / metric_BA gives jaxglue.match's answer, and the identity metric
    would not (the metrics are read)."""
    out, manifest = exported
    sess = _session(str(out / "matcher_n64.onnx"))
    kpts, desc, zA, zB, K, T_AB = _geometric_pair(rng, 50)
    if kind == "covariance":
        cov = jaxglue.uncertainty.pose_covariance(1.0, 0.01)
        prior = jaxglue.prior_from_keypoint_depth(kpts[0], zA, kpts[1], zB, K, K, T_AB, SIZE, SIZE, pose_cov=cov)
    else:
        prior = jaxglue.prior_from_epipolar(kpts[0], kpts[1], K, K, T_AB, SIZE, SIZE)
    assert prior.metric_AB is not None
    names = [o.name for o in sess.get_outputs()]
    outs = dict(zip(names, sess.run(None, _feeds(params, 64, kpts, desc, prior))))  # the prior's metrics
    assert _check_against_match(params, outs, kpts, desc, prior) >= 5
    point = prior._replace(metric_AB=None, metric_BA=None)  # fed as identity metrics
    point = dict(zip(names, sess.run(None, _feeds(params, 64, kpts, desc, point))))
    assert np.max(np.abs(point["log_assignment"][:50, :50] - outs["log_assignment"][:50, :50])) > 1e-2


def test_onnx_threshold_is_an_input(params, exported, rng):
    out, _ = exported
    sess = _session(str(out / "matcher_n64.onnx"))
    kpts, desc, prior = _pair(rng, 50, 50)
    lo = sess.run(["matches0"], _feeds(params, 64, kpts, desc, prior, threshold=0.0))[0]
    hi = sess.run(["matches0"], _feeds(params, 64, kpts, desc, prior, threshold=1.0))[0]
    assert (lo >= 0).sum() > 5 and (hi >= 0).sum() == 0


def test_onnx_padding_invariance(params, exported, rng):
    """One pair in the 32 and the 64 bucket: the same matches and log assignment."""
    out, _ = exported
    kpts, desc, prior = _pair(rng, 30, 28)
    res = {}
    for n in (32, 64):
        sess = _session(str(out / f"matcher_n{n}.onnx"))
        o = dict(zip([x.name for x in sess.get_outputs()], sess.run(None, _feeds(params, n, kpts, desc, prior))))
        res[n] = (o["matches0"][:30], _crop_log_assignment(o["log_assignment"], 30, 28))
    np.testing.assert_array_equal(res[32][0], res[64][0])
    np.testing.assert_allclose(res[32][1], res[64][1], atol=1e-4)


def test_onnx_bad_shape_is_a_clear_runtime_error(params, exported, rng):
    out, _ = exported
    sess = _session(str(out / "matcher_n32.onnx"))
    kpts, desc, prior = _pair(rng, 30, 30)
    feeds = _feeds(params, 32, kpts, desc, prior)
    feeds["desc0"] = feeds["desc0"][:, :64]
    with pytest.raises(Exception, match=r"(?s)invalid dimensions for input: desc0.*Got: 64 Expected: 128"):
        sess.run(None, feeds)


def test_stablehlo_round_trip_without_model_code(params, exported, rng, tmp_path):
    """The serialized program is reloaded and run by plain JAX in a fresh process that never
    imports jaxglue, then compared with jaxglue.match here."""
    out, manifest = exported
    kpts, desc, prior = _pair(rng, 57, 61)
    feeds = _feeds(params, 64, kpts, desc, prior)
    np.savez(tmp_path / "in.npz", **feeds)
    script = textwrap.dedent(f"""
        import json, sys
        import numpy as np, jax
        from jax import export
        manifest = json.load(open({str(out / 'manifest.json')!r}))
        exp = export.deserialize(bytearray(open({str(out / 'matcher_n64.jaxexport')!r}, 'rb').read()))
        feeds = np.load({str(tmp_path / 'in.npz')!r})
        outs = exp.call(*[feeds[s["name"]] for s in manifest["inputs"]["64"]])
        np.savez({str(tmp_path / 'out.npz')!r}, **{{s["name"]: np.asarray(o) for s, o in zip(manifest["outputs"]["64"], outs)}})
        assert not any(m.startswith("jaxglue") for m in sys.modules), "jaxglue was imported"
        try:
            exp.call(*[feeds[s["name"]][:5] if s["name"] == "kpts0" else feeds[s["name"]] for s in manifest["inputs"]["64"]])
        except Exception as e:
            print("SHAPE ERROR:", type(e).__name__, e)
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert re.search(r"SHAPE ERROR: .*(shape|Shape).*\(64, 2\)", r.stdout), r.stdout
    outs = dict(np.load(tmp_path / "out.npz"))
    assert _check_against_match(params, outs, kpts, desc, prior) >= 5
    assert "stablehlo" in (out / "matcher_n64.mlir").read_text()[:20000]


def test_manifest_describes_the_files(params, exported):
    out, manifest = exported
    on_disk = json.loads((out / ex.MANIFEST).read_text())
    assert on_disk == manifest and manifest["format"] == ex.MANIFEST_FORMAT and manifest["buckets"] == [32, 64]
    files = {a["file"] for a in manifest["artefacts"]}
    assert files == {f"matcher_n{n}.{k}" for n in (32, 64) for k in ("onnx", "jaxexport", "mlir")}
    assert files | {ex.MANIFEST} == {p.name for p in out.iterdir()}
    for a in manifest["artefacts"]:
        assert ex._sha256(out / a["file"]) == a["sha256"]
    assert manifest["model"]["match_threshold"] == params.config.match_threshold
    spec = {s["name"]: s for s in manifest["inputs"]["32"]}
    assert spec["desc0"]["shape"] == [32, 128] and spec["mask0"]["dtype"] == "bool" and spec["threshold"]["shape"] == []


def test_model_without_prior_has_no_prior_inputs(rng, tmp_path):
    params = jaxglue.init(jaxglue.MatcherConfig(model_dim=32, layers=1, attention="none", heads=1,
                                                sinkhorn_iterations=10, match_threshold=0.01, bin_score_init=-2.0), 1)
    model = ex.to_onnx(params, 32, log_assignment=True)
    sess = _session(model.SerializeToString())
    assert not {"pred_AB", "pred_BA", "valid_A", "valid_B", "metric_AB", "metric_BA"} & {i.name for i in sess.get_inputs()}
    kpts, desc, _ = _pair(rng, 30, 25)
    outs = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, _feeds(params, 32, kpts, desc, None))))
    assert _check_against_match(params, outs, kpts, desc, None) >= 3


def test_export_refuses_foreign_folders_and_bad_requests(params, exported, tmp_path):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="not a jaxglue export folder"):
        ex.export(params, foreign, ("stablehlo",), (32,))
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]
    with pytest.raises(ValueError, match="--format"):
        ex.export(params, tmp_path / "x", ("tflite",), (32,))
    with pytest.raises(ValueError, match="--keypoints"):
        ex.export(params, tmp_path / "x", ("onnx",), (0,))
    assert not (tmp_path / "x").exists()
    # an export folder with a user's file in it is refused too; its own files alone are replaced
    out, _ = exported
    (out / "README.md").write_text("mine")
    try:
        with pytest.raises(ValueError, match="README.md"):
            ex.export(params, out, ("stablehlo",), (32,))
    finally:
        (out / "README.md").unlink()


@pytest.mark.slow  # ~19 s (a CLI subprocess); the StableHLO round trip stays in the default suite
def test_cli_writes_and_replaces_its_own_folder(tmp_path):
    ckpt = tmp_path / "ckpt"
    jaxglue.save(jaxglue.init(jaxglue.MatcherConfig(model_dim=32, layers=1, sinkhorn_iterations=5), 0), ckpt)
    out = tmp_path / "exp"
    cmd = [sys.executable, "-m", "jaxglue.export", "--ckpt", str(ckpt), "--format", "stablehlo",
           "--keypoints", "32", "--out", str(out)]
    for _ in range(2):  # the second run replaces the first run's folder
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "matcher_n32.jaxexport", "matcher_n32.mlir"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries left
    r = subprocess.run(cmd[:-2] + ["--out", str(ckpt)], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert r.returncode == 2 and "not a jaxglue export folder" in r.stderr
    r = subprocess.run(cmd[:-4] + ["--keypoints", "0", "--out", str(tmp_path / "y")], capture_output=True, text=True,
                       cwd=tmp_path, timeout=300)
    assert r.returncode == 2 and "--keypoints" in r.stderr and not (tmp_path / "y").exists()


def _readme_block(marker: str, doc: str = "docs/export.md") -> str:
    text = (REPO / doc).read_text()
    m = re.search(rf"<!-- {marker}[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert m, f"{doc} has no python block after <!-- {marker} -->"
    return m.group(1)


def test_readme_onnxruntime_example_on_tum(shared_data, tmp_path):
    """docs/export.md's 'Use from C++ / onnxruntime' example, verbatim, on the shared TUM sample
    with the shipped model exported at 512 keypoints."""
    data = shared_data / "tum_fr1_rpy"
    if not (data / "associated.txt").is_file():
        pytest.skip(f"the TUM sample is not in {data}")
    ex.export(jaxglue.load("pretrained"), tmp_path / "export", ("onnx",), (512,))
    code = _readme_block("onnx-example").replace('"../shared/data/tum_fr1_rpy"', repr(str(data)))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    m = re.search(r"(\d+) matches; of the (\d+) with depth, (\d+) within 10 px of the depth \+ mocap warp", r.stdout)
    assert m, r.stdout
    # matches of keypoints without depth cannot be checked (the model matches them too, without a prior row)
    total, checked, close = (int(x) for x in m.groups())
    assert total >= 100 and checked >= 0.7 * total and close >= 0.85 * checked, r.stdout


def test_a_model_with_a_prior_gate_is_refused_not_exported_without_it(params):
    """The gate is not in the exported graph: exporting a gated model would give files that
    match what jaxglue.match drops, so it is an error naming the way out."""
    with pytest.raises(ValueError, match="prior_gate=9.21 is not part of the exported graph"):
        ex.matcher_function(params.with_prior_gate(9.21))
    ex.matcher_function(params.with_prior_gate(0.0))   # the default: fine
