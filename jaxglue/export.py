"""Export the matcher for runtimes without Python model code: ONNX and StableHLO.

    python -m jaxglue.export --ckpt pretrained --format onnx stablehlo --keypoints 512 1024 --out DIR

writes one artefact per keypoint bucket N and format, plus ``manifest.json``::

    DIR/
      manifest.json          buckets, input/output names, shapes, dtypes, model config, versions
      matcher_n512.onnx      ONNX (opset 23, via jax2onnx): onnxruntime, TensorRT, C++ front ends
      matcher_n512.jaxexport serialized jax.export.Exported: jax.export.deserialize(...).call(...)
      matcher_n512.mlir      the same program as StableHLO text (IREE, XLA/PJRT in C++)

The exported program is the matcher for one pair with both images padded to N keypoints
(``mask`` False for padding); the caller pads, as ``jaxglue.match`` does inside. Inputs, in
this order (``manifest.json`` repeats them with shapes and dtypes):

    kpts0, kpts1      [N, 2] float32   pixels (x, y), pixel centres at integers
    desc0, desc1      [N, C] float32   descriptors (C = model descriptor_dim)
    scores0, scores1  [N]    float32   detection scores (read only by keypoint_scores="detector")
    mask0, mask1      [N]    bool      True for real keypoints
    size0, size1      [2]    float32   (H, W) of each image in pixels
    pred_AB, pred_BA  [N, 2] float32   predicted positions (models with a prior only), see below
    valid_A, valid_B  [N]    bool      rows of pred_AB / pred_BA that carry a prediction
    metric_AB, metric_BA [N, 2, 2] float32  each row's prior metric (identity: a point prediction)
    threshold         []     float32   on the matching probability (the model's default in
                                       manifest.json "model"/"match_threshold")

``pred_AB[i]`` is where the motion estimate puts keypoint i of A in image B (pixels), e.g.
warped with its depth and T_AB -- the ``pred_AB`` of a :class:`jaxglue.Prior`; ``pred_BA``
likewise for B's keypoints in A. Rows without a prediction have ``valid_A[i]`` False (no
motion estimate: everything False). ``metric_AB[i]`` is the 2x2 matrix M of row i's distance
|M (x_j - pred_AB[i])|^2 in normalised coordinates (x / W, y / H), the ``metric_AB`` of a
:class:`jaxglue.Prior`: the identity for a point prediction; a prior with a covariance
(``prior_from_depth(..., pose_cov=...)``) or an epipolar prior (a line per keypoint) carries
its own, which a C++ caller computes as :func:`jaxglue.uncertainty.covariance_metric` does
(M = 0.02 L^-1, L the Cholesky factor of the predicted 2x2 covariance in normalised units).
The program derives the squared distances and the self prior from these and the keypoints,
as the model does inside ``jaxglue.match``.

Outputs: ``matches0`` [N] int32 (index into image 1 or -1), ``matches1`` [N] int32,
``matching_scores0`` / ``matching_scores1`` [N] float32, ``finite`` [] bool (False: the log
assignment held NaN/inf, the inputs are broken; ``jaxglue.match`` raises there), and with
``--log-assignment`` ``log_assignment`` [N + 1, N + 1] (last row/column = dustbins).

The Sinkhorn loop survives both exports as a loop (ONNX ``Loop``, StableHLO ``while``) with
the model's fixed iteration count (``jaxglue.match`` stops earlier, at the model's
``sinkhorn_tolerance``: an export computes what match gives with ``sinkhorn_tolerance=0``),
:data:`EXPORT_UNROLL` iterations per step (the same result), and the scaling Sinkhorn's range guard with its
log-domain fallback as a conditional (ONNX ``If``). Products run in float32 whatever the
checkpoint's ``compute_dtype`` (the runtimes choose their own kernels).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxglue.api import pad_pair
from jaxglue.checkpoint import atomic_replace, load, make_tmp_dir, recover
from jaxglue.model import MatcherParams, PairBatch, extract_matches, forward
from jaxglue.prior import Prior
from jaxglue.version import __version__

FORMATS = ("onnx", "stablehlo")
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "jaxglue-export"
# 2: the prior enters as predicted positions (pred_AB, pred_BA), not d2 matrices;
# 3: and per-row metrics (metric_AB, metric_BA): covariance widths and epipolar priors export too
MANIFEST_VERSION = 3
ONNX_OPSET = 23
# Sinkhorn iterations per loop step in the exported programs (MatcherConfig.sinkhorn_unroll):
# onnxruntime with its default (spinning) threads, N = 512: 100 Loop steps 251 ms/pair, 10
# steps 212 ms (benchmarks/export_speed.py --compare-unroll --spin); XLA runs both as fast
EXPORT_UNROLL = 10


class TensorSpec(NamedTuple):
    """One input or output of an exported matcher."""

    name: str
    shape: tuple[int, ...]
    dtype: str  # numpy name: "float32" | "int32" | "bool"
    doc: str

    def as_json(self) -> dict:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype, "doc": self.doc}


def input_specs(params: MatcherParams, n: int) -> list[TensorSpec]:
    """The exported program's inputs for bucket `n`, in call order."""
    C = params.config.descriptor_dim
    specs = []
    for i, img in ((0, "A"), (1, "B")):
        specs.append(TensorSpec(f"kpts{i}", (n, 2), "float32", f"image {img} keypoints, pixels (x, y)"))
    for i, img in ((0, "A"), (1, "B")):
        specs.append(TensorSpec(f"desc{i}", (n, C), "float32", f"image {img} descriptors"))
    for i, img in ((0, "A"), (1, "B")):
        specs.append(TensorSpec(f"scores{i}", (n,), "float32",
                                f"image {img} detection scores (used by keypoint_scores='detector' only)"))
    for i, img in ((0, "A"), (1, "B")):
        specs.append(TensorSpec(f"mask{i}", (n,), "bool", f"image {img}: True for real keypoints, False = padding"))
    for i, img in ((0, "A"), (1, "B")):
        specs.append(TensorSpec(f"size{i}", (2,), "float32", f"image {img} size (H, W) in pixels"))
    if params.config.uses_prior:
        specs += [
            TensorSpec("pred_AB", (n, 2), "float32", "where A's keypoint i is predicted in image B (pixels x, y)"),
            TensorSpec("pred_BA", (n, 2), "float32", "where B's keypoint j is predicted in image A (pixels x, y)"),
            TensorSpec("valid_A", (n,), "bool", "rows of pred_AB that carry a prediction"),
            TensorSpec("valid_B", (n,), "bool", "rows of pred_BA that carry a prediction"),
            TensorSpec("metric_AB", (n, 2, 2), "float32", "row i's prior metric M: distance |M (x - pred_AB[i])|^2 "
                                                          "in normalised coordinates; identity = a point prediction"),
            TensorSpec("metric_BA", (n, 2, 2), "float32", "the same for pred_BA"),
        ]
    specs.append(TensorSpec("threshold", (), "float32", "match threshold on the matching probability"))
    return specs


