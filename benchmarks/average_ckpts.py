"""The element-wise mean of the weights of several checkpoints fine-tuned from one model (a
"model soup", Wortsman et al. 2022): one model, no extra cost at match time.

    python benchmarks/average_ckpts.py runs/a-s0/best runs/a-s1/best runs/a-soup

Every source must have the same architecture (the same model config up to inference settings
such as the match threshold, and the same parameter tree and shapes); the result takes the first
source's config and metadata, with a record of what was averaged. Averaging only makes sense for
runs that started from the same weights (seeds of one fine-tuning stage): two independently
initialised models have no such relation and their mean is meaningless. DST must not exist.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np

import jaxglue
from jaxglue.checkpoint import model_folder, read_metadata

# settings that do not change what the weights mean; they may differ between the sources
INFERENCE_FIELDS = ("sinkhorn_tolerance", "sinkhorn_iterations", "match_threshold", "prior_gate",
                    "compute_dtype")


def architecture(config) -> dict:
    """The model config without its inference settings."""
    return {k: v for k, v in dataclasses.asdict(config).items() if k not in INFERENCE_FIELDS}


def average_variables(variables: list) -> dict:
    """Leaf-wise float32 mean of parameter trees with one structure and shapes."""
    if len(variables) < 2:
        raise ValueError(f"sources: expected at least 2 checkpoints, got {len(variables)}")
    structure = jax.tree.structure(variables[0])
    for i, v in enumerate(variables[1:], 1):
        if jax.tree.structure(v) != structure:
            raise ValueError(f"sources[{i}]: its parameter tree differs from sources[0]'s")
        for a, b in zip(jax.tree.leaves(variables[0]), jax.tree.leaves(v)):
            if np.shape(a) != np.shape(b):
                raise ValueError(f"sources[{i}]: a parameter of shape {np.shape(b)} where sources[0] has "
                                 f"{np.shape(a)}")
    return jax.tree.map(lambda *xs: np.mean(np.stack([np.asarray(x, np.float32) for x in xs]), 0), *variables)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("paths", nargs="+", help="two or more checkpoint folders, then the new folder")
    args = ap.parse_args(argv)
    try:
        if len(args.paths) < 3:
            raise ValueError("expected at least two source checkpoints and one destination")
        *sources, dst = args.paths
        dst = Path(dst)
        if dst.exists():
            raise ValueError(f"dst: {dst} exists; refusing to overwrite it")
        params = [jaxglue.load(s, compute_dtype=None) for s in sources]
        arch = architecture(params[0].config)
        for s, p in zip(sources[1:], params[1:]):
            if architecture(p.config) != arch:
                diff = sorted(k for k, v in architecture(p.config).items() if arch.get(k) != v)
                raise ValueError(f"{s}: a different model config from {sources[0]} ({', '.join(diff)})")
        variables = average_variables([p.variables for p in params])
        extra = dict(read_metadata(model_folder(sources[0])).get("extra", {}))
        extra["average_of"] = [str(s) for s in sources]
        jaxglue.save(jaxglue.MatcherParams(variables, params[0].config), dst, extra=extra)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{dst}: the mean of {len(sources)} checkpoints ({', '.join(sources)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
