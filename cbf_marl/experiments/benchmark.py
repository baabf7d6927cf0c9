"""The standard multi-robot CBF benchmarks: ``cbf-marl benchmark --scenario NAME``.

Every scheme, the centralized QP included, on a scenario with per-robot goals
(``antipodal_swap``, ``random_goals``, ``crossing_flows``) for several robot counts, with the
same seeded episodes for every scheme: no-solution episodes, collisions, the closest approach,
success (every robot at its goal), the time to goal and the cost of decentralization.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cbf_marl import liveness
from cbf_marl import schemes as schemes_module
from cbf_marl._validation import check_choice
from cbf_marl.experiments.executors import Chunk, RunOptions, concatenate, episode_chunks
from cbf_marl.experiments.orca import ORCA, OrcaOptions, require
from cbf_marl.experiments.runner import lone_robot
from cbf_marl.experiments.tables import config_record, markdown_table, wilson_interval, write_csv
from cbf_marl.scenarios import GOAL_SCENARIOS, make_scenario
from cbf_marl.shield import CENTRALIZED, CERTIFICATE_SCHEMES, filter_schemes

BENCHMARK_COLUMNS = ["scenario", "n_agents", "scheme", "liveness", "trials", "steps", "no_solution_episodes",
                     "collisions", "collision_episodes", "min_distance", "success_rate", "success_low",
                     "success_high", "time_to_goal", "time_to_goal_median", "deadlocked", "pair_violation_fraction",
                     "cost_ratio_median", "cost_ratio_p90", "needless_fraction", "mean_correction", "mean_turn",
                     "mean_qp_correction"]  # fmt: skip
"""``mean_correction``: mean ``|u - u_nom|`` over robots and steps (the policy's input to the applied
one); ``mean_turn``: the liveness method's part, ``|u_ref - u_nom|``; ``mean_qp_correction``: the
QP's, ``|u - u_ref|`` (NaN for ORCA, whose inputs no shield chose)."""
OBSTACLE_COLUMNS = ["obstacle_collisions", "obstacle_collision_episodes", "min_obstacle_distance"]
"""The columns a benchmark of a scenario with obstacles adds (robot-obstacle pairs closer than the
clearance at any time, the episodes with one, the closest approach to any obstacle)."""
BENCHMARK_MD_COLUMNS = ["n_agents", "scheme", "liveness", "trials", "no_solution_episodes", "collisions",
                        "min_distance", "success_rate", "time_to_goal_median", "deadlocked", "cost_ratio_median",
                        "cost_ratio_p90"]  # fmt: skip
TRAVEL = "travel"
"""``max_cycles="travel"``: episodes last :data:`TRAVEL_FACTOR` times what the slowest lone robot
of the scenario needs (:func:`~cbf_marl.experiments.runner.lone_robot`), so that no success means stuck, not slow."""
TRAVEL_FACTOR = 3
QUICK_SCHEMES = ("asymmetric", "speed_ratio", "symmetric", CENTRALIZED)


@dataclass
class BenchmarkConfig:
    """What :func:`benchmark` runs.

    Attributes:
        scenario: one of :data:`~cbf_marl.scenarios.GOAL_SCENARIOS` (or any scenario name).
        out: output folder (``benchmark_<scenario>.csv``, ``.md``, ``.png``, ``.json``).
        n_agents: robot counts.
        schemes: filter schemes (default every registered one and ``"centralized"``; the shared
            certificates, which solve a centralized QP a step, only when named).
        trials: episodes per (N, scheme), the same seeds for every scheme.
        max_cycles: steps per episode: None (the scenario's, 600), a number, or ``"travel"``
            (:data:`TRAVEL_FACTOR` times what the slowest lone robot needs, per scenario and N).
        liveness: liveness methods (:mod:`cbf_marl.liveness`); every filter scheme but the
            centralized QP (the reference, which runs as it is) runs with each.
        seed: seed of the ``SeedSequence`` the episode seeds come from.
        cost_every: measure the cost of decentralization on every this many steps (0: never).
        neighbors: the filters' sensing radius: ``"scenario"`` (the scenario's
            ``sensing_radius`` if it has one, else every robot), None (every robot) or metres.
        discrete_time: the filters' sampled-data rows for the scenario's ``dt`` (default) or,
            False, the paper's continuous-time rows (the centralized QP's too).
        gamma: the CBF gain gamma of every filter and of the centralized QP; None (default) the
            scenario's (1 for the goal scenarios). The cruise limit of the decentralized splits
            grows with it (docs/liveness.md).
        run: how the episodes run (:class:`~cbf_marl.experiments.executors.RunOptions`);
            checkpoints go to ``out/chunks_<scenario>``.
        orca: ORCA's parameters, for the row ``"orca"`` in ``schemes``
            (:mod:`cbf_marl.experiments.orca`: the RVO2 library, the ``orca`` extra).
        frame_velocity: the decentralized filters' rows in a moving frame (the shield's
            ``frame_velocity``: ``"mean"``, each env's mean velocity, or ``(wx, wy)``); None
            (default): the ground frame. The centralized QP and ORCA run as they are.
    """

    scenario: str = "antipodal_swap"
    out: Path = Path("results")
    n_agents: Sequence[int] = (8, 20, 100)
    schemes: Sequence[str] = field(default_factory=lambda: (*schemes_module.names(), CENTRALIZED))
    trials: int = 100
    max_cycles: int | str | None = None
    seed: int = 0
    cost_every: int = 10
    neighbors: str | float | None = "scenario"
    liveness: Sequence[str] = ("none",)
    discrete_time: bool = True
    gamma: float | None = None
    run: RunOptions = field(default_factory=RunOptions)
    orca: OrcaOptions = field(default_factory=OrcaOptions)
    frame_velocity: str | tuple[float, float] | None = None

    @classmethod
    def quick(cls, **changes) -> BenchmarkConfig:
        """The quick setting: N in {8, 20}, the paper's three schemes and the centralized QP,
        10 trials."""
        return cls(**{"n_agents": (8, 20), "schemes": QUICK_SCHEMES, "trials": 10, **changes})