def feeds(params: MatcherParams, n: int, kpts, desc, prior: Prior | None = None,
          image_size: tuple[int, int] | tuple[tuple[int, int], tuple[int, int]] = (480, 640),
          threshold: float | None = None, scores=None) -> dict[str, np.ndarray]:
    """The exported program's inputs for one pair, padded to bucket `n`, by name (for onnxruntime's
    ``sess.run(None, feeds(...))``); what a caller in another language builds itself.

    kpts: (kpts0 [NA, 2], kpts1 [NB, 2]) pixels; desc: (desc0 [NA, C], desc1 [NB, C]); prior: a
    :class:`jaxglue.Prior` for these keypoints, or None (a prior model then gets no valid rows);
    image_size: (H, W) of both images, or one per image; threshold: None = the model's;
    scores: (scores0 [NA], scores1 [NB]) detection scores, None = ones.
    """
    nA, nB = len(kpts[0]), len(kpts[1])
    if max(nA, nB) > n:
        raise ValueError(f"kpts: {nA} and {nB} keypoints do not fit bucket n={n}; export a larger bucket")
    # the checks and padding of jaxglue.match, at the exported bucket, metrics as identity rows
    batch, _ = pad_pair(params, kpts, desc, prior, image_size=image_size, scores=scores, pad_to=n, with_metric=True)
    if batch is None:
        raise ValueError(f"kpts: {nA} and {nB} keypoints; the exported program needs at least one per image")
    b = jax.tree.map(lambda x: np.asarray(x[0]), batch)
    out = dict(kpts0=b.kpts0, kpts1=b.kpts1, desc0=b.desc0, desc1=b.desc1, scores0=b.scores0, scores1=b.scores1,
               mask0=b.mask0, mask1=b.mask1, size0=b.size0, size1=b.size1)
    if params.config.uses_prior:  # pad_pair gives a prior model without a prior uninformative rows
        p = b.prior
        out.update(pred_AB=p.pred_AB, pred_BA=p.pred_BA, valid_A=p.valid_A, valid_B=p.valid_B,
                   metric_AB=p.metric_AB, metric_BA=p.metric_BA)
    out["threshold"] = np.asarray(params.config.match_threshold if threshold is None else threshold, np.float32)
    return out


