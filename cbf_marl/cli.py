"""The ``cbf-marl`` command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _reproduce(args: argparse.Namespace) -> int:
    from cbf_marl.experiments.paper import ReproduceConfig, reproduce

    base = ReproduceConfig.quick() if args.quick else ReproduceConfig()
    changes = {"out": Path(args.out), "seed": args.seed, "sweep": not args.no_sweep, "progress": not args.no_progress}
    if args.trials is not None:
        changes["trials"] = args.trials
    if args.sweep_trials is not None:
        changes["sweep_trials"] = args.sweep_trials
    for key, value in changes.items():
        setattr(base, key, value)
    summary = reproduce(base)
    print((Path(args.out) / "table3.md").read_text())
    print(f"wrote {args.out}/report.md in {summary['run_time_s']:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cbf-marl", description="Decentralized CBF safety filters for robot swarms")
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("reproduce", help="reproduce the paper's figures and Table 3, plus a sensitivity sweep")
    rep.add_argument("--out", default="results", help="output folder (default: results)")
    rep.add_argument("--quick", action="store_true", help="10 trials and 3 per sweep cell (under 2 minutes)")
    rep.add_argument("--trials", type=int, default=None, help="Table 3 trials per configuration (default 100)")
    rep.add_argument("--sweep-trials", type=int, default=None, help="trials per sensitivity cell (default 20)")
    rep.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    rep.add_argument("--no-sweep", action="store_true", help="skip the sensitivity sweep")
    rep.add_argument("--no-progress", action="store_true", help="no progress bar")
    rep.set_defaults(func=_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
