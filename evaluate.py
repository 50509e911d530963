"""Evaluate jaxglue checkpoints against baselines: ``python evaluate.py --ckpt RUN_DIR``.

Evaluation needs trained checkpoints, which this release cannot produce yet; this entry point
says so instead of printing made-up numbers.
"""

from __future__ import annotations

import argparse
import sys

NOT_YET = ("jaxglue: evaluation is not available yet in version {v}.\n"
           "It needs the matcher and trained checkpoints, which land after the functional "
           "core (see README.md, 'Status').")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", action="append", help="run directory of a checkpoint")
    parser.parse_known_args(argv)
    import jaxglue

    print(NOT_YET.format(v=jaxglue.__version__), file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