def output_specs(n: int, log_assignment: bool) -> list[TensorSpec]:
    """The exported program's outputs for bucket `n`, in order."""
    specs = [
        TensorSpec("matches0", (n,), "int32", "index into image B's keypoints, -1 = unmatched"),
        TensorSpec("matches1", (n,), "int32", "index into image A's keypoints, -1 = unmatched"),
        TensorSpec("matching_scores0", (n,), "float32", "probability of the mutual best match before the threshold, "
                                                         "0 without one (SuperGlue's)"),
        TensorSpec("matching_scores1", (n,), "float32", "the same for image B's keypoints"),
        TensorSpec("finite", (), "bool", "False: the log assignment was not finite (broken inputs)"),
    ]
    if log_assignment:
        specs.append(TensorSpec("log_assignment", (n + 1, n + 1), "float32",
                                "log assignment, last row / column = dustbins (padding rows: -1e9 or less)"))
    return specs


def matcher_function(params: MatcherParams, log_assignment: bool = False, unroll: int = EXPORT_UNROLL) -> Callable:
    """The pure function that is exported: unbatched inputs of :func:`input_specs` -> outputs
    of :func:`output_specs`. It is what :func:`jaxglue.match` computes on a padded pair
    (float32 products, `unroll` Sinkhorn iterations per loop step)."""
    if params.config.prior_gate > 0:
        # not in the graph: an exported file would silently match what jaxglue.match gates
        raise ValueError(f"params: prior_gate={params.config.prior_gate} is not part of the exported graph; "
                         "export params.with_prior_gate(0) and gate the matches in your code "
                         "(jaxglue.prior.gate_matches)")
    params = MatcherParams(params.variables, dataclasses.replace(
        params.config, compute_dtype="float32", sinkhorn_unroll=unroll))
    uses_prior = params.config.uses_prior

    def fn(*args):
        kpts0, kpts1, desc0, desc1, scores0, scores1, mask0, mask1, size0, size1 = args[:10]
        threshold = args[-1]
        prior = None
        if uses_prior:
            pred_AB, pred_BA, valid_A, valid_B, metric_AB, metric_BA = args[10:16]
            prior = jax.tree.map(lambda x: x[None], Prior(kpts0, kpts1, pred_AB, valid_A, pred_BA, valid_B,
                                                          size0, size1, metric_AB, metric_BA))
        batch = PairBatch(kpts0[None], kpts1[None], desc0[None], desc1[None], scores0[None], scores1[None],
                          mask0[None], mask1[None], size0[None], size1[None], prior)
        log_P = forward(params, batch)
        m0, m1, s0, s1 = extract_matches(log_P, batch.mask0, batch.mask1, threshold)
        row_ok = jnp.concatenate([mask0, jnp.ones((1,), bool)])
        col_ok = jnp.concatenate([mask1, jnp.ones((1,), bool)])
        ok = row_ok[:, None] & col_ok[None, :]
        # counted, not reduced over bools: onnxruntime has no bool reductions
        finite = jnp.sum(jnp.where(ok & ~jnp.isfinite(log_P[0]), 1, 0)) == 0
        out = (m0[0], m1[0], s0[0], s1[0], finite)
        return out + (log_P[0],) if log_assignment else out

    return fn