def benchmark_schemes() -> tuple[str, ...]:
    """The rows a benchmark can have: every filter scheme, the centralized QP and ORCA
    (:data:`~cbf_marl.experiments.orca.ORCA`, which needs the ``orca`` extra)."""
    return (*filter_schemes(), ORCA)


def _radius(config: BenchmarkConfig, n_agents: int) -> float | None:
    if config.neighbors != "scenario":
        return None if config.neighbors is None else float(config.neighbors)
    return getattr(make_scenario(config.scenario, n_agents=n_agents), "sensing_radius", None)


def episode_steps(config: BenchmarkConfig, n_agents: int) -> int:
    """The episode length of ``config`` at ``n_agents`` robots (see :attr:`BenchmarkConfig.max_cycles`)."""
    scenario = make_scenario(config.scenario, n_agents=int(n_agents))
    if config.max_cycles is None:
        return scenario.max_cycles
    if config.max_cycles == TRAVEL:
        return TRAVEL_FACTOR * lone_robot(scenario).steps
    return int(config.max_cycles)


def _cells(config: BenchmarkConfig) -> list[tuple[str, str]]:
    """``(scheme, liveness)`` of every row: each scheme with each method (the centralized QP and
    the unfiltered baseline only as they are)."""
    return liveness.cells(config.schemes, config.liveness)


def _cell_key(config: BenchmarkConfig, n_agents: int, scheme: str, method: str) -> str:
    label = scheme if method == "none" else f"{scheme}+{method}"
    return f"bench__{config.scenario}__n{n_agents}__{label}__"


def benchmark_chunks(config: BenchmarkConfig) -> list[Chunk]:
    """Every (N, scheme, liveness) in chunks of ``chunk_size`` episodes, the same seeds for every cell."""
    seeds = episode_chunks(config.seed, config.trials, config.run.chunk_size)
    chunks = []
    for n in config.n_agents:
        base = {
            "compute": config.run.compute, "cost_every": config.cost_every, "neighbors": _radius(config, n),
            "discrete_time": bool(config.discrete_time),
        }  # fmt: skip
        changes: dict = {"n_agents": int(n)}
        if config.gamma is not None:
            changes["gamma"] = float(config.gamma)
        if config.max_cycles is not None:
            changes["max_cycles"] = episode_steps(config, n)
        for scheme, method in _cells(config):
            run_kwargs = base if method == "none" else {**base, "liveness": method}
            if config.frame_velocity is not None and scheme not in (CENTRALIZED, ORCA, "none", *CERTIFICATE_SCHEMES):
                frame = config.frame_velocity
                run_kwargs = {**run_kwargs, "frame_velocity": frame if isinstance(frame, str) else list(frame)}
            if scheme == ORCA:
                run_kwargs = {"compute": config.run.compute, "orca": asdict(config.orca)}
            chunks += [Chunk(key=f"{_cell_key(config, n, scheme, method)}{c:03d}", scenario=config.scenario,
                             scheme=scheme, seeds=tuple(seeds[c]), changes=changes, run_kwargs=run_kwargs)
                       for c in range(len(seeds))]  # fmt: skip
    return chunks


def _row(config: BenchmarkConfig, n_agents: int, scheme: str, method: str, batch) -> dict:
    trials = batch.episodes
    successes = int(batch.success.sum())
    low, high = wilson_interval(successes, trials)
    reached = batch.time_to_rendezvous[np.isfinite(batch.time_to_rendezvous)]
    return {
        "scenario": config.scenario, "n_agents": int(n_agents), "scheme": scheme, "liveness": method,
        "trials": trials, "steps": batch.infeasible_per_step.shape[1],
        "no_solution_episodes": batch.no_solution_episodes, "collisions": int(batch.collisions.sum()),
        "collision_episodes": int((batch.collisions > 0).sum()), "min_distance": batch.min_distance,
        "success_rate": successes / trials, "success_low": low, "success_high": high,
        "time_to_goal": float(reached.mean()) if reached.size else float("nan"),
        "time_to_goal_median": float(np.median(reached)) if reached.size else float("nan"),
        "deadlocked": float(batch.deadlocked.mean()),
        "pair_violation_fraction": batch.pair_violation_fraction,
        "cost_ratio_median": batch.cost_quantile(0.5), "cost_ratio_p90": batch.cost_quantile(0.9),
        "needless_fraction": batch.needless_fraction, "mean_correction": float(batch.mean_correction.mean()),
        "mean_turn": _mean(batch.mean_turn), "mean_qp_correction": _mean(batch.mean_qp_correction),
        **_obstacle_cells(batch),
    }  # fmt: skip


