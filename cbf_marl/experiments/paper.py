"""The paper's reproduction: Figs. 2-3, 5-7, 10-13, Table 3, and the sensitivity it leaves out.

Every number comes from running the library with recorded seeds. :func:`reproduce` writes
CSV, PNG and Markdown files and a ``report.md`` into one folder. This module runs the swarm; the
runs on a line (Figs. 2-3, 10-13) are in :mod:`~cbf_marl.experiments.paper_line`, the grid in
:mod:`~cbf_marl.experiments.paper_setup`, the figures in :mod:`~cbf_marl.experiments.paper_plots`
and the report's prose in :mod:`~cbf_marl.experiments.paper_report`.
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from cbf_marl import _compiled, backends
from cbf_marl.engine import RendezvousEngine
from cbf_marl.experiments.executors import Chunk, chunk_seeds, concatenate, episode_chunks
from cbf_marl.experiments.paper_line import figures_1d, figures_robot_2d, figures_robot_experiment, robot_effects
from cbf_marl.experiments.paper_plots import plot_cost, plot_margins
from cbf_marl.experiments.paper_report import report_markdown, sweep_markdown
from cbf_marl.experiments.paper_setup import (
    COST_COLUMNS,
    PAPER_TABLE3,
    TABLE3_COLUMNS,
    TABLE3_MD_COLUMNS,
    ReproduceConfig,
)
from cbf_marl.experiments.runner import EpisodeBatch, run_episodes
from cbf_marl.experiments.tables import config_record, markdown_table, wilson_interval, write_csv
from cbf_marl.scenarios import PERTURBATIONS, make_scenario
from cbf_marl.shield import CENTRALIZED, CBFShield, sampled_params


@dataclass
class _Progress:
    """What :func:`reproduce` is doing, on stderr: a line per phase from the first second, and a
    bar over the chunks weighted by their episodes (every episode has the same length and robots)."""

    enabled: bool
    started: float = field(default_factory=time.perf_counter)
    bar: Any = field(default=None, init=False)

    def say(self, text: str) -> None:
        if self.enabled:
            line = f"cbf-marl reproduce [{time.perf_counter() - self.started:5.1f} s]: {text}"
            if self.bar is not None:  # a line of its own above the bar
                self.bar.write(line, file=sys.stderr)
            else:
                print(line, file=sys.stderr, flush=True)

    def chunks(self, chunks: Sequence[Chunk]) -> _Progress:
        if self.enabled:
            from tqdm.auto import tqdm

            total = sum(len(c.seeds) for c in chunks)
            self.bar = tqdm(total=total, unit="episode", desc="chunks", mininterval=1.0, file=sys.stderr)
        return self

    def __call__(self, chunk: Chunk) -> None:
        if self.bar is not None:
            self.bar.update(len(chunk.seeds))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# ----------------------------------------------------------------------------- Table 3, Figs. 5-7


def _table_row(batch: EpisodeBatch, seeds: str, condition: str) -> dict:
    n = batch.episodes
    no_solution = batch.no_solution_episodes
    low, high = wilson_interval(no_solution, n)
    collided = int((batch.collisions > 0).sum())
    collided_low, collided_high = wilson_interval(collided, n)
    successes = int(batch.success.sum())
    success_low, success_high = wilson_interval(successes, n)
    paper = PAPER_TABLE3.get((batch.scheme, batch.gamma)) if condition == "paper" else None
    outside = "" if paper is None else ("yes" if not low <= paper / 100 <= high else "no")
    return {
        "scheme": batch.scheme,
        "condition": condition,
        "gamma": batch.gamma,
        "trials": n,
        "no_solution_episodes": no_solution,
        "no_solution_low": low * n,
        "no_solution_high": high * n,
        "no_solution_95": f"[{low * n:.1f}, {high * n:.1f}]",
        "paper_no_solution_episodes": "" if paper is None else paper,
        "paper_outside_95": outside,
        "infeasible_step_fraction": batch.infeasible_step_fraction,
        "min_distance": batch.min_distance,
        "collisions": int(batch.collisions.sum()),
        "collision_episodes": collided,
        "collision_episodes_low": collided_low * n,
        "collision_episodes_high": collided_high * n,
        "min_centralized_margin": float(batch.centralized_margin.min()),
        "min_decentralized_margin": float(batch.decentralized_margin.min()),
        "success_rate": successes / n,
        "mean_correction": float(batch.mean_correction.mean()),
        "success_low": success_low,
        "success_high": success_high,
        "pair_violation_fraction": batch.pair_violation_fraction,
        "cost_ratio_median": batch.cost_quantile(0.5),
        "cost_ratio_p90": batch.cost_quantile(0.9),
        "needless_fraction": batch.needless_fraction,
        "cost_steps": int(batch.cost_steps.sum()),
        "seeds": seeds,
    }


CONDITIONS = {"paper": "table3", "sampled": "table3dt"}
"""Table 3's two conditions and their chunk-key prefixes: the paper's continuous-time rows (10)
and the sampled-data rows (10-D) for the step's ``dt`` (docs/guarantees.md)."""