def _shape_dtypes(specs: Sequence[TensorSpec]) -> list[jax.ShapeDtypeStruct]:
    return [jax.ShapeDtypeStruct(s.shape, np.dtype(s.dtype)) for s in specs]


def to_stablehlo(params: MatcherParams, n: int, log_assignment: bool = False) -> jax.export.Exported:
    """The matcher for bucket `n` as a ``jax.export.Exported`` (CPU): ``.serialize()`` gives
    the bytes that ``jax.export.deserialize`` reads back; ``.mlir_module()`` the StableHLO text."""
    fn = matcher_function(params, log_assignment)
    return jax.export.export(jax.jit(fn), platforms=("cpu",))(*_shape_dtypes(input_specs(params, n)))


def _require_onnx():
    try:
        import jax2onnx
        import onnx  # noqa: F401  (jax2onnx's output type; a clear error if it is missing)
    except ImportError as e:
        raise RuntimeError(f"ONNX export needs the export extra: pip install -e '.[export]' ({e})") from None
    return jax2onnx


def to_onnx(params: MatcherParams, n: int, log_assignment: bool = False, unroll: int = EXPORT_UNROLL):
    """The matcher for bucket `n` as an ``onnx.ModelProto`` (opset :data:`ONNX_OPSET`, jax2onnx),
    with the input and output names of :func:`input_specs` / :func:`output_specs`."""
    jax2onnx = _require_onnx()
    ins, outs = input_specs(params, n), output_specs(n, log_assignment)
    return jax2onnx.to_onnx(matcher_function(params, log_assignment, unroll), _shape_dtypes(ins),
                            model_name=f"jaxglue_matcher_n{n}", opset=ONNX_OPSET,
                            input_names=[s.name for s in ins], output_names=[s.name for s in outs])


# ----------------------------------------------------------------------------- the folder

def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_out_dir(out: Path) -> None:
    """Refuse to replace anything at `out` but nothing, an empty folder, or an export folder
    of jaxglue holding only its own files (ValueError naming what is there)."""
    if not os.path.lexists(out):
        return
    if not out.is_dir() or out.is_symlink():
        raise ValueError(f"--out: {out} exists and is not a folder; nothing was written; choose another path")
    entries = {p.name for p in out.iterdir()}
    if not entries:
        return
    try:
        manifest = json.loads((out / MANIFEST).read_text())
        ours = {a["file"] for a in manifest["artefacts"]} | {MANIFEST}
        ok = manifest.get("format") == MANIFEST_FORMAT
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        ok, ours = False, set()
    if not ok:
        raise ValueError(f"--out: {out} exists and is not a jaxglue export folder (no readable {MANIFEST}); "
                         f"nothing was written; choose another path or remove it yourself")
    other = entries - ours
    if other:
        raise ValueError(f"--out: the export folder {out} also holds {sorted(other)}, which exporting over it "
                         f"would delete; nothing was written; move them or choose another path")


