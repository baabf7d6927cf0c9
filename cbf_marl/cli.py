"""The ``cbf-marl`` command."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

from cbf_marl import __version__
from cbf_marl.backends import COMPUTES
from cbf_marl.errors import CBFError, InvalidArgumentError
from cbf_marl.experiments.executors import EXECUTORS


def _reproduce(args: argparse.Namespace) -> int:
    from cbf_marl.experiments.paper import reproduce
    from cbf_marl.experiments.paper_setup import ReproduceConfig

    base = ReproduceConfig.quick() if args.quick else ReproduceConfig()
    changes = {
        "out": Path(args.out),
        "seed": args.seed,
        "sweep": not args.no_sweep,
        "progress": not args.no_progress,
        "run": _run_options(args),
    }
    if args.cost_every is not None:
        changes["cost_every"] = args.cost_every
    if args.trials is not None:
        changes["trials"] = args.trials
    if args.sweep_trials is not None:
        changes["sweep_trials"] = args.sweep_trials
    if args.gammas is not None:
        changes["gammas"] = tuple(args.gammas)
    config = dataclasses.replace(base, **changes)
    summary = reproduce(config)
    print((config.out / "table3.md").read_text())
    print(f"wrote {config.out}/report.md in {summary['run_time_s']:.1f} s")
    return 0


_TRAIN_OPTIONS = (
    "algo", "scheme", "scenario", "gamma", "n_agents", "timesteps", "seed", "n_envs", "out", "compute", "discrete_time",
    "checkpoint_every", "resume", "intervention_penalty", "liveness",
)  # fmt: skip


def _train(args: argparse.Namespace) -> int:
    from cbf_marl.train import TrainConfig, train

    config = TrainConfig(progress_bar=not args.no_progress, **{name: getattr(args, name) for name in _TRAIN_OPTIONS})
    path = train(config)
    print(f"wrote {path} and {path.parent / 'config.json'}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from cbf_marl.experiments.evaluation import EVAL_MD_COLUMNS, evaluate
    from cbf_marl.experiments.tables import markdown_table

    if (args.resume or args.overwrite) and args.out is None:
        raise InvalidArgumentError("--resume and --overwrite need --out (the checkpoints go to OUT.chunks/)")
    for policy in args.policy:
        if policy not in ("pd", "random") and not Path(policy).is_file():
            raise InvalidArgumentError(f"--policy: {policy!r} is neither 'pd', 'random' nor a model.zip file")

    rows = evaluate(
        args.policy,
        args.scheme,
        args.gamma or [None],
        episodes=args.episodes,
        seed=args.seed,
        scenario=args.scenario,
        n_agents=args.n_agents,
        out=args.out,
        run=_run_options(args),
        cost_every=args.cost_every,
        checkpoint_dir=None if args.out is None else Path(args.out).with_suffix(".chunks"),
        liveness=args.liveness,
        discrete_time=args.discrete_time,
        **({} if args.frame_velocity is None else {"frame_velocity": args.frame_velocity}),
    )
    print(markdown_table(rows, EVAL_MD_COLUMNS))
    if args.out:
        print(f"wrote {args.out}")
    return 0


def _benchmark(args: argparse.Namespace) -> int:
    from cbf_marl.experiments.benchmark import BenchmarkConfig, benchmark

    changes = {"scenario": args.scenario, "out": Path(args.out), "seed": args.seed, "run": _run_options(args)}
    for name in ("n_agents", "schemes", "trials", "cost_every", "max_cycles", "liveness", "discrete_time", "gamma",
                 "frame_velocity"):  # fmt: skip
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    if args.neighbors is not None:
        changes["neighbors"] = None if args.neighbors == "all" else args.neighbors
    if args.orca_neighbor_distance is not None:
        from cbf_marl.experiments.orca import OrcaOptions

        changes["orca"] = OrcaOptions(neighbor_distance=args.orca_neighbor_distance)
    config = BenchmarkConfig.quick(**changes) if args.quick else BenchmarkConfig(**changes)
    started = time.perf_counter()
    benchmark(config, progress=not args.no_progress)
    print((Path(config.out) / f"benchmark_{config.scenario}.md").read_text().rstrip())  # the table it wrote
    print(f"wrote {config.out}/benchmark_{config.scenario}.csv, .md, .png in {time.perf_counter() - started:.1f} s")
    return 0


def _render(args: argparse.Namespace) -> int:
    from cbf_marl.render import render_schemes

    changes = {} if args.n_agents is None else {"n_agents": args.n_agents}
    if args.gamma is not None:
        changes["gamma"] = args.gamma
    path = render_schemes(
        args.scenario, args.scheme, args.out, seed=args.seed, steps=args.steps, every=args.every, fps=args.fps,
        compute=args.compute, liveness=args.liveness, discrete_time=args.discrete_time,
        frame_velocity=args.frame_velocity, **changes,
    )  # fmt: skip
    print(f"wrote {path}")
    return 0


def _add_frame_velocity(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--frame-velocity", type=_frame_velocity, default=None,
        help="the decentralized filters' rows in a moving frame: 'mean' (each env's mean velocity, one broadcast) "
        "or 'WX,WY' in m/s (docs/liveness.md, 'Beyond the brake certificate')",
    )  # fmt: skip


def _frame_velocity(text: str):
    """``--frame-velocity``: ``mean`` or ``WX,WY`` (two numbers, m/s)."""
    if text == "mean":
        return text
    parts = text.split(",")
    try:
        values = tuple(float(part) for part in parts)
    except ValueError:
        values = ()
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected 'mean' or WX,WY (two numbers in m/s), got {text!r}")
    return values


class _Renamed(argparse.Action):
    """An option that was renamed: a one-line error naming the new one."""

    def __init__(self, *args, new: str, **kwargs):
        self.new = new
        super().__init__(*args, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} was renamed {self.new}")


def _add_discrete_time(parser: argparse.ArgumentParser) -> None:
    """``--discrete-time`` (default) / ``--no-discrete-time``: the rows every command that filters builds."""
    parser.add_argument(
        "--discrete-time", action=argparse.BooleanOptionalAction, default=True,
        help="sampled-data CBF rows for the scenario's dt, safe between samples (--no-discrete-time: the paper's)",
    )  # fmt: skip


def _add_run_options(parser: argparse.ArgumentParser, checkpoints: str) -> None:
    """The options of :class:`~cbf_marl.experiments.executors.RunOptions`, the same for every command."""
    parser.add_argument(
        "--executor", choices=EXECUTORS, default="local", help="where chunks of episodes run (ray: the ray extra)"
    )
    parser.add_argument("--backend", action=_Renamed, new="--executor", help=argparse.SUPPRESS)
    parser.add_argument("--ray-address", default=None, help="a running Ray cluster (default: start Ray locally)")
    parser.add_argument(
        "--workers",
        type=_count(1),
        default=None,
        help="processes of the local executor (default: every CPU; 1: in-process)",
    )
    parser.add_argument(
        "--compute", choices=COMPUTES, default="auto", help="numpy, or numba kernels (auto: numba when installed)"
    )
    parser.add_argument(
        "--resume", action="store_true", help=f"keep finished chunks of an interrupted run in {checkpoints}"
    )
    parser.add_argument(
        "--overwrite", action="store_true", help=f"discard finished chunks in {checkpoints} and run all"
    )


def _run_options(args: argparse.Namespace):
    from cbf_marl.experiments.executors import RunOptions

    return RunOptions(
        executor=args.executor, ray_address=args.ray_address, workers=args.workers, compute=args.compute,
        resume=args.resume, overwrite=args.overwrite,
    )  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    from cbf_marl.shield import filter_schemes

    formatter = argparse.ArgumentDefaultsHelpFormatter
    parser = argparse.ArgumentParser(prog="cbf-marl", description="Decentralized CBF safety filters for robot swarms")
    parser.add_argument("--version", action="version", version=f"cbf-marl {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", required=True)
    schemes = list(filter_schemes())
    for add in (_add_reproduce, _add_train, _add_evaluate, _add_benchmark, _add_render, _add_study):
        add(sub, formatter, schemes)
    return parser


def _study(args: argparse.Namespace) -> int:
    from cbf_marl.experiments.tables import markdown_table
    from cbf_marl.train.study import STUDY_MD_COLUMNS, StudyConfig, study

    changes: dict = {"out": Path(args.out), "seed": args.seed, "run": _run_options(args)}
    for name in ("timesteps", "episodes"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    if args.training_seeds is not None:
        changes["training_seeds"] = tuple(args.training_seeds)
    config = StudyConfig.quick(**changes) if args.quick else StudyConfig(**changes)
    rows = study(config, progress=(lambda message: None) if args.no_progress else _say)
    print(markdown_table(rows, STUDY_MD_COLUMNS))
    print(f"wrote {config.out}/study.csv, .md, .png")
    return 0


def _say(message: str) -> None:
    print(f"cbf-marl study: {message}", flush=True)


def _add_study(sub, formatter, schemes: list[str]) -> None:
    """``cbf-marl study``."""
    st = sub.add_parser(
        "study",
        help="train PPO behind every scheme and evaluate every policy behind every scheme (train x deploy)",
        formatter_class=formatter,
    )
    st.add_argument("--out", default="results/study", help="output folder (runs/, study.csv, .md, .png)")
    st.add_argument("--quick", action="store_true", help="tiny training runs, one seed, 3 arms, 5 episodes")
    st.add_argument("--timesteps", type=_count(1), default=None, help="robot-steps per training run (200,000)")
    st.add_argument("--training-seeds", nargs="+", type=_count(0), default=None, help="training seeds (0 1 2)")
    st.add_argument("--episodes", type=_count(1), default=None, help="episodes per policy and deploy cell (100)")
    st.add_argument("--seed", type=_count(0), default=0, help="seed of the SeedSequence of the evaluation episodes")
    st.add_argument("--no-progress", action="store_true", help="no progress lines")
    _add_run_options(st, "OUT/eval_SCENARIO.chunks/ (and the training runs' checkpoints)")
    st.set_defaults(func=_study)


def _add_reproduce(sub, formatter, schemes: list[str]) -> None:
    """``cbf-marl reproduce``."""
    rep = sub.add_parser(
        "reproduce",
        help="reproduce the paper's figures and Table 3, plus a sensitivity sweep",
        formatter_class=formatter,
    )
    rep.add_argument("--out", default="results", help="output folder")
    rep.add_argument("--quick", action="store_true", help="10 trials per Table 3 cell and 3 per sweep cell")
    rep.add_argument("--trials", type=_count(1), default=None, help="Table 3 trials per configuration (default 100)")
    rep.add_argument("--sweep-trials", type=_count(1), default=None, help="trials per sensitivity cell (default 20)")
    rep.add_argument("--seed", type=_count(0), default=0, help="seed of the SeedSequence every chunk's seeds come from")
    rep.add_argument(
        "--gammas", nargs="+", type=_positive, default=None, help="Table 3's gammas (default the paper's 0.5 1 5)"
    )
    rep.add_argument("--no-sweep", action="store_true", help="skip the sensitivity sweep")
    rep.add_argument(
        "--cost-every",
        type=_count(0),
        default=None,
        help="measure the cost of decentralization every this many steps (default 4; --quick 8; 0: never)",
    )
    rep.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_run_options(rep, "OUT/chunks")
    rep.set_defaults(func=_reproduce)


def _add_train(sub, formatter, schemes: list[str]) -> None:
    """``cbf-marl train``."""
    from cbf_marl.train.training import ALGOS, TrainConfig

    defaults = TrainConfig()
    tr = sub.add_parser(
        "train", help="train an SB3 policy (shared by every robot) behind the CBF shield", formatter_class=formatter
    )
    tr.add_argument("--algo", choices=ALGOS, default=defaults.algo, help="SB3 algorithm")
    from cbf_marl.liveness import names as liveness_names

    tr.add_argument("--scheme", choices=schemes, default=defaults.scheme, help="shield during training")
    tr.add_argument("--liveness", choices=liveness_names(), default=defaults.liveness, help="liveness method")
    tr.add_argument("--scenario", default=defaults.scenario, help="scenario name")
    tr.add_argument("--gamma", type=float, default=defaults.gamma, help="CBF gamma (None: the scenario's)")
    tr.add_argument("--n-agents", type=_count(2), default=defaults.n_agents, help="robots (None: the scenario's)")
    tr.add_argument("--timesteps", type=_count(1), default=defaults.timesteps, help="robot-steps of experience")
    tr.add_argument("--n-envs", type=_count(1), default=defaults.n_envs, help="rendezvous envs stepped together")
    tr.add_argument("--seed", type=_count(0), default=defaults.seed, help="seeds Python, numpy, torch and the envs")
    tr.add_argument("--out", default=defaults.out, help="folder for model.zip, config.json, tb/")
    tr.add_argument("--compute", choices=COMPUTES, default=defaults.compute, help="numpy or numba kernels")
    _add_discrete_time(tr)
    tr.add_argument(
        "--checkpoint-every", type=_count(0), default=defaults.checkpoint_every,
        help="save a checkpoint to OUT/checkpoints/ every this many robot-steps (0: never)",
    )  # fmt: skip
    tr.add_argument("--resume", action="store_true", help="continue a killed run from its newest checkpoint")
    tr.add_argument(
        "--intervention-penalty", type=float, default=defaults.intervention_penalty,
        help="subtract this times |u - u_nom|^2 (the shield's squared correction) from each reward",
    )  # fmt: skip
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train)


def _add_evaluate(sub, formatter, schemes: list[str]) -> None:
    """``cbf-marl evaluate``."""
    from cbf_marl.liveness import names as liveness_names

    ev = sub.add_parser(
        "evaluate",
        help="no-solution rates, collisions and success of policies under schemes",
        formatter_class=formatter,
    )
    ev.add_argument(
        "--policy", nargs="+", default=["pd"], help="pd, random, or paths of model.zip files (pickles: only your own)"
    )
    ev.add_argument("--scheme", nargs="+", default=["asymmetric"], choices=schemes, help="filter schemes")
    ev.add_argument(
        "--gamma",
        nargs="+",
        type=float,
        default=None,
        help="CBF gammas (default: a model's training gamma, else the scenario's)",
    )
    ev.add_argument("--episodes", type=_count(1), default=20, help="episodes per row")
    ev.add_argument("--seed", type=_count(0), default=0, help="seed of the SeedSequence the episode seeds come from")
    ev.add_argument(
        "--scenario", default=None, help="scenario name (default: a model's training scenario, else paper_2d)"
    )
    ev.add_argument(
        "--n-agents",
        type=_count(2),
        default=None,
        help="robots (default: a model's training count, else the scenario's)",
    )
    ev.add_argument("--liveness", nargs="+", choices=liveness_names(), default=["none"], help="liveness methods")
    _add_frame_velocity(ev)
    _add_discrete_time(ev)
    ev.add_argument("--out", default=None, help="CSV file for the table")
    _add_run_options(ev, "OUT.chunks/ (needs --out)")
    ev.add_argument(
        "--cost-every", type=_count(0), default=0, help="measure the cost of decentralization every this many steps"
    )
    ev.set_defaults(func=_evaluate)


def _add_benchmark(sub, formatter, schemes: list[str]) -> None:
    """``cbf-marl benchmark``."""
    from cbf_marl.liveness import names as liveness_names
    from cbf_marl.scenarios import BENCHMARK_SCENARIOS

    be = sub.add_parser(
        "benchmark",
        help="every scheme and the centralized QP on a multi-robot benchmark scenario",
        formatter_class=formatter,
    )
    be.add_argument("--scenario", choices=BENCHMARK_SCENARIOS, default="antipodal_swap", help="benchmark scenario")
    be.add_argument("--quick", action="store_true", help="N in {8, 20}, 3 schemes + centralized, 10 trials")
    be.add_argument("--n-agents", nargs="+", type=_count(2), default=None, help="robot counts (default 8 20 100)")
    be.add_argument(
        "--schemes", nargs="+", choices=[*schemes, "orca"], default=None,
        help="default: all and centralized; 'orca': ORCA (RVO2) side by side (the orca extra)",
    )  # fmt: skip
    be.add_argument("--trials", type=_count(1), default=None, help="episodes per (N, scheme) (default 100)")
    be.add_argument(
        "--max-cycles", type=_steps_or_travel, default=None,
        help="steps per episode, or 'travel': 3 x what the slowest lone robot needs (default the scenario's)",
    )  # fmt: skip
    be.add_argument("--liveness", nargs="+", choices=liveness_names(), default=None, help="liveness methods (none)")
    be.add_argument("--seed", type=_count(0), default=0, help="seed of the SeedSequence of the episode seeds")
    be.add_argument("--gamma", type=float, default=None, help="CBF gamma of every filter (default: the scenario's, 1)")
    be.add_argument("--cost-every", type=_count(0), default=None, help="cost of decentralization every k steps (10)")
    be.add_argument(
        "--neighbors", type=_radius_or_all, default=None, help="sensing radius in m, or 'all' (default: the scenario's)"
    )
    be.add_argument(
        "--orca-neighbor-distance", type=float, default=None, help="ORCA's neighbour distance in r_s (default 5)"
    )
    _add_frame_velocity(be)
    _add_discrete_time(be)
    be.add_argument("--out", default="results", help="output folder")
    _add_run_options(be, "OUT/chunks_SCENARIO/")
    be.add_argument("--no-progress", action="store_true", help="no progress bar")
    be.set_defaults(func=_benchmark)


def _add_render(sub, formatter, schemes: list[str]) -> None:
    """``cbf-marl render``."""
    from cbf_marl.liveness import names as liveness_names
    from cbf_marl.scenarios import SCENARIOS

    rd = sub.add_parser(
        "render",
        help="schemes side by side on the same initial state, to a GIF or MP4",
        formatter_class=formatter,
    )
    rd.add_argument("--scenario", choices=tuple(SCENARIOS), default="paper_2d", help="scenario")
    rd.add_argument("--scheme", nargs="+", choices=schemes, default=["symmetric", "asymmetric"], help="schemes")
    rd.add_argument("--out", required=True, help="FILE.gif or FILE.mp4 (mp4: the video extra)")
    rd.add_argument("--n-agents", type=_count(2), default=None, help="robots (default: the scenario's)")
    rd.add_argument("--gamma", type=float, default=None, help="CBF gamma (default: the scenario's)")
    rd.add_argument("--seed", type=_count(0), default=0, help="seed of the initial state")
    rd.add_argument("--steps", type=_count(1), default=None, help="steps (default: the scenario's episode)")
    rd.add_argument("--every", type=_count(1), default=4, help="draw every this many steps")
    rd.add_argument("--fps", type=_count(1), default=20, help="frames per second")
    rd.add_argument("--compute", choices=COMPUTES, default="auto", help="numpy or numba kernels")
    _add_frame_velocity(rd)
    rd.add_argument(
        "--liveness", nargs="+", choices=liveness_names(), default=["none"], help="liveness methods, side by side"
    )
    _add_discrete_time(rd)
    rd.set_defaults(func=_render)


def _steps_or_travel(text: str) -> str | int:
    """An argparse type: ``travel`` or a number of steps >= 1."""
    if text == "travel":
        return text
    try:
        return _count(1)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected 'travel' or an integer >= 1, got {text!r}") from None


def _radius_or_all(text: str) -> str | float:
    """An argparse type: ``all`` or a sensing radius > 0 in metres."""
    if text == "all":
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected 'all' or a radius > 0 in m, got {text!r}")
    return value


def _positive(text: str) -> float:
    """An argparse type: a finite number > 0, or a one-line error naming what came."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {value}")
    return value