def _table3_cells(config: ReproduceConfig) -> list[tuple[str, float, str]]:
    """``(condition, gamma, scheme)`` of every Table 3 row: the paper's rows for every column,
    the sampled-data rows for ``config.sampled_schemes``."""
    return [
        (condition, float(gamma), scheme)
        for condition in CONDITIONS for gamma in config.gammas
        for scheme in (config.schemes if condition == "paper" else config.sampled_schemes)
    ]  # fmt: skip


def table3_chunks(config: ReproduceConfig) -> list[Chunk]:
    """Table 3's work: every (condition, gamma, scheme) in chunks of ``chunk_size`` episodes."""
    seeds = episode_chunks(config.seed, config.trials, config.run.chunk_size)
    return [
        Chunk(key=f"{CONDITIONS[condition]}__{scheme}__gamma{gamma:g}__{c:03d}", scenario="paper_2d", scheme=scheme,
              seeds=tuple(seeds[c]), changes={"gamma": gamma},
              run_kwargs={"compute": config.run.compute, "cost_every": config.cost_every,
                          "discrete_time": condition == "sampled"})
        for condition, gamma, scheme in _table3_cells(config) for c in range(len(seeds))
    ]  # fmt: skip


def table3(config: ReproduceConfig, results: dict) -> tuple[list[dict], dict]:
    """Table 3 and the per-step margins of Figs. 5-7 (``{"centralized" | "decentralized":
    {(scheme, gamma): (episodes, steps)}}``, and ``"cost"``: ``{(scheme, gamma): ratios}``, the
    comparable cost-of-decentralization samples), from the chunks' results."""
    rows: list[dict] = []
    margins: dict[str, dict] = {"centralized": {}, "decentralized": {}, "cost": {}, "cost_sampled": {}}
    chunks = table3_chunks(config)
    for condition, gamma, scheme in _table3_cells(config):
        prefix = f"{CONDITIONS[condition]}__{scheme}__gamma{gamma:g}__"
        parts = [c for c in chunks if c.key.startswith(prefix)]
        batch = concatenate([results[c.key] for c in parts])
        seeds = f"SeedSequence({config.seed}), {len(parts)} chunk(s) of {len(parts[0].seeds)}"
        rows.append(_table_row(batch, seeds, condition))
        if condition == "paper":
            margins["centralized"][(scheme, gamma)] = batch.centralized_margin
            margins["decentralized"][(scheme, gamma)] = batch.decentralized_margin
        cost_key = "cost" if condition == "paper" else "cost_sampled"
        margins[cost_key][(scheme, gamma)] = batch.cost_ratio[np.isfinite(batch.cost_ratio)]
    return rows, margins


def _comparable_steps(margins: dict, row: dict) -> int:
    """Steps of a Table 3 row where the cost of decentralization has a denominator."""
    samples = margins["cost" if row["condition"] == "paper" else "cost_sampled"]
    return int(samples[(row["scheme"], float(row["gamma"]))].size)


def cost_table(rows: list[dict], margins: dict) -> list[dict]:
    """The cost of decentralization of every Table 3 column (:data:`COST_COLUMNS`)."""
    return [
        {**{key: row[key] for key in COST_COLUMNS if key in row},
         "comparable_steps": _comparable_steps(margins, row)}
        for row in rows
    ]  # fmt: skip


def below_zero(margins: dict, dt: float, tol: float = 1e-9) -> list[dict]:
    """Where each scheme's decentralized margin goes below zero: episodes, steps, first time."""
    rows = []
    for (scheme, gamma), values in margins.items():
        below = values < -tol
        hit = below.any(axis=1)
        first = np.where(hit, below.argmax(axis=1), -1)
        rows.append({
            "scheme": scheme, "gamma": gamma, "episodes_below_zero": int(hit.sum()), "episodes": int(values.shape[0]),
            "step_fraction_below_zero": float(below.mean()),
            "earliest_time_below_zero": float(first[hit].min() * dt) if hit.any() else "",
            "lowest": float(values.min()),
        })  # fmt: skip
    return rows