def _mean(values: np.ndarray | None) -> float:
    return float("nan") if values is None else float(values.mean())


def _obstacle_cells(batch) -> dict:
    """The :data:`OBSTACLE_COLUMNS` of a cell (zeros and ``inf`` from a checkpoint made before them)."""
    hits = np.zeros(1, dtype=np.int64) if batch.obstacle_collisions is None else batch.obstacle_collisions
    closest = np.full(1, np.inf) if batch.min_obstacle_distance is None else batch.min_obstacle_distance
    return {
        "obstacle_collisions": int(hits.sum()),
        "obstacle_collision_episodes": int((hits > 0).sum()),
        "min_obstacle_distance": float(closest.min()),
    }


def _label(row: dict) -> str:
    return row["scheme"] if row["liveness"] == "none" else f"{row['scheme']} + {row['liveness']}"


def _plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(dict.fromkeys(_label(r) for r in rows))
    panels = [("no_solution_episodes", "episodes with no-solution (fraction)", True),
              ("success_rate", "success rate", False),
              ("cost_ratio_median", "cost of decentralization (median)", False)]  # fmt: skip
    fig, axes = plt.subplots(1, len(panels), figsize=(13, 3.8))
    for ax, (key, label, per_trial) in zip(axes, panels, strict=True):
        for scheme in labels:
            mine = [r for r in rows if _label(r) == scheme]
            x = [r["n_agents"] for r in mine]
            y = [r[key] / r["trials"] if per_trial else r[key] for r in mine]
            ax.plot(x, y, marker="o", label=scheme)
        ax.set_xscale("log")
        ax.set_xlabel("robots N")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
        if key == "cost_ratio_median" and any(np.isfinite(r[key]) and r[key] > 0 for r in rows):
            ax.set_yscale("log")  # (without cost_every there is nothing to draw)
    axes[-1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def benchmark(config: BenchmarkConfig, progress: bool = True) -> list[dict]:
    """Run the benchmark and write ``benchmark_<scenario>.{csv,md,png,json}`` into ``config.out``.
    Returns the rows (:data:`BENCHMARK_COLUMNS`)."""
    import sys

    started = time.perf_counter()
    for scheme in config.schemes:
        check_choice("schemes", scheme, benchmark_schemes())
    if ORCA in config.schemes:
        require()  # before any work
    for method in config.liveness:
        check_choice("liveness", method, liveness.names())
    gamma = {} if config.gamma is None else {"gamma": config.gamma}
    for n in config.n_agents:
        make_scenario(config.scenario, n_agents=int(n), **gamma)  # a bad name, N or gamma fails before any work
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    chunks = benchmark_chunks(config)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        print(f"cbf-marl benchmark: {config.scenario}, N in {list(config.n_agents)}, {len(config.schemes)} schemes, "
              f"{config.trials} trials: {len(chunks)} chunks", file=sys.stderr, flush=True)  # fmt: skip
        bar = tqdm(total=sum(len(c.seeds) * c.changes["n_agents"] for c in chunks), unit="robot-episode",
                   mininterval=1.0, file=sys.stderr)  # fmt: skip

    def advance(chunk: Chunk) -> None:
        if bar is not None:
            bar.update(len(chunk.seeds) * chunk.changes["n_agents"])

    try:
        results = config.run.run(chunks, out / f"chunks_{config.scenario}", on_result=advance)
    finally:
        if bar is not None:
            bar.close()
    rows = []
    for n in config.n_agents:
        for scheme, method in _cells(config):
            prefix = _cell_key(config, n, scheme, method)
            batch = concatenate([results[c.key] for c in chunks if c.key.startswith(prefix)])  # type: ignore[misc]
            rows.append(_row(config, n, scheme, method, batch))
    stem = out / f"benchmark_{config.scenario}"
    extra = OBSTACLE_COLUMNS if make_scenario(config.scenario).obstacles is not None else []
    write_csv(stem.with_suffix(".csv"), rows, BENCHMARK_COLUMNS + extra)
    stem.with_suffix(".md").write_text(markdown_table(rows, BENCHMARK_MD_COLUMNS + extra[:1]) + "\n")
    _plot(rows, stem.with_suffix(".png"), f"{config.scenario}: {config.trials} trials per point, seed {config.seed}")
    meta = {"config": config_record(config), "run_time_s": time.perf_counter() - started, "rows": rows}
    stem.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=float) + "\n")
    return rows


__all__ = [
    "BENCHMARK_COLUMNS", "GOAL_SCENARIOS", "BenchmarkConfig", "benchmark", "benchmark_chunks", "benchmark_schemes",
]  # fmt: skip
