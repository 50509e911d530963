"""ms per ``jaxglue.match`` call of two versions of jaxglue, interleaved call by call.

    python benchmarks/ab_versions.py --old aa171a6 [--ckpt sift-fast] [--keypoints 512 2048] [--repeats 15]
    python benchmarks/ab_versions.py --old /path/to/other/checkout ...

On a shared host the same call's median moves by 10-30 % (sometimes 2x) from one minute to the
next, so two versions timed in separate runs are not comparable. Here each version runs in its
own worker process (its checkout first on ``PYTHONPATH``), both hold their compiled function,
and the driver asks them for one call at a time, alternating which goes first; the medians of
the same minutes are compared. ``--old`` is a git revision of this repository (extracted with
``git archive`` into a temporary folder, removed afterwards) or a folder holding a checkout.
The pair is ``benchmarks/match_speed.py``'s real TUM pair (frames 0 -> 3, top N keypoints with
random fill-in, depth + GT-pose prior), built by each version itself. Prints one line per N and
a JSON line (``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "tum_fr1_rpy"


def worker(a: argparse.Namespace) -> None:
    """Build the pairs, warm up, then answer each line "N" on stdin with one call's ms."""
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import jaxglue
    from match_speed import tum_pair

    params = jaxglue.load(a.ckpt, compute_dtype=a.compute_dtype)
    pairs = {}
    for n in a.keypoints:
        pair = tum_pair(params.config, n, a.data)
        if pair is None:
            raise SystemExit(f"--data: {a.data} is not a TUM-format sequence, or the model's descriptors fit no extractor")
        pairs[n] = pair
        kpts, desc, prior, size = pair
        for _ in range(3):
            r = jaxglue.match(params, kpts, desc, prior, image_size=size)
        pairs[n] = (*pair, int(np.sum(r.matches0 >= 0)))
    print(json.dumps({"ready": jaxglue.__file__, "matches": {str(n): p[-1] for n, p in pairs.items()}}), flush=True)
    for line in sys.stdin:
        kpts, desc, prior, size, _ = pairs[int(line)]
        t0 = time.perf_counter()
        jaxglue.match(params, kpts, desc, prior, image_size=size)
        print(f"{1e3 * (time.perf_counter() - t0):.3f}", flush=True)


def old_checkout(old: str, tmp: Path) -> Path:
    """The folder of the old version: `old` itself, or revision `old` extracted under `tmp`."""
    if Path(old).is_dir():
        if not (Path(old) / "jaxglue" / "__init__.py").is_file():
            raise SystemExit(f"--old: {old} holds no jaxglue package (expected {old}/jaxglue/__init__.py)")
        return Path(old).resolve()
    rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{old}^{{commit}}"],
                         capture_output=True, text=True)
    if rev.returncode:
        raise SystemExit(f"--old: {old} is neither a folder nor a git revision of {REPO}")
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev.stdout.strip(), "jaxglue", "benchmarks"],
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive, check=True)
    return tmp


def spawn(root: Path, a: argparse.Namespace) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    cmd = [sys.executable, str(root / "benchmarks" / "ab_versions.py"), "--worker", "--ckpt", a.ckpt,
           "--compute-dtype", a.compute_dtype, "--data", str(a.data), "--keypoints", *map(str, a.keypoints)]
    if not (root / "benchmarks" / "ab_versions.py").is_file():   # an old version without this script
        cmd[1] = str(Path(__file__).resolve())
    return subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            cwd=str(root))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--old", help="a git revision of this repository, or a checkout folder (required)")
    p.add_argument("--ckpt", default="sift-fast")
    p.add_argument("--keypoints", type=int, nargs="+", default=[512, 1024, 2048])
    p.add_argument("--compute-dtype", default="float32", choices=("float32", "bfloat16", "auto"))
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="a TUM-format sequence folder")
    p.add_argument("--json", action="store_true", help="also print the results as one JSON line")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        return worker(a)
    if not a.old:
        p.error("--old: required (a git revision of this repository, or a checkout folder)")
    if a.repeats < 1:
        p.error("--repeats: expected >= 1")
    import numpy as np

    with tempfile.TemporaryDirectory(prefix="jaxglue-ab-") as tmp:
        roots = {"old": old_checkout(a.old, Path(tmp)), "new": REPO}
        procs = {name: spawn(root, a) for name, root in roots.items()}
        try:
            ready = {}
            for name, proc in procs.items():
                line = proc.stdout.readline()
                if not line:
                    raise SystemExit(f"the {name} version's worker ({roots[name]}) exited before it was ready")
                ready[name] = json.loads(line)
                print(f"{name}: {ready[name]['ready']}", flush=True)
            results = {}
            for n in a.keypoints:
                times = {name: [] for name in procs}
                for r in range(a.repeats):
                    order = list(procs) if r % 2 else list(procs)[::-1]
                    for name in order:
                        procs[name].stdin.write(f"{n}\n")
                        procs[name].stdin.flush()
                        times[name].append(float(procs[name].stdout.readline()))
                med = {name: float(np.median(t)) for name, t in times.items()}
                results[n] = {**med, "matches": {name: ready[name]["matches"][str(n)] for name in procs}}
                print(f"N = {n}: old {med['old']:.1f} ms, new {med['new']:.1f} ms ({med['new'] / med['old']:.2f}x), "
                      f"matches old {results[n]['matches']['old']} / new {results[n]['matches']['new']} "
                      f"(median of {a.repeats} alternating calls)", flush=True)
        finally:
            for proc in procs.values():
                if proc.stdin:
                    proc.stdin.close()
                proc.wait(timeout=60)
    if a.json:
        print(json.dumps({"old": a.old, "ckpt": a.ckpt, "compute_dtype": a.compute_dtype,
                          "results": {str(n): v for n, v in results.items()}}))


if __name__ == "__main__":
    main()