# ----------------------------------------------------------------------------- sensitivity


def sensitivity_chunks(config: ReproduceConfig) -> list[Chunk]:
    """The sweep's work: one chunk per (gamma, scheme, radius, perturbation) cell, all cells on
    the same seeds (the first child of ``SeedSequence(seed + 1)``)."""
    seeds = tuple(chunk_seeds(config.seed + 1, 1, config.sweep_trials)[0])
    return [
        Chunk(key=f"sweep__{scheme}__gamma{float(g):g}__r{float(r):g}__p{float(p):g}", scenario="paper_2d",
              scheme=scheme, seeds=seeds, changes={"gamma": float(g), "radius": float(r),
                                                    "position_perturbation": float(p),
                                                    "velocity_perturbation": float(p)},
              run_kwargs={"compute": config.run.compute})
        for g in config.gammas for scheme in config.sweep_schemes for r in config.radii for p in config.perturbations
    ]  # fmt: skip


def sensitivity(config: ReproduceConfig, results: dict) -> list[dict]:
    """Table 3's counts as the circle radius and the initial perturbation vary."""
    rows = []
    for chunk in sensitivity_chunks(config):
        batch = results[chunk.key]
        rows.append({
            "scheme": chunk.scheme, "gamma": chunk.changes["gamma"], "radius": chunk.changes["radius"],
            "perturbation": chunk.changes["position_perturbation"], "trials": batch.episodes,
            "no_solution_episodes": batch.no_solution_episodes,
            "infeasible_step_fraction": batch.infeasible_step_fraction, "min_distance": batch.min_distance,
        })  # fmt: skip
    return rows


# ----------------------------------------------------------------------------- the unstated perturbation


def perturbation_chunks(config: ReproduceConfig) -> list[Chunk]:
    """The symmetric column at every gamma for each size and distribution of the initial
    perturbation, all cells on the same seeds (the first child of ``SeedSequence(seed + 2)``)."""
    seeds = tuple(chunk_seeds(config.seed + 2, 1, config.perturbation_trials)[0])
    return [
        Chunk(key=f"perturb__{dist}__gamma{float(g):g}__p{float(size):g}", scenario="paper_2d", scheme="symmetric",
              seeds=seeds, changes={"gamma": float(g), "position_perturbation": float(size),
                                    "velocity_perturbation": float(size), "perturbation": dist},
              run_kwargs={"compute": config.run.compute})
        for dist in PERTURBATIONS for size in config.perturbation_sizes for g in config.gammas
    ]  # fmt: skip


def perturbation_fit(config: ReproduceConfig, results: dict) -> tuple[list[dict], list[dict]]:
    """Counts per (distribution, size, gamma), and per setting how well they explain the paper's
    symmetric column: the log-likelihood of the paper's counts (of 100) under binomials with our
    rates ((k + 1/2) / (n + 1), so that 0 and n stay possible) and the distance sum |100 k/n - paper|."""
    cells: list[dict[str, Any]] = []
    fits: list[dict[str, Any]] = []
    for dist in PERTURBATIONS:
        for size in config.perturbation_sizes:
            loglik, distance, counts = 0.0, 0.0, []
            for gamma in config.gammas:
                batch = results[f"perturb__{dist}__gamma{float(gamma):g}__p{float(size):g}"]
                k, n = batch.no_solution_episodes, batch.episodes
                low, high = wilson_interval(k, n)
                cells.append({"perturbation": dist, "size": size, "gamma": gamma, "trials": n,
                              "no_solution_episodes": k, "no_solution_low": low * n,
                              "no_solution_high": high * n})  # fmt: skip
                paper = PAPER_TABLE3.get(("symmetric", float(gamma)))
                if paper is not None:
                    rate = (k + 0.5) / (n + 1)
                    loglik += (
                        math.log(math.comb(100, paper)) + paper * math.log(rate) + (100 - paper) * math.log(1 - rate)
                    )
                    distance += abs(100 * k / n - paper)
                counts.append(f"{k}/{n}")
            fits.append({"perturbation": dist, "size": size, "counts": " ".join(counts),
                         "log_likelihood": loglik, "distance": distance})  # fmt: skip
    fits.sort(key=lambda row: -row["log_likelihood"])
    return cells, fits


