"""The command line the measured-envelope scripts share: ``--seeds``, ``--seed`` (the first seed,
1000 by default: never the benchmarks' own seeds) and, where a script has a short grid, ``--quick``."""

from __future__ import annotations

import argparse


def parse(doc: str, quick: str | None = None) -> tuple[argparse.Namespace, list[int]]:
    """``(args, seeds)``: the parsed arguments and the seeds ``seed .. seed + seeds - 1``.
    ``quick``: the help of a ``--quick`` flag (None: no such flag)."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1000)
    if quick is not None:
        parser.add_argument("--quick", action="store_true", help=quick)
    args = parser.parse_args()
    return args, list(range(args.seed, args.seed + args.seeds))