def _check_request(formats: Sequence[str], buckets: Sequence[int]) -> tuple[tuple[str, ...], tuple[int, ...]]:
    formats = tuple(dict.fromkeys(formats))
    if not formats or any(f not in FORMATS for f in formats):
        raise ValueError(f"--format: expected one or more of {FORMATS}, got {list(formats)}")
    buckets = tuple(sorted(set(int(b) for b in buckets)))
    if not buckets or any(b < 1 for b in buckets):
        raise ValueError(f"--keypoints: expected bucket sizes >= 1, got {list(buckets)}")
    if "onnx" in formats:
        _require_onnx()
    return formats, buckets


def export(params: MatcherParams, out: str | os.PathLike, formats: Sequence[str] = FORMATS,
           buckets: Sequence[int] = (512, 1024), log_assignment: bool = False, source: str = "",
           log: Callable[[str], None] = lambda s: None) -> dict:
    """Write the artefacts of every (format, bucket) and ``manifest.json`` into `out`.

    The folder is built next to `out` and moved into place when complete, so an interrupted
    export leaves the previous folder (or none). Returns the manifest."""
    formats, buckets = _check_request(formats, buckets)
    out = recover(Path(out))
    check_out_dir(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = make_tmp_dir(out)
    try:
        artefacts = []
        for n in buckets:
            files: dict[str, Path] = {}
            if "onnx" in formats:
                files[".onnx"] = tmp / f"matcher_n{n}.onnx"
                files[".onnx"].write_bytes(to_onnx(params, n, log_assignment).SerializeToString())
            if "stablehlo" in formats:
                exported = to_stablehlo(params, n, log_assignment)
                files[".jaxexport"] = tmp / f"matcher_n{n}.jaxexport"
                files[".jaxexport"].write_bytes(exported.serialize())
                files[".mlir"] = tmp / f"matcher_n{n}.mlir"
                files[".mlir"].write_text(exported.mlir_module())
            for suffix, path in files.items():
                fmt = "onnx" if suffix == ".onnx" else "stablehlo"
                artefacts.append({"file": path.name, "format": fmt, "kind": suffix[1:], "keypoints": n,
                                  "bytes": path.stat().st_size, "sha256": _sha256(path)})
                log(f"wrote {path.name} ({path.stat().st_size / 1e6:.1f} MB)")
        manifest = {
            "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION,
            "jaxglue_version": __version__, "jax_version": jax.__version__, "onnx_opset": ONNX_OPSET,
            "source": source, "buckets": list(buckets),
            "model": json.loads(dataclasses.replace(params.config, compute_dtype="float32",
                                                    sinkhorn_unroll=EXPORT_UNROLL).to_json()),
            "inputs": {str(n): [s.as_json() for s in input_specs(params, n)] for n in buckets},
            "outputs": {str(n): [s.as_json() for s in output_specs(n, log_assignment)] for n in buckets},
            "artefacts": artefacts,
            "notes": ("Both images padded to the bucket size N (mask False for padding). The prior enters as "
                      "predicted positions pred_AB / pred_BA with per-row 2x2 metrics metric_AB / metric_BA "
                      "(identity = a point prediction); see jaxglue/export.py."),
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        atomic_replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxglue.export", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", default="pretrained", help="checkpoint folder or shipped model name (default pretrained)")
    p.add_argument("--format", nargs="+", default=list(FORMATS), choices=FORMATS, help="artefact formats")
    p.add_argument("--keypoints", nargs="+", type=int, default=[512, 1024],
                   help="keypoint buckets N (both images padded to N), one artefact each")
    p.add_argument("--out", required=True, help="folder to write (refused when it holds anything else)")
    p.add_argument("--log-assignment", action="store_true", help="also output the [N+1, N+1] log assignment")
    a = p.parse_args(argv)
    try:
        _check_request(a.format, a.keypoints)
        check_out_dir(Path(a.out))
        params = load(a.ckpt)
    except (ValueError, RuntimeError, FileNotFoundError) as e:
        p.error(str(e))
    manifest = export(params, a.out, a.format, a.keypoints, a.log_assignment, source=str(a.ckpt),
                      log=lambda s: print(s, flush=True))
    print(f"{len(manifest['artefacts'])} artefacts and {MANIFEST} in {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