# ----------------------------------------------------------------------------- report


def _versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "platform": platform.platform()}

    versions["compute"] = backends.best()  # what "auto" runs here
    for name in (
        "cbf-marl",
        "numpy",
        "numba",
        "scipy",
        "qpsolvers",
        "clarabel",
        "pettingzoo",
        "gymnasium",
        "matplotlib",
    ):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _compile_shield(compute: str) -> None:
    """What :func:`_warm_up`'s first process compiles: the shield kernel alone (one filtered
    input of ``paper_2d``, the engine never stepped): the largest kernel, about as long to
    compile as all the others together (measured on an empty cache)."""
    scenario = make_scenario("paper_2d")
    engine = RendezvousEngine(scenario, 1, compute=compute)
    engine.reset([0])
    shield = CBFShield("symmetric", sampled_params(scenario.cbf, scenario.dt, True), compute=compute)
    shield(engine.sense(), scenario.nominal_input(engine.positions, engine.velocities, engine.goals))


def _compile_beside(compute: str, centralized: bool) -> None:
    """What :func:`_warm_up`'s second process compiles while the first compiles the shield: two
    steps of the centralized QP's column (which compile the engine's step and its statistics
    too; without that column, two unfiltered steps), and one step in which two robots pass
    through each other (the collision count's exact closest approach, which each worker would
    otherwise compile on its first collision)."""
    scenario = make_scenario("paper_2d", n_agents=2)
    if centralized:
        run_episodes(scenario, "centralized", seeds=[0], steps=2, compute=compute, cost_every=1)
    else:
        run_episodes(scenario, "none", seeds=[0], steps=2, compute=compute)
    crossing = (np.array([[[-0.1, 0.0], [0.1, 0.0]]]), np.array([[[8.0, 0.0], [-8.0, 0.0]]]))
    run_episodes(scenario, "none", seeds=[0], steps=1, compute=compute, initial_states=crossing)


def _warm_up(config: ReproduceConfig) -> None:
    """Compile (or load) the kernels before the workers start, so that they load them from the
    cache instead of each compiling them, in two processes at once when the cache does not hold
    them yet (numba compiles in one thread): the shield kernel in this one, the engine's step,
    its statistics, the centralized QP's and the collision count's in a second
    (:func:`_compile_beside`), no kernel in both."""
    import multiprocessing

    helper = None
    centralized = bool(config.cost_every or CENTRALIZED in config.schemes)
    compiles = backends.compiles(config.run.compute)  # (the kernel cache is numba's: ask it only then)
    cached = compiles and _compiled.compiled_before("held_closest") and (
        not centralized or _compiled.compiled_before("centralized_qp")
    )  # fmt: skip
    if compiles and not cached:
        context = multiprocessing.get_context("spawn")
        helper = context.Process(target=_compile_beside, args=(config.run.compute, centralized))
        helper.start()
    _compile_shield(config.run.compute)
    if helper is not None:
        helper.join()
        if helper.exitcode != 0:  # the run goes on: each worker compiles what the helper did not
            print(
                f"cbf-marl: the warm-up's second process failed (exit code {helper.exitcode}); the workers "
                "compile the kernels it would have, each on its own",
                file=sys.stderr,
            )


@dataclass
class _Meanwhile:
    """The main process's own work (figures, tables), done while the executor's workers run the
    chunks: each task as soon as the results it needs are in (``needs``: chunk keys), the rest
    after the last; :func:`run_chunks`'s ``meanwhile``. With one worker in this process it all
    runs between the chunks, in the same total time."""

    tasks: list[tuple[frozenset[str], Any]] = field(default_factory=list)

    def add(self, needs: Sequence[Chunk], task) -> None:
        self.tasks.append((frozenset(c.key for c in needs), task))

    def __call__(self, results: dict) -> None:
        while True:
            ready = next(((n, t) for n, t in self.tasks if n <= results.keys()), None)
            if ready is None:
                return
            self.tasks.remove(ready)
            ready[1](results)


