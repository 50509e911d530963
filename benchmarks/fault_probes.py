"""Bad-input and fault probes of the library, classified (not a test: run it by hand).

    python benchmarks/fault_probes.py            # ~2 min on 2 cores; prints a table and the counts
    python benchmarks/fault_probes.py --out probes.json

Each probe calls the public API with one defect and states what a demanding user expects:

* ``error``: a ValueError / DataError / TrainingError / EvaluationError whose message names the
  argument (the probe's `name` must appear in it). Outcomes: **clear** (as expected),
  **unclear** (the right kind of error, but the message does not name the argument), **silent**
  (no error at all: silently wrong), **crash** (any other exception: a traceback for the user).
* ``ok``: the call must succeed and its result pass a check (e.g. finite, the folder intact).
  Outcomes: **documented** (it does), **silent** (the check fails), **crash** (it raises).

Training faults (SIGKILL / SIGTERM / double Ctrl-C and exact resume) are exercised by
``tests/test_faults.py``; they need real training runs and are not repeated here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import traceback
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jaxglue  # noqa: E402
from jaxglue import attention, prior as priors  # noqa: E402
from jaxglue.data import DataError, read_eth3d  # noqa: E402
from jaxglue.evaluation import EvalConfig, EvaluationError  # noqa: E402
from jaxglue.sinkhorn import optimal_transport_scaling  # noqa: E402
from jaxglue.training import DataConfig, TrainConfig, TrainingError  # noqa: E402

CLEAR_TYPES = (ValueError, DataError, TrainingError, EvaluationError)
SIZE = (120, 160)
CFG = jaxglue.MatcherConfig(descriptor_dim=16, model_dim=16, layers=1, sinkhorn_iterations=10)
PARAMS = jaxglue.init(CFG, 0)
RNG = np.random.default_rng(0)


class Probe(NamedTuple):
    area: str
    what: str
    call: Callable
    expect: str                 # "error" | "ok"
    name: str = ""              # "error": must appear in the message
    check: Callable | None = None  # "ok": result -> bool


def pair(nA=30, nB=25, scale=1.0):
    kA = RNG.uniform(0, [SIZE[1] - 1, SIZE[0] - 1], (nA, 2)).astype(np.float32)
    kB = RNG.uniform(0, [SIZE[1] - 1, SIZE[0] - 1], (nB, 2)).astype(np.float32)
    return kA, kB, (RNG.normal(size=(nA, 16)) * scale).astype(np.float32), \
        (RNG.normal(size=(nB, 16)) * scale).astype(np.float32)


KA, KB, DA, DB = pair()
PRIOR = priors.prior_from_homography(KA, KB, np.eye(3), SIZE, SIZE)


def m(kpts=(KA, KB), desc=(DA, DB), prior=None, params=PARAMS, **kw):
    kw.setdefault("image_size", SIZE)
    return lambda: jaxglue.match(params, kpts, desc, prior, **kw)


def with_(arr, idx, value, dtype=None):
    a = np.array(arr, dtype=dtype or np.asarray(arr).dtype)
    a[idx] = value
    return a


def prior_with(field, idx, value):
    return PRIOR._replace(**{field: with_(getattr(PRIOR, field), idx, value)})


def finite_result(r) -> bool:
    return all(np.all(np.isfinite(x)) for x in (r.matching_scores0, r.matching_scores1))


def match_probes() -> list[Probe]:
    P = []
    for side in (0, 1):
        k = [KA, KB]
        for v in (np.nan, np.inf):
            kk = list(k)
            kk[side] = with_(k[side], (3, 1), v)
            P.append(Probe("match", f"kpts[{side}] holds {v}", m(kpts=tuple(kk)), "error", f"kpts[{side}]"))
        d = [DA, DB]
        dd = list(d)
        dd[side] = with_(d[side], (2, 5), np.nan)
        P.append(Probe("match", f"desc[{side}] holds nan", m(desc=tuple(dd)), "error", f"desc[{side}]"))
    P += [
        Probe("match", "desc of 12 dims for a 16-dim model", m(desc=(DA[:, :12], DB)), "error", "desc[0]"),
        Probe("match", "kpts [N, 3]", m(kpts=(np.c_[KA, KA[:, :1]], KB)), "error", "kpts[0]"),
        Probe("match", "30 kpts, 29 descriptors", m(desc=(DA[:29], DB)), "error", "desc[0]"),
        Probe("match", "kpts as strings", m(kpts=(KA.astype(str), KB)), "error", "kpts[0]"),
        Probe("match", "kpts complex", m(kpts=(KA, KB.astype(np.complex64))), "error", "kpts[1]"),
        Probe("match", "kpts object array", m(kpts=(KA.astype(object), KB)), "error", "kpts[0]"),
        Probe("match", "desc as strings", m(desc=(DA.astype(str), DB)), "error", "desc[0]"),
        Probe("match", "desc complex", m(desc=(DA.astype(np.complex64), DB)), "error", "desc[0]"),
        Probe("match", "kpts a single array, not a pair", m(kpts=KA), "error", "kpts"),
        Probe("match", "kpts (x, y) swapped beyond the image", m(kpts=(KA[:, ::-1] * 3, KB)), "error", "kpts[0]"),
        Probe("match", "descriptors of magnitude 1e19", m(desc=(DA * 1e19, DB * 1e19)), "error", "descriptor"),
        Probe("match", "params is a dict", m(params={"a": 1}), "error", "params"),
        Probe("match", "scores with a nan", m(scores=(with_(np.ones(30, np.float32), 3, np.nan),
                                                       np.ones(25, np.float32))), "error", "scores[0]"),
        Probe("match", "scores of the wrong length", m(scores=(np.ones(29, np.float32), np.ones(25, np.float32))),
              "error", "scores[0]"),
        Probe("match", "scores as strings", m(scores=(np.ones(30).astype(str), np.ones(25))), "error", "scores[0]"),
        Probe("match", "0 keypoints in A", m(kpts=(KA[:0], KB), desc=(DA[:0], DB)), "ok",
              check=lambda r: r.matches0.shape == (0,) and np.all(r.matches1 == -1)),
        Probe("match", "1 keypoint each", m(kpts=(KA[:1], KB[:1]), desc=(DA[:1], DB[:1])), "ok", check=finite_result),
        Probe("match", "prior far away (predictions 1e18 px off)",
              m(prior=PRIOR._replace(pred_AB=np.full((30, 2), 1e18, np.float32))), "ok", check=finite_result),
        Probe("match", "prior of the wrong shape", m(prior=PRIOR._replace(pred_AB=np.zeros((29, 2), np.float32))),
              "error", "prior.pred_AB"),
        Probe("match", "prior prediction with a nan", m(prior=prior_with("pred_BA", (1, 0), np.nan)), "error",
              "prior.pred_BA"),
        Probe("match", "prior prediction with inf", m(prior=prior_with("pred_AB", (1, 1), np.inf)), "error",
              "prior.pred_AB"),
        Probe("match", "prior built for other keypoints", m(prior=prior_with("kpts_A", (1, 0), 3.0)), "error",
              "prior"),
        Probe("match", "prior built for another image size", m(prior=PRIOR._replace(size_B=np.array([60.0, 80.0]))),
              "error", "prior"),
        Probe("match", "prior for an attention='none' model",
              m(prior=PRIOR, params=jaxglue.init(jaxglue.MatcherConfig(descriptor_dim=16, model_dim=16, layers=1,
                                                                       attention="none", heads=1), 0)),
              "error", "prior"),
        Probe("match", "prior is a dict", m(prior={"d2_AB": 1}), "error", "prior"),
    ]
    for size in (None, 0, -1, 0.5, (0.5, 100), (120.5, 160), (np.nan, 160), (120, 160, 3), "abc", ((120, 160),)):
        P.append(Probe("match", f"image_size = {size!r}", m(image_size=size), "error", "image_size"))
    return P


def batch_probes() -> list[Probe]:
    batch = jaxglue.api.pad_pair(PARAMS, (KA, KB), (DA, DB), None, image_size=SIZE)[0]
    b = lambda **kw: (lambda: jaxglue.match_batch(PARAMS, batch._replace(**kw)))
    pr = batch.prior
    return [
        Probe("match_batch", "desc0 with a nan", b(desc0=with_(batch.desc0, (0, 1, 1), np.nan)), "error", "batch.desc0"),
        Probe("match_batch", "kpts1 with inf", b(kpts1=with_(batch.kpts1, (0, 1, 1), np.inf)), "error", "batch.kpts1"),
        Probe("match_batch", "mask0 as floats", b(mask0=batch.mask0.astype(np.float32)), "error", "batch.mask0"),
        Probe("match_batch", "size1 = 0", b(size1=np.zeros_like(batch.size1)), "error", "batch.size1"),
        Probe("match_batch", "prior prediction with a nan", b(prior=pr._replace(pred_AB=with_(pr.pred_AB, (0, 1, 1),
                                                                                              np.nan))),
              "error", "batch.prior.pred_AB"),
        Probe("match_batch", "descriptors of magnitude 1e19", b(desc0=batch.desc0 * np.float32(1e19),
                                                                desc1=batch.desc1 * np.float32(1e19)),
              "error", "match_batch"),
        Probe("match_batch", "desc0 of the wrong width", b(desc0=batch.desc0[..., :8]), "error", "batch.desc0"),
        Probe("match_batch", "a clean batch", b(), "ok", check=lambda r: np.asarray(r.matches0).shape == batch.mask0.shape),
    ]


def prior_probes() -> list[Probe]:
    depth = RNG.uniform(0.5, 4, SIZE).astype(np.float32)
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 0.1
    d = lambda **kw: (lambda: priors.prior_from_depth(**{**dict(kpts_A=KA, kpts_B=KB, depth_A=depth, depth_B=depth,
                                                                  K_A=K, K_B=K, T_AB=T), **kw}))
    H = np.array([[1.05, 0.02, 3], [0.01, 0.97, -2], [1e-4, 1e-4, 1]])

    def same_as_positive():
        a = priors.prior_from_homography(KA, KB, H, SIZE, SIZE)
        b = priors.prior_from_homography(KA, KB, -H, SIZE, SIZE)
        return bool(np.allclose(a.d2_AB, b.d2_AB) and np.array_equal(a.valid_A, b.valid_A) and np.asarray(b.valid_A).any())

    return [
        Probe("prior", "depth_A of another resolution than size_A", d(depth_A=depth[:-2], size_A=SIZE, size_B=SIZE),
              "error", "depth_A"),
        Probe("prior", "depth in millimetres (uint16 units)", d(depth_A=depth * 5000), "error", "depth_A"),
        Probe("prior", "depth as uint16", d(depth_A=(depth * 5000).astype(np.uint16)), "error", "depth_A"),
        Probe("prior", "K with fx = 0", d(K_A=with_(K, (0, 0), 0.0)), "error", "K_A"),
        Probe("prior", "T_AB not a rotation", d(T_AB=with_(T, (0, 0), 2.0)), "error", "T_AB"),
        Probe("prior", "T_AB with a nan", d(T_AB=with_(T, (1, 3), np.nan)), "error", "T_AB"),
        Probe("prior", "kpts_A with a nan", d(kpts_A=with_(KA, (0, 0), np.nan)), "error", "kpts_A"),
        Probe("prior", "a point on the other camera's plane", d(T_AB=with_(T, (2, 3), -float(depth[60, 80]) + 1e-7),
                                                            kpts_A=np.array([[80.0, 60.0]], np.float32)), "ok",
              check=lambda p: bool(np.all(np.isfinite(p.d2_AB)) and np.all(np.isfinite(p.pred_AB)))),
        Probe("prior", "singular homography", lambda: priors.prior_from_homography(KA, KB, np.zeros((3, 3)), SIZE, SIZE),
              "error", "H_AB"),
        Probe("prior", "homography -H (the same map as H)", same_as_positive, "ok", check=bool),
        Probe("prior", "size_A = (0, 160)", lambda: priors.prior_from_homography(KA, KB, H, (0, 160), SIZE), "error",
              "size_A"),
        Probe("prior", "+inf depth (a driver's 'no return') at every keypoint", d(depth_A=np.full(SIZE, np.inf,
                                                                                            np.float32)), "ok",
              check=lambda p: not np.asarray(p.valid_A).any()),
    ]


def numerics_probes() -> list[Probe]:
    def grad_finite(spread):
        S = jnp.asarray(RNG.normal(size=(40, 30)).astype(np.float32) * spread)
        g = jax.grad(lambda s: jnp.sum(optimal_transport_scaling(s, 1.0, 50)[:-1, :-1] * 0.01))(S)
        return lambda: bool(np.all(np.isfinite(np.asarray(g))))

    def padding_share(far):
        q = jnp.ones((1, 1, 2, 4))
        k = jnp.ones((1, 1, 5, 4))
        d2 = jnp.full((1, 2, 5), far, jnp.float32)
        _, alpha = attention.attend(q, k, k, jnp.asarray([[True, True, True, False, False]]), "probabilistic",
                                    d2, None, 1e-3)
        return lambda: bool(np.all(np.asarray(alpha)[..., 3:] == 0) and np.all(np.isfinite(np.asarray(alpha))))

    return [Probe("numerics", f"scaling Sinkhorn gradient at score spread {s:g}", grad_finite(s), "ok", check=bool)
            for s in (30, 60, 300, 1e4)] + \
           [Probe("numerics", f"prior d2/sigma = {f / 1e-3:g} against padding", padding_share(f), "ok", check=bool)
            for f in (1e6, 1e12, np.inf)]


def checkpoint_probes(tmp: Path) -> list[Probe]:
    P = []

    def folder_with_photo():
        d = tmp / "photos"
        d.mkdir(exist_ok=True)
        (d / "a.jpg").write_bytes(b"x")
        jaxglue.save(PARAMS, d)

    def intact(path, content):
        return lambda _=None: path.is_file() and path.read_bytes() == content

    P.append(Probe("checkpoint", "save onto a folder of photos", folder_with_photo, "error", "not a jaxglue checkpoint"))
    P.append(Probe("checkpoint", "... and the photo is still there", lambda: (tmp / "photos" / "a.jpg").read_bytes(),
                   "ok", check=lambda b: b == b"x"))
    f = tmp / "notes.txt"
    f.write_bytes(b"keep")
    P.append(Probe("checkpoint", "save onto a regular file", lambda: jaxglue.save(PARAMS, f), "error",
                   "not a jaxglue checkpoint folder"))
    P.append(Probe("checkpoint", "... and the file is unchanged", lambda: None, "ok", check=intact(f, b"keep")))

    def ckpt_with_notes():
        c = jaxglue.save(PARAMS, tmp / "withnotes")
        (c / "NOTES.md").write_text("mine")
        jaxglue.save(PARAMS, c)

    P.append(Probe("checkpoint", "save onto a checkpoint holding a user's file", ckpt_with_notes, "error", "NOTES.md"))

    def edited(name, edit):
        def run():
            c = jaxglue.save(PARAMS, tmp / name)
            meta = json.loads((c / "jaxglue.json").read_text())
            (c / "jaxglue.json").write_text(edit(meta) if callable(edit) else edit)
            return jaxglue.load(c)
        return run

    def dump(x):
        return json.dumps(x)

    P += [
        Probe("checkpoint", "load a missing folder", lambda: jaxglue.load(tmp / "nothing"), "error", "path"),
        Probe("checkpoint", "load a folder without jaxglue.json", lambda: jaxglue.load(tmp / "photos"), "error",
              "jaxglue.json"),
        Probe("checkpoint", "jaxglue.json holds a list", edited("list", lambda m: dump([m])), "error", "jaxglue.json"),
        Probe("checkpoint", "jaxglue.json without model", edited("nomodel", lambda m: dump({k: v for k, v in m.items()
                                                                                           if k != "model"})),
              "error", "model"),
        Probe("checkpoint", "truncated jaxglue.json", edited("trunc", '{"format": 1, "mod'), "error", "jaxglue.json"),
        Probe("checkpoint", "config without sinkhorn_iterations",
              edited("missing", lambda m: dump({**m, "model": {k: v for k, v in m["model"].items()
                                                               if k != "sinkhorn_iterations"}})),
              "error", "sinkhorn_iterations"),
        Probe("checkpoint", "config layers = '2' (a string)",
              edited("type", lambda m: dump({**m, "model": {**m["model"], "layers": "2"}})), "error", "layers"),
        Probe("checkpoint", "config match_threshold = 1.5",
              edited("range", lambda m: dump({**m, "model": {**m["model"], "match_threshold": 1.5}})), "error",
              "match_threshold"),
        Probe("checkpoint", "format 7", edited("fmt", lambda m: dump({**m, "format": 7})), "error", "format"),
        Probe("checkpoint", "a changed checksum (corrupted bytes)",
              edited("sum", lambda m: dump({**m, "checksums": {k: "0" * 64 for k in m["checksums"]}})), "error",
              "corrupted"),
    ]

    def flipped():
        c = jaxglue.save(PARAMS, tmp / "flip")
        data = max((p for p in (c / "variables").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
        raw = bytearray(data.read_bytes())
        for i in range(len(raw) // 3, len(raw) // 3 + 64):
            raw[i] ^= 0xFF
        data.write_bytes(bytes(raw))
        return jaxglue.load(c)

    def killed_between_renames():
        c = jaxglue.save(PARAMS, tmp / "renamed")
        os.replace(c, tmp / f".renamed.old-{2 ** 22 + 99}")
        return jaxglue.load(c)

    def damaged(name, damage):
        def run():
            c = jaxglue.save(PARAMS, tmp / name)
            damage(c / "variables")
            return jaxglue.load(c)
        return run

    def cut_biggest(v):
        f = max((p for p in v.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])

    P += [
        Probe("checkpoint", "flipped bytes in the array files", flipped, "error", "path"),
        Probe("checkpoint", "variables/ deleted", damaged("novars", lambda v: __import__("shutil").rmtree(v)), "error",
              "damaged"),
        Probe("checkpoint", "variables/_METADATA deleted", damaged("nometa", lambda v: (v / "_METADATA").unlink()),
              "error", "damaged"),
        Probe("checkpoint", "an array file cut to half", damaged("cut", cut_biggest), "error", "damaged"),
        Probe("checkpoint", "--resume of a run folder with format_version 99", lambda: future_run(tmp), "error",
              "format_version 99"),
        Probe("checkpoint", "load after a kill between the two renames", killed_between_renames, "ok",
              check=lambda p: isinstance(p, jaxglue.MatcherParams)),
    ]
    return P


def future_run(tmp: Path):
    from jaxglue.train_state import check_workdir, configs_json
    from jaxglue.training import CONFIG_CLASSES

    cfgs = json.loads(json.dumps(configs_json(PARAMS.config, DataConfig(), TrainConfig())))
    d = tmp / "futurerun"
    d.mkdir(exist_ok=True)
    (d / "config.json").write_text(json.dumps({**cfgs, "format_version": 99}))
    return check_workdir(d, cfgs, True, CONFIG_CLASSES)


def config_probes() -> list[Probe]:
    return [Probe("config", f"TrainConfig({k}={v!r})", lambda k=k, v=v: TrainConfig(**{k: v}), "error", flag)
            for k, v, flag in (("batch_size", 0, "--batch-size"), ("lr", float("nan"), "--lr"), ("lr", -1.0, "--lr"),
                               ("epochs", 0, "--epochs"), ("max_steps", -1, "--max-steps"), ("val_pairs", 0, "--val-pairs"),
                               ("save_every_minutes", -1.0, "--save-every-minutes"), ("loss", "l2", "--loss"),
                               ("max_minutes", 0.0, "--max-minutes"))] + \
           [Probe("config", f"DataConfig({k}={v!r})", lambda k=k, v=v: DataConfig(**{k: v}), "error", flag)
            for k, v, flag in (("dataset", "imagenet", "--dataset"), ("keypoints", 0, "--keypoints"),
                               ("prior_noise_deg", float("nan"), "--prior-noise-deg"), ("extractor", "surf", "--extractor"),
                               ("max_pairs", 0, "--max-pairs"), ("test_frames", "tum=9:3", "--test-frames"))] + \
           [Probe("config", f"EvalConfig({k}={v!r})", lambda k=k, v=v: EvalConfig(**{k: v}), "error", flag)
            for k, v, flag in (("threshold", 1.5, "--threshold"), ("guided_radii", (-3.0,), "--guided-radius"),
                               ("viz", -1, "--viz"), ("protocol", "oracle", "--protocol"))] + \
           [Probe("config", f"DataConfig({k}={v!r})", lambda k=k, v=v: DataConfig(**{k: v}), "error", k)
            for k, v in (("nms_radius", -1.0), ("depth_tolerance", 1.5), ("fill_random", "yes"))] + \
           [Probe("config", f"MatcherConfig({k}={v!r})", lambda k=k, v=v: jaxglue.MatcherConfig(**{k: v}), "error", k)
            for k, v in (("layers", 0), ("heads", 3), ("attention", "soft"), ("sinkhorn_iterations", 0),
                         ("match_threshold", 1.0), ("sigma_init", 0.0))]


def reader_probes(tmp: Path) -> list[Probe]:
    from test_data_readers import write_tum_like

    P = []

    def edited(name, file, k, field, value):
        def run():
            root = write_tum_like(tmp / name)
            lines = (root / file).read_text().splitlines()
            data = [i for i, x in enumerate(lines) if x.strip() and not x.startswith("#")]
            f = lines[data[k]].split()
            f[field] = value
            lines[data[k]] = " ".join(f)
            (root / file).write_text("\n".join(lines) + "\n")
            return read_eth3d(root)
        return run

    for n, (file, k, field, value) in enumerate((("groundtruth.txt", 3, 1, "nan"), ("groundtruth.txt", 0, 0, "inf"),
                                                 ("associated.txt", 1, 0, "nan"), ("calibration.txt", 0, 2, "NaN"),
                                                 ("imu.txt", 5, 4, "inf"), ("imu.txt", 5, 0, "-inf"),
                                                 ("groundtruth.txt", 2, 4, "abc"))):
        P.append(Probe("readers", f"{file}: {value!r} in field {field + 1}", edited(f"r{n}", file, k, field, value),
                       "error", file))

    def depth_size():
        root = write_tum_like(tmp / "dsize")
        s = read_eth3d(root)[0]
        import cv2

        cv2.imwrite(str(s.frames[1].depth), np.full((24, 32), 5000, np.uint16))
        return s.depth(1)

    def empty():
        (tmp / "empty").mkdir(exist_ok=True)
        return read_eth3d(tmp / "empty")

    def no_frames():
        root = write_tum_like(tmp / "noframes")
        (root / "associated.txt").write_text("# none\n")
        return read_eth3d(root)

    def cut_image():
        root = write_tum_like(tmp / "cut")
        s = read_eth3d(root)[0]
        b = s.frames[2].image.read_bytes()
        s.frames[2].image.write_bytes(b[: len(b) // 2])
        return s.image(2)

    def outside_path():
        root = write_tum_like(tmp / "outside")
        text = (root / "associated.txt").read_text()
        first = text.splitlines()[0].split()
        (root / "associated.txt").write_text(text.replace(first[1], "../../etc/passwd", 1))
        return read_eth3d(root, allow_outside_paths=False)

    P += [Probe("readers", "an image cut to half its bytes", cut_image, "error", "truncated"),
          Probe("readers", "associated.txt naming ../../etc/passwd", outside_path, "error", "leaves the dataset folder"),
          Probe("readers", "a depth map of another resolution", depth_size, "error", "depth map is 32x24"),
          Probe("readers", "an empty dataset folder", empty, "error", "empty"),
          Probe("readers", "a sequence without frames", no_frames, "error", "noframes"),
          Probe("readers", "a missing dataset folder", lambda: read_eth3d(tmp / "missing"), "error", "missing")]
    return P


def run(probe: Probe) -> tuple[str, str]:
    try:
        out = probe.call()
    except CLEAR_TYPES as e:
        msg = str(e)
        if probe.expect == "ok":
            return "crash", f"{type(e).__name__}: {msg[:160]}"
        return ("clear" if probe.name in msg else "unclear"), msg[:160]
    except Exception as e:  # noqa: BLE001 - what the user would see as a traceback
        return "crash", f"{type(e).__name__}: {str(e)[:120]} @ {traceback.extract_tb(e.__traceback__)[-1].name}"
    if probe.expect == "error":
        return "silent", "no error"
    try:
        ok = probe.check(out) if probe.check else True
    except Exception as e:  # noqa: BLE001
        return "crash", f"check raised {type(e).__name__}: {e}"
    return ("documented" if ok else "silent"), ("" if ok else "check failed")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="also write the outcomes as JSON")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        probes = (match_probes() + batch_probes() + prior_probes() + numerics_probes() + checkpoint_probes(tmp)
                  + config_probes() + reader_probes(tmp))
        rows = []
        for p in probes:
            outcome, detail = run(p)
            rows.append({"area": p.area, "probe": p.what, "expect": p.expect, "outcome": outcome, "detail": detail})
            print(f"{outcome:10s} {p.area:12s} {p.what:55s} {detail[:90]}", flush=True)
    counts = {k: sum(r["outcome"] == k for r in rows) for k in ("clear", "documented", "unclear", "silent", "crash")}
    print(f"\n{len(rows)} probes: " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    if args.out:
        Path(args.out).write_text(json.dumps({"counts": counts, "probes": rows}, indent=2))
    return 0 if counts["silent"] == counts["crash"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