_positive.__name__ = "number > 0"


def _count(minimum: int):
    """An argparse type: an integer >= ``minimum``, or a one-line error naming what came."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def _writable_folder(path: Path) -> None:
    """Create ``path`` and check that files can be written there, before any work."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".cbf-marl-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        raise InvalidArgumentError(f"--out: cannot write to {str(path)!r} ({error.strerror or error})") from None


def _resume_hint(args: argparse.Namespace) -> str:
    if args.command in ("reproduce", "evaluate") and getattr(args, "out", None):
        argv = [a for a in sys.argv[1:] if a not in ("--resume", "--overwrite")]
        return f"; to continue, run: cbf-marl {' '.join(argv)} --resume"
    return ""


def _exit_on_sigterm() -> None:
    """``kill`` (SIGTERM) ends the command as Ctrl-C does: its ``finally`` blocks run, so a
    local executor's worker processes are stopped with it instead of running on."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if argv is None:  # this process is the command (not a caller's main([...]))
        _exit_on_sigterm()
    try:
        if getattr(args, "out", None) is not None:
            out = Path(args.out)
            _writable_folder(out.parent if args.command in ("evaluate", "render") else out)
        return args.func(args)
    except CBFError as error:  # a user's mistake: one line, as argparse does (--debug: the traceback)
        if args.debug:
            raise
        parser.exit(2, f"cbf-marl: error: {error}\n")
    except KeyboardInterrupt:
        if args.debug:
            raise
        parser.exit(130, f"cbf-marl: interrupted{_resume_hint(args)}\n")


if __name__ == "__main__":
    sys.exit(main())