def reproduce(config: ReproduceConfig) -> dict:
    """Run everything and write it into ``config.out``. Returns the summary (also ``summary.json``).

    The figures of the single-env experiments (Figs. 2-3, 10-13) are drawn, and Table 3 with
    Figs. 5-7 written, in this process while the executor's workers run the sweeps' chunks."""
    progress = _Progress(config.progress)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    scenario_2d = make_scenario("paper_2d")
    table_chunks = table3_chunks(config)
    sweep_chunks = sensitivity_chunks(config) + perturbation_chunks(config) if config.sweep else []
    chunks = table_chunks + sweep_chunks
    config.run.check_checkpoints(out / "chunks")  # an earlier run's chunks: the error now, not after the warm-up
    progress.say("warming up the compute back end (numba compiles its kernels on a first run: 20-30 s)")
    _warm_up(config)
    executor = config.run.make_executor()
    where = f"{executor.name} executor" + (f", {executor.workers} worker(s)" if hasattr(executor, "workers") else "")
    parts: dict[str, Any] = {}
    meanwhile = _Meanwhile()

    def figures(_results: dict) -> None:
        progress.say("Figs. 2-3 (paper_1d), 10-13 (robot_experiment: noise, delay, lag, saturation) and 12-13 in 2D")
        parts["paper_1d"] = figures_1d(out, seed=config.seed, compute=config.run.compute)
        parts["robot_experiment"] = figures_robot_experiment(out, seed=config.seed, compute=config.run.compute)
        parts["robot_effects"] = robot_effects(out, seed=config.seed, compute=config.run.compute)
        parts["robot_2d"] = figures_robot_2d(out, seed=config.seed, compute=config.run.compute)

    def tables(results: dict) -> None:
        progress.say("Table 3 is in: writing it and Figs. 5-7")
        rows, margins = table3(config, results)
        write_csv(out / "table3.csv", rows, TABLE3_COLUMNS)
        (out / "table3.md").write_text(markdown_table(rows, TABLE3_MD_COLUMNS) + "\n")
        plot_margins(margins["centralized"], out / "fig5_7_centralized_margin.png", scenario_2d.dt)
        plot_margins(margins["decentralized"], out / "fig5_7_decentralized_margin.png", scenario_2d.dt, "decentralized")
        parts["table3"] = rows
        parts["decentralized_below_zero"] = below_zero(margins["decentralized"], scenario_2d.dt)
        if config.cost_every:
            costs = cost_table(rows, margins)
            write_csv(out / "cost_of_decentralization.csv", costs, COST_COLUMNS)
            (out / "cost_of_decentralization.md").write_text(markdown_table(costs, COST_COLUMNS) + "\n")
            plot_cost(margins["cost"], out / "cost_of_decentralization.png", config.cost_every)
            parts["cost_of_decentralization"] = costs

    def sweeps(results: dict) -> None:
        sweep_rows = sensitivity(config, results)
        write_csv(out / "sensitivity.csv", sweep_rows, list(sweep_rows[0]))
        (out / "sensitivity.md").write_text(sweep_markdown(sweep_rows, config) + "\n")
        parts["sensitivity"] = sweep_rows
        cells, fits = perturbation_fit(config, results)
        write_csv(out / "perturbation.csv", cells, list(cells[0]))
        write_csv(out / "perturbation_fit.csv", fits, list(fits[0]))
        parts["perturbation_fit"] = fits

    meanwhile.add([], figures)
    meanwhile.add(table_chunks, tables)
    if config.sweep:
        meanwhile.add(sweep_chunks, sweeps)
    progress.say(
        f"Table 3{' and the sweeps' if config.sweep else ''}: {len(chunks)} chunks, "
        f"{sum(len(c.seeds) for c in chunks)} episodes of {scenario_2d.max_cycles} steps, on the {where}"
    )
    with progress.chunks(chunks):
        results = config.run.run(chunks, out / "chunks", executor=executor, on_result=progress, meanwhile=meanwhile)
    meanwhile(results)  # what is left (all of it when every chunk was resumed)
    progress.say(f"writing report.md to {out}")
    order = ("paper_1d", "robot_experiment", "robot_effects", "robot_2d", "table3", "decentralized_below_zero",
             "cost_of_decentralization", "sensitivity", "perturbation_fit")  # fmt: skip
    summary: dict = {"config": config_record(config), **{key: parts[key] for key in order if key in parts}}
    summary["run_time_s"] = time.perf_counter() - started
    summary["versions"] = _versions()
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    (out / "report.md").write_text(report_markdown(summary, config, summary["table3"]))
    return summary
