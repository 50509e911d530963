"""Train a jaxglue matcher: ``python train.py --dataset synthetic``.

The matcher, the data pipeline and the training loop are not in this release yet (see the
README's status table); this entry point says so instead of pretending to train.
"""

from __future__ import annotations

import argparse
import sys

NOT_YET = ("jaxglue: training is not available yet in version {v}.\n"
           "This release contains the functional core (IMU preintegration, geometry, spatial "
           "prior);\nthe matcher, the embedded synthetic dataset and the training loop land "
           "next (see README.md, 'Status').")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="synthetic", help="dataset name (default: synthetic)")
    parser.parse_known_args(argv)
    import jaxglue

    print(NOT_YET.format(v=jaxglue.__version__), file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
