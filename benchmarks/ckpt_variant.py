"""A copy of a checkpoint with inference settings changed, for ablations on the same weights.

    python benchmarks/ckpt_variant.py runs/a/best runs/a-tol0 --set sinkhorn_tolerance=0
    python benchmarks/ckpt_variant.py runs/a/best runs/a-noap --set assignment_prior=false

Only fields that do not change what the weights mean to the layers are accepted:
``sinkhorn_tolerance``, ``sinkhorn_iterations``, ``match_threshold``, ``prior_gate``, ``compute_dtype`` and
``assignment_prior=false`` (the score-level prior switched off: its parameter is dropped, the
attention prior stays). DST must not exist; the copy goes through ``jaxglue.save`` so it carries
fresh checksums.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jaxglue
from jaxglue.checkpoint import model_folder, read_metadata

CHANGEABLE = {"sinkhorn_tolerance": float, "sinkhorn_iterations": int, "match_threshold": float,
              "prior_gate": float, "compute_dtype": str, "assignment_prior": "false-only"}


def parse_setting(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise ValueError(f"--set: expected FIELD=VALUE, got {text!r}")
    name, value = text.split("=", 1)
    kind = CHANGEABLE.get(name)
    if kind is None:
        raise ValueError(f"--set: {name!r} is not an inference setting; one of {sorted(CHANGEABLE)}")
    if kind == "false-only":
        if value.lower() != "false":
            raise ValueError("--set assignment_prior: only 'false' (switching it on needs trained weights)")
        return name, False
    return name, kind(value)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", help="a checkpoint folder (or 'pretrained')")
    ap.add_argument("dst", help="new folder (must not exist)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = ap.parse_args(argv)
    try:
        changes = dict(parse_setting(s) for s in args.set)
        dst = Path(args.dst)
        if dst.exists():
            raise ValueError(f"dst: {dst} exists; refusing to overwrite it")
        params = jaxglue.load(args.src)
        variables = params.variables
        if changes.get("assignment_prior") is False and params.config.assignment_prior:
            variables = {**variables, "params": {k: v for k, v in variables["params"].items()
                                                 if k != "log_assignment_prior"}}
        config = dataclasses.replace(params.config, **changes)
        # the source's metadata (training configs, step, validation scores) travels along,
        # with a record of what was changed
        extra = dict(read_metadata(model_folder(args.src)).get("extra", {}))
        extra["variant_of"] = {"source": str(args.src), "changed": changes}
        jaxglue.save(jaxglue.MatcherParams(variables, config), dst, extra=extra)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{dst}: {args.src} with {changes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
