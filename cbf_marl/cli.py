"""The ``cbf-marl`` command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _reproduce(args: argparse.Namespace) -> int:
    from cbf_marl.experiments.paper import ReproduceConfig, reproduce

    base = ReproduceConfig.quick() if args.quick else ReproduceConfig()
    changes = {
        "out": Path(args.out),
        "seed": args.seed,
        "sweep": not args.no_sweep,
        "progress": not args.no_progress,
        "backend": args.backend,
        "ray_address": args.ray_address,
        "resume": args.resume,
    }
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


def _train(args: argparse.Namespace) -> int:
    from cbf_marl.train import TrainConfig, train

    config = TrainConfig(
        algo=args.algo,
        scheme=args.scheme,
        scenario=args.scenario,
        gamma=args.gamma,
        n_agents=args.n_agents,
        timesteps=args.timesteps,
        seed=args.seed,
        n_envs=args.n_envs,
        out=args.out,
        progress_bar=not args.no_progress,
    )
    path = train(config)
    print(f"wrote {path} and {path.parent / 'config.json'}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from cbf_marl.experiments.paper import _markdown_table
    from cbf_marl.train import EVAL_COLUMNS, evaluate

    rows = evaluate(
        args.policy,
        args.scheme,
        args.gamma or [None],
        episodes=args.episodes,
        seed=args.seed,
        scenario=args.scenario,
        out=args.out,
    )
    print(_markdown_table(rows, EVAL_COLUMNS))
    if args.out:
        print(f"wrote {args.out}")
    return 0


def _add_backend(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backend",
        choices=["local", "ray"],
        default="local",
        help="where chunks of episodes run (ray: pip install 'cbf-marl[ray]')",
    )
    parser.add_argument(
        "--ray-address", default=None, help="address of a running Ray cluster (default: start a local Ray instance)"
    )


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
    _add_backend(rep)
    rep.add_argument("--resume", action="store_true", help="keep finished chunks of an interrupted run in OUT/chunks")
    rep.set_defaults(func=_reproduce)

    schemes = ["none", "symmetric", "speed_ratio", "asymmetric"]
    tr = sub.add_parser("train", help="train an SB3 policy (shared by every robot) behind the CBF shield")
    tr.add_argument("--algo", choices=["ppo", "sac"], default="ppo")
    tr.add_argument("--scheme", choices=schemes, default="asymmetric", help="shield during training")
    tr.add_argument("--scenario", default="paper_2d")
    tr.add_argument("--gamma", type=float, default=None, help="CBF gamma (default: the scenario's)")
    tr.add_argument("--n-agents", type=int, default=None)
    tr.add_argument("--timesteps", type=int, default=200_000, help="robot-steps of experience")
    tr.add_argument("--n-envs", type=int, default=4, help="rendezvous envs stepped together")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--out", default="runs/ppo", help="folder for model.zip, config.json, tb/")
    tr.add_argument("--no-progress", action="store_true")
    tr.set_defaults(func=_train)

    ev = sub.add_parser("evaluate", help="no-solution rates, collisions and success of policies under schemes")
    ev.add_argument("--policy", nargs="+", default=["pd"], help="pd, random, or paths of model.zip files")
    ev.add_argument("--scheme", nargs="+", default=["asymmetric"], choices=schemes)
    ev.add_argument("--gamma", nargs="+", type=float, default=None, help="CBF gammas (default: the scenario's)")
    ev.add_argument("--episodes", type=int, default=20)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--scenario", default="paper_2d")
    ev.add_argument("--out", default=None, help="CSV file for the table")
    _add_backend(ev)
    ev.set_defaults(func=_evaluate)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
