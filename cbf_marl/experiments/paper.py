"""The paper's reproduction: Figs. 2-3, 5-7, 10-13, Table 3, and the sensitivity it leaves out.

Every number comes from running the library with recorded seeds. :func:`reproduce` writes
CSV, PNG and Markdown files and a ``report.md`` into one folder.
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

from cbf_marl import _compiled, cbf
from cbf_marl.engine import RendezvousEngine
from cbf_marl.experiments.executors import Chunk, chunk_seeds, concatenate, episode_chunks, make_executor, run_chunks
from cbf_marl.experiments.runner import EpisodeBatch, run_episodes
from cbf_marl.experiments.tables import markdown_table, wilson_interval, write_csv
from cbf_marl.params import COLLISION_TOL
from cbf_marl.scenarios import PERTURBATIONS, Scenario, make_scenario
from cbf_marl.shield import CENTRALIZED, CBFShield, ShieldedEngine

VARIANTS = ("speed_ratio_sum2", "speed_ratio_own", "speed_ratio_own_sum2")
"""Readings of the paper's speed-ratio scheme besides (45) as printed (see :mod:`cbf_marl.schemes`)."""
PAPER_TABLE3 = {
    ("asymmetric", 0.5): 0, ("asymmetric", 1.0): 0, ("asymmetric", 5.0): 0,
    ("speed_ratio", 0.5): 100, ("speed_ratio", 1.0): 100, ("speed_ratio", 5.0): 100,
    ("symmetric", 0.5): 74, ("symmetric", 1.0): 85, ("symmetric", 5.0): 100,
    **{(variant, gamma): 100 for variant in VARIANTS for gamma in (0.5, 1.0, 5.0)},
}  # fmt: skip
"""Table 3 of the paper: episodes with any no-solution out of 100 (each speed-ratio reading is
compared with the paper's speed-ratio column)."""

SCHEMES = ("asymmetric", "speed_ratio", "symmetric", *VARIANTS, CENTRALIZED)
"""Table 3's columns: the paper's three schemes, the speed-ratio readings and the centralized QP
(the reference of the cost of decentralization; not in the paper)."""
PERTURBATION_SIZES = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.02)
"""Initial perturbation stds (m and m/s) of the sweep for the symmetric column."""
ROBOT_EFFECTS: tuple[dict[str, float], ...] = (
    {}, {"control_delay": 1}, {"control_delay": 2}, {"control_delay": 3},
    {"actuator_lag": 0.1}, {"actuator_lag": 0.3}, {"actuator_lag": 0.5},
    {"input_limit": 0.1}, {"input_limit": 0.05}, {"input_limit": 0.02},
)  # fmt: skip
"""What real robots add, swept in ``robot_experiment`` one at a time (delay in 0.1 s steps, lag in s,
saturation in m/s^2)."""
NOISE_LEVELS = (0.0, 0.01, 0.03, 0.1)
"""Sensing-noise std on relative positions (m) swept in ``robot_experiment`` (velocity: twice it, m/s)."""
GAMMAS = (0.5, 1.0, 5.0)
TABLE3_MD_COLUMNS = ["scheme", "gamma", "trials", "no_solution_episodes", "no_solution_95",
                     "paper_no_solution_episodes", "paper_outside_95", "infeasible_step_fraction", "min_distance",
                     "collisions", "success_rate", "pair_violation_fraction", "cost_ratio_median",
                     "cost_ratio_p90"]  # fmt: skip
TABLE3_COLUMNS = ["scheme", "gamma", "trials", "no_solution_episodes", "no_solution_low", "no_solution_high",
                  "paper_no_solution_episodes", "paper_outside_95", "infeasible_step_fraction", "min_distance",
                  "collisions", "collision_episodes", "collision_episodes_low", "collision_episodes_high",
                  "min_centralized_margin", "min_decentralized_margin", "success_rate", "success_low", "success_high",
                  "pair_violation_fraction", "cost_ratio_median", "cost_ratio_p90", "needless_fraction",
                  "cost_steps", "seeds"]  # fmt: skip
COST_COLUMNS = ["scheme", "gamma", "trials", "cost_steps", "comparable_steps", "cost_ratio_median", "cost_ratio_p90",
                "needless_fraction", "pair_violation_fraction"]  # fmt: skip
"""Counts come with 95 % Wilson intervals (``_low``/``_high``, in episodes; success as a rate)."""


@dataclass
class ReproduceConfig:
    """What :func:`reproduce` runs.

    Attributes:
        out: output folder.
        trials: Table 3 episodes per configuration (the paper: 100).
        seed: first seed; Table 3 uses seeds ``seed .. seed + trials - 1`` for every
            configuration, so schemes are compared on the same initial states.
        gammas, schemes: Table 3's grid.
        sweep: run the sensitivity sweep (over ``sweep_schemes``) and the perturbation sweep.
        sweep_trials: episodes per sweep cell.
        radii, perturbations: the sweep's circle radii (m) and initial perturbation sizes (std
            of positions in m and of velocities in m/s).
        perturbation_sizes, perturbation_trials: the symmetric column's sweep over the size and
            distribution of the initial perturbation (with ``sweep``), episodes per cell.
        progress: show progress bars.
        chunk_size: episodes per chunk (a unit of work and of checkpointing); chunk ``c`` takes
            its seeds from the ``c``-th child of ``SeedSequence(seed)``, the same for every
            configuration, so schemes and gammas see the same initial states.
        executor: where chunks run, ``"local"`` or ``"ray"``. ray_address: a Ray cluster (None:
            start one locally). workers: processes of the local executor (None: every CPU this
            process may use; 1: in this process).
        compute: ``"auto"``, ``"numpy"`` or ``"numba"`` (see :data:`cbf_marl.COMPUTES`).
        cost_every: Table 3 measures the cost of decentralization on every this many steps of
            each episode (from its first; 0: never): the centralized QP solved on the side.
        resume: keep the chunks already in ``out/chunks`` from an interrupted run of the same
            configuration and run only the rest.
        overwrite: discard the chunks already in ``out/chunks`` (without it, or ``resume``, a
            folder holding some raises instead of deleting them).
    """

    out: Path = Path("results")
    trials: int = 100
    seed: int = 0
    gammas: Sequence[float] = GAMMAS
    schemes: Sequence[str] = SCHEMES
    sweep: bool = True
    sweep_schemes: Sequence[str] = ("asymmetric", "speed_ratio", "symmetric")
    sweep_trials: int = 20
    radii: Sequence[float] = (0.5, 1.0, 2.0)
    perturbations: Sequence[float] = (0.001, 0.01, 0.05)
    perturbation_sizes: Sequence[float] = PERTURBATION_SIZES
    perturbation_trials: int = 50
    progress: bool = True
    chunk_size: int = 25
    executor: str = "local"
    ray_address: str | None = None
    workers: int | None = None
    compute: str = "auto"
    cost_every: int = 4
    resume: bool = False
    overwrite: bool = False

    @classmethod
    def quick(cls, **changes) -> ReproduceConfig:
        """The README's quick setting: 10 trials, 3 per sweep cell, 5 per perturbation cell, the
        cost of decentralization on every 8th step."""
        return cls(**{"trials": 10, "sweep_trials": 3, "perturbation_trials": 5, "cost_every": 8, **changes})


@dataclass
class _Progress:
    """What :func:`reproduce` is doing, on stderr: a line per phase from the first second, and a
    bar over the chunks weighted by their episodes (every episode has the same length and robots)."""

    enabled: bool
    started: float = field(default_factory=time.perf_counter)
    bar: Any = field(default=None, init=False)

    def say(self, text: str) -> None:
        if self.enabled:
            print(
                f"cbf-marl reproduce [{time.perf_counter() - self.started:5.1f} s]: {text}", file=sys.stderr, flush=True
            )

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


# ----------------------------------------------------------------------------- 1D (Figs. 2-3)


def bounds_run(
    scenario: Scenario, scheme: str, *, seed: int = 0, robot: int = 1, compute: str = "auto"
) -> dict[str, np.ndarray]:
    """One episode with ``u_nom`` from the scenario, recording ``robot``'s input bounds along x.

    Returns arrays over steps: ``time``, ``lower``, ``upper`` (Figs. 2, 3, 10, 11), ``feasible``,
    ``u`` (applied input of ``robot``), ``x`` (every robot's x), and ``gap`` (distance from
    ``robot`` to its nearest neighbour).
    """
    engine = RendezvousEngine(scenario, 1, compute=compute)
    shielded = ShieldedEngine(engine, CBFShield(scheme, scenario.cbf, compute=compute))
    shielded.reset([seed])
    record: dict[str, list] = {k: [] for k in ("time", "lower", "upper", "feasible", "u", "x", "gap")}
    for t in range(scenario.max_cycles):
        u_nom = scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
        record["time"].append(t * scenario.dt)
        record["x"].append(engine.positions[0, :, 0].copy())
        _, out = shielded.step(u_nom)
        assert out is not None  # the engine has a shield
        lower, upper = cbf.input_bounds_1d(out.constraints)
        record["lower"].append(lower[0, robot])
        record["upper"].append(upper[0, robot])
        record["feasible"].append(bool(out.result.feasible[0, robot]))
        record["u"].append(out.u[0, robot, 0])
        dist = np.linalg.norm(engine.positions[0] - engine.positions[0, robot], axis=-1)
        dist[robot] = np.inf
        record["gap"].append(dist.min())
    return {k: np.asarray(v) for k, v in record.items()}


def _crossing(run: dict[str, np.ndarray]) -> tuple[float | None, float | None, int]:
    bad = np.flatnonzero(~run["feasible"])
    if bad.size == 0:
        return None, None, 0
    return float(run["time"][bad[0]]), float(run["time"][bad[-1]]), int(bad.size)


def _plot_bounds(runs: dict[str, dict], path: Path, title: str, ylim: float | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(runs), figsize=(5.5 * len(runs), 3.8), sharey=True)
    for ax, (scheme, run) in zip(np.atleast_1d(axes), runs.items(), strict=True):
        ax.plot(run["time"], run["upper"], color="tab:red", label="upper bound")
        ax.plot(run["time"], run["lower"], color="tab:blue", label="lower bound")
        crossed = ~run["feasible"]
        if crossed.any():
            ax.fill_between(
                run["time"], run["lower"], run["upper"], where=crossed, color="orange", alpha=0.4, label="no solution"
            )
        ax.set_title(f"{scheme}")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        if ylim is not None:
            ax.set_ylim(-ylim, ylim)
    np.atleast_1d(axes)[0].set_ylabel("input bound of the centre robot")
    np.atleast_1d(axes)[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _bounds_csv(path: Path, runs: dict[str, dict]) -> None:
    rows = []
    for scheme, run in runs.items():
        for k in range(run["time"].size):
            row = {
                "scheme": scheme,
                "time": run["time"][k],
                "lower": run["lower"][k],
                "upper": run["upper"][k],
                "feasible": int(run["feasible"][k]),
                "u": run["u"][k],
                "gap": run["gap"][k],
            }
            row.update({f"x{i}": v for i, v in enumerate(run["x"][k])})
            rows.append(row)
    write_csv(path, rows, list(rows[0]))


def figures_1d(out: Path, seed: int = 0, compute: str = "auto") -> dict:
    """Figs. 2-3: the centre robot's bounds in ``paper_1d``, symmetric beside asymmetric."""
    scenario = make_scenario("paper_1d")
    runs = {s: bounds_run(scenario, s, seed=seed, compute=compute) for s in ("symmetric", "asymmetric")}
    _plot_bounds(runs, out / "fig2_3_bounds_1d.png", "paper_1d: robot 2's input bounds (Figs. 2 and 3)", ylim=60)
    _bounds_csv(out / "fig2_3_bounds_1d.csv", runs)
    summary = {}
    for scheme, run in runs.items():
        first, last, steps = _crossing(run)
        summary[scheme] = {
            "first_no_solution_time": first,
            "last_no_solution_time": last,
            "no_solution_steps": steps,
            "min_gap": float(run["gap"].min()),
        }
    return summary


def figures_robot_experiment(out: Path, seed: int = 0, compute: str = "auto") -> dict[str, Any]:
    """Figs. 10-13: the rail experiment with sensing noise, symmetric and asymmetric."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenario = make_scenario("robot_experiment")
    runs = {s: bounds_run(scenario, s, seed=seed, compute=compute) for s in ("symmetric", "asymmetric")}
    _plot_bounds(
        runs,
        out / "fig10_11_bounds_robot_experiment.png",
        f"robot_experiment: centre robot's bounds, sensing noise {scenario.position_noise} m, "
        f"{scenario.velocity_noise} m/s (Figs. 10, 11)",
        ylim=1.0,
    )
    _bounds_csv(out / "fig10_11_bounds_robot_experiment.csv", runs)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    summary: dict[str, Any] = {}
    for ax, (scheme, run) in zip(axes, runs.items(), strict=True):
        ax.plot(run["time"], run["gap"], color="black")
        ax.axhline(scenario.cbf.r_s, color="tab:red", ls="--", label="r_s")
        k = int(np.argmin(run["gap"]))
        ax.plot(run["time"][k], run["gap"][k], "o", color="tab:orange", label=f"closest {run['gap'][k]:.3f} m")
        ax.set_title(scheme)
        ax.set_xlabel("time (s)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        first, last, steps = _crossing(run)
        summary[scheme] = {
            "closest_approach": float(run["gap"].min()),
            "no_solution_steps": steps,
            "first_no_solution_time": first,
            "positions_at_closest": run["x"][k].tolist(),
        }
    axes[0].set_ylabel("centre robot to nearest robot (m)")
    fig.suptitle("robot_experiment: closest approach (Figs. 12, 13)")
    fig.tight_layout()
    fig.savefig(out / "fig12_13_closest_approach.png", dpi=120)
    plt.close(fig)
    noise_rows = []
    for noise in NOISE_LEVELS:  # the paper does not give the LiDAR's noise: sweep it
        noisy = scenario.replace(position_noise=noise, velocity_noise=2 * noise)
        for scheme in ("symmetric", "asymmetric"):
            run = bounds_run(noisy, scheme, seed=seed, compute=compute)
            noise_rows.append(
                {
                    "scheme": scheme,
                    "position_noise": noise,
                    "velocity_noise": 2 * noise,
                    "no_solution_steps": int((~run["feasible"]).sum()),
                    "closest_approach": float(run["gap"].min()),
                }
            )
    write_csv(out / "robot_experiment_noise.csv", noise_rows, list(noise_rows[0]))
    summary["noise_sweep"] = noise_rows
    return summary


# ----------------------------------------------------------------------------- Table 3, Figs. 5-7


def _table_row(batch: EpisodeBatch, seeds: str) -> dict:
    n = batch.episodes
    no_solution = batch.no_solution_episodes
    low, high = wilson_interval(no_solution, n)
    collided = int((batch.collisions > 0).sum())
    collided_low, collided_high = wilson_interval(collided, n)
    successes = int(batch.success.sum())
    success_low, success_high = wilson_interval(successes, n)
    paper = PAPER_TABLE3.get((batch.scheme, batch.gamma))
    outside = "" if paper is None else ("yes" if not low <= paper / 100 <= high else "no")
    return {
        "scheme": batch.scheme,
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
        "success_low": success_low,
        "success_high": success_high,
        "pair_violation_fraction": batch.pair_violation_fraction,
        "cost_ratio_median": batch.cost_quantile(0.5),
        "cost_ratio_p90": batch.cost_quantile(0.9),
        "needless_fraction": batch.needless_fraction,
        "cost_steps": int(batch.cost_steps.sum()),
        "seeds": seeds,
    }


def table3_chunks(config: ReproduceConfig) -> list[Chunk]:
    """Table 3's work: every (gamma, scheme) in chunks of ``chunk_size`` episodes."""
    seeds = episode_chunks(config.seed, config.trials, config.chunk_size)
    return [
        Chunk(key=f"table3__{scheme}__gamma{float(gamma):g}__{c:03d}", scenario="paper_2d", scheme=scheme,
              seeds=tuple(seeds[c]), changes={"gamma": float(gamma)},
              run_kwargs={"compute": config.compute, "cost_every": config.cost_every})
        for gamma in config.gammas for scheme in config.schemes for c in range(len(seeds))
    ]  # fmt: skip


def table3(config: ReproduceConfig, results: dict) -> tuple[list[dict], dict]:
    """Table 3 and the per-step margins of Figs. 5-7 (``{"centralized" | "decentralized":
    {(scheme, gamma): (episodes, steps)}}``, and ``"cost"``: ``{(scheme, gamma): ratios}``, the
    comparable cost-of-decentralization samples), from the chunks' results."""
    rows: list[dict] = []
    margins: dict[str, dict] = {"centralized": {}, "decentralized": {}, "cost": {}}
    chunks = table3_chunks(config)
    for gamma in config.gammas:
        for scheme in config.schemes:
            parts = [c for c in chunks if c.scheme == scheme and c.changes["gamma"] == float(gamma)]
            batch = concatenate([results[c.key] for c in parts])
            rows.append(
                _table_row(batch, f"SeedSequence({config.seed}), {len(parts)} chunk(s) of {len(parts[0].seeds)}")
            )
            margins["centralized"][(scheme, float(gamma))] = batch.centralized_margin
            margins["decentralized"][(scheme, float(gamma))] = batch.decentralized_margin
            margins["cost"][(scheme, float(gamma))] = batch.cost_ratio[np.isfinite(batch.cost_ratio)]
    return rows, margins


def cost_table(rows: list[dict], margins: dict) -> list[dict]:
    """The cost of decentralization of every Table 3 column (:data:`COST_COLUMNS`)."""
    return [
        {**{key: row[key] for key in COST_COLUMNS if key in row},
         "comparable_steps": int(margins["cost"][(row["scheme"], float(row["gamma"]))].size)}
        for row in rows
    ]  # fmt: skip


def _plot_cost(samples: dict, path: Path, every: int) -> None:
    """Per gamma, the distribution of the cost ratio of every scheme (empirical CDFs, log x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gammas = sorted({g for _, g in samples})
    schemes = [s for s in SCHEMES if any((s, g) in samples for g in gammas)]
    fig, axes = plt.subplots(1, len(gammas), figsize=(4.4 * len(gammas), 3.6), squeeze=False, sharey=True)
    for ax, gamma in zip(axes[0], gammas, strict=True):
        for colour, scheme in enumerate(schemes):  # one colour per scheme in every panel
            values = np.sort(samples.get((scheme, gamma), np.empty(0)))
            if values.size:
                ax.step(values, np.arange(1, values.size + 1) / values.size, where="post", label=scheme, lw=1.2,
                        color=f"C{colour}")  # fmt: skip
        ax.set_xscale("log")
        ax.axvline(1.0, color="black", lw=0.8)
        ax.set_title(f"gamma = {gamma:g}", fontsize=10)
        ax.set_xlabel("correction of the scheme / centralized")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("fraction of steps")
    handles = {h.get_label(): h for ax in axes[0] for h in ax.get_lines() if not h.get_label().startswith("_")}
    order = [s for s in schemes if s in handles]
    axes[0, -1].legend([handles[s] for s in order], order, fontsize=7, loc="lower right")
    fig.suptitle(f"Cost of decentralization, paper_2d, every {every}th step of every Table 3 episode")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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


_MARGIN_LABELS = {
    "centralized": ("min over pairs of (10)", "Centralized condition (10) with applied inputs (Figs. 5-7)"),
    "decentralized": (
        "min over robots, rows of b - a.u",
        "Each robot's decentralized constraint (42)/(17)/(44) with its applied input (the paper's Figs. 5-7)",
    ),
}


def _plot_margins(margins: dict, path: Path, dt: float, kind: str = "centralized") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    schemes = sorted({s for s, _ in margins}, key=SCHEMES.index)
    gammas = sorted({g for _, g in margins})
    fig, axes = plt.subplots(
        len(schemes), len(gammas), figsize=(4 * len(gammas), 2.8 * len(schemes)), sharex=True, squeeze=False
    )
    for r, scheme in enumerate(schemes):
        for c, gamma in enumerate(gammas):
            ax = axes[r, c]
            values = margins[(scheme, gamma)]
            t = np.arange(values.shape[1]) * dt
            ax.plot(t, values.T, lw=0.6, alpha=0.5)
            ax.axhline(0.0, color="black", lw=0.8)
            ax.set_yscale("symlog", linthresh=1e-3)
            ax.set_title(f"{scheme}, gamma = {gamma:g}", fontsize=9)
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel(_MARGIN_LABELS[kind][0], fontsize=8)
            if r == len(schemes) - 1:
                ax.set_xlabel("time (s)")
    fig.suptitle(f"{_MARGIN_LABELS[kind][1]}, every trial overlaid")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
              run_kwargs={"compute": config.compute})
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


def _sweep_markdown(rows: list[dict], config: ReproduceConfig) -> str:
    parts = []
    for scheme in config.sweep_schemes:
        header = ["gamma \\ (radius, perturbation)"] + [
            f"({r:g}, {p:g})" for r in config.radii for p in config.perturbations
        ]
        lines = [
            f"**{scheme}**: episodes with any no-solution out of {config.sweep_trials}",
            "",
            "| " + " | ".join(header) + " |",
            "|" + "---|" * len(header),
        ]
        for gamma in config.gammas:
            cells = [str(r["no_solution_episodes"]) for r in rows if r["scheme"] == scheme and r["gamma"] == gamma]
            lines.append(f"| {gamma:g} | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


# ----------------------------------------------------------------------------- the unstated perturbation


def perturbation_chunks(config: ReproduceConfig) -> list[Chunk]:
    """The symmetric column at every gamma for each size and distribution of the initial
    perturbation, all cells on the same seeds (the first child of ``SeedSequence(seed + 2)``)."""
    seeds = tuple(chunk_seeds(config.seed + 2, 1, config.perturbation_trials)[0])
    return [
        Chunk(key=f"perturb__{dist}__gamma{float(g):g}__p{float(size):g}", scenario="paper_2d", scheme="symmetric",
              seeds=seeds, changes={"gamma": float(g), "position_perturbation": float(size),
                                    "velocity_perturbation": float(size), "perturbation": dist},
              run_kwargs={"compute": config.compute})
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


# ----------------------------------------------------------------------------- what real robots add


def robot_effects(out: Path, seed: int = 0, compute: str = "auto") -> list[dict]:
    """The rail experiment with a control delay, an actuator lag or input saturation (one at a
    time, :data:`ROBOT_EFFECTS`): closest approach and no-solution steps of both schemes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = make_scenario("robot_experiment")
    r_s = base.cbf.r_s
    rows = []
    for effect in ROBOT_EFFECTS:
        label = ", ".join(f"{k} = {v:g}" for k, v in effect.items()) or "none"
        for scheme in ("symmetric", "asymmetric"):
            run = bounds_run(base.replace(**effect), scheme, seed=seed, compute=compute)
            closest = float(run["gap"].min())
            rows.append({"effect": label, "scheme": scheme, "closest_approach": closest,
                         "breach": closest < r_s - COLLISION_TOL,
                         "no_solution_steps": int((~run["feasible"]).sum())})  # fmt: skip
    write_csv(out / "robot_experiment_effects.csv", rows, list(rows[0]))
    labels: list[str] = list(dict.fromkeys(str(r["effect"]) for r in rows))
    fig, ax = plt.subplots(figsize=(11, 3.8))
    x = np.arange(len(labels))
    for k, scheme in enumerate(("symmetric", "asymmetric")):
        values = [r["closest_approach"] for r in rows if r["scheme"] == scheme]
        ax.bar(x + (k - 0.5) * 0.38, values, width=0.38, label=scheme)
    ax.axhline(r_s, color="tab:red", ls="--", label="r_s")
    ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0.0, None)
    ax.set_ylabel("closest approach of the centre robot (m)")
    ax.set_title("robot_experiment with a control delay (steps of 0.1 s), an actuator lag (s) or saturation (m/s^2)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fig12_13_robot_effects.png", dpi=120)
    plt.close(fig)
    return rows


# ----------------------------------------------------------------------------- report


def _versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "platform": platform.platform()}

    versions["compute"] = "numba kernels" if _compiled.HAVE_NUMBA else "numpy"  # what "auto" runs here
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


def reproduce(config: ReproduceConfig) -> dict:
    """Run everything and write it into ``config.out``. Returns the summary (also ``summary.json``)."""
    progress = _Progress(config.progress)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    scenario_2d = make_scenario("paper_2d")
    chunks = table3_chunks(config)
    if config.sweep:
        chunks += sensitivity_chunks(config) + perturbation_chunks(config)
    progress.say("warming up the compute back end (numba compiles its kernels on a first run: a few seconds)")
    run_episodes(scenario_2d, "symmetric", seeds=[0], steps=2, compute=config.compute)  # compiles here, once
    executor = make_executor(config.executor, config.ray_address, workers=config.workers)
    where = f"{config.executor} executor" + (f", {executor.workers} worker(s)" if config.executor == "local" else "")
    summary: dict = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(config).items()}}
    progress.say("Figs. 2-3 (paper_1d) and 10-13 (robot_experiment: sensing noise, delay, lag, saturation)")
    summary["paper_1d"] = figures_1d(out, seed=config.seed, compute=config.compute)
    summary["robot_experiment"] = figures_robot_experiment(out, seed=config.seed, compute=config.compute)
    summary["robot_effects"] = robot_effects(out, seed=config.seed, compute=config.compute)
    progress.say(
        f"Table 3{' and the sweeps' if config.sweep else ''}: {len(chunks)} chunks, "
        f"{sum(len(c.seeds) for c in chunks)} episodes of {scenario_2d.max_cycles} steps, on the {where}"
    )
    with progress.chunks(chunks):
        results = run_chunks(
            chunks,
            executor,
            checkpoint_dir=out / "chunks",
            resume=config.resume,
            overwrite=config.overwrite,
            on_result=progress,
        )
    progress.say(f"writing the tables, Figs. 5-7 and report.md to {out}")
    rows, margins = table3(config, results)
    write_csv(out / "table3.csv", rows, TABLE3_COLUMNS)
    (out / "table3.md").write_text(markdown_table(rows, TABLE3_MD_COLUMNS) + "\n")
    _plot_margins(margins["centralized"], out / "fig5_7_centralized_margin.png", scenario_2d.dt)
    _plot_margins(margins["decentralized"], out / "fig5_7_decentralized_margin.png", scenario_2d.dt, "decentralized")
    summary["table3"] = rows
    summary["decentralized_below_zero"] = below_zero(margins["decentralized"], scenario_2d.dt)
    if config.cost_every:
        costs = cost_table(rows, margins)
        write_csv(out / "cost_of_decentralization.csv", costs, COST_COLUMNS)
        (out / "cost_of_decentralization.md").write_text(markdown_table(costs, COST_COLUMNS) + "\n")
        _plot_cost(margins["cost"], out / "cost_of_decentralization.png", config.cost_every)
        summary["cost_of_decentralization"] = costs
    if config.sweep:
        sweep_rows = sensitivity(config, results)
        write_csv(out / "sensitivity.csv", sweep_rows, list(sweep_rows[0]))
        (out / "sensitivity.md").write_text(_sweep_markdown(sweep_rows, config) + "\n")
        summary["sensitivity"] = sweep_rows
        cells, fits = perturbation_fit(config, results)
        write_csv(out / "perturbation.csv", cells, list(cells[0]))
        write_csv(out / "perturbation_fit.csv", fits, list(fits[0]))
        summary["perturbation_fit"] = fits
    summary["run_time_s"] = time.perf_counter() - started
    summary["versions"] = _versions()
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    (out / "report.md").write_text(_report(summary, config, rows))
    return summary


def _report(summary: dict, config: ReproduceConfig, rows: list[dict]) -> str:
    one_d = summary["paper_1d"]
    rail = summary["robot_experiment"]
    sc2: Any = make_scenario("paper_2d")
    sc1 = make_scenario("paper_1d")
    rex: Any = make_scenario("robot_experiment")

    def when(entry):
        if entry["first_no_solution_time"] is None:
            return "never"
        return (
            f"from t = {entry['first_no_solution_time']:.3f} s to {entry['last_no_solution_time']:.3f} s "
            f"({entry['no_solution_steps']} steps)"
        )

    lines = [
        "# cbf-marl: reproduction of Etchu, Origane and Kurabayashi",
        "",
        f"Run time {summary['run_time_s']:.1f} s. Command: `cbf-marl reproduce --out {config.out}"
        f"{' --quick' if config.trials == 10 and config.sweep_trials == 3 else ''} --seed {config.seed}`"
        f" (trials {config.trials}, sweep trials {config.sweep_trials}, executor {config.executor},"
        f" compute {config.compute}).",
        "",
        "## paper_1d: the symmetric squeeze (Figs. 2, 3)",
        "",
        f"Parameters: r_s = {sc1.cbf.r_s}, gamma = {sc1.cbf.gamma}, T_c = {sc1.cbf.t_c}, dt = {sc1.dt}, "
        f"{sc1.max_cycles} steps, u_nom = 0; robots at x = -10, 0, 10 with v = 5, 0, -5.",
        "",
        f"- symmetric: robot 2 (`robot_1`) has no solution {when(one_d['symmetric'])}.",
        f"- asymmetric: {when(one_d['asymmetric'])}; closest gap {one_d['asymmetric']['min_gap']:.6f} m "
        f"(r_s = {sc1.cbf.r_s}).",
        "",
        "The paper's Fig. 2 shows the bounds crossing between t = 1.5 and 3 s. Here they cross at the same "
        "time, and the crossing then shrinks exponentially as the outer robots brake, staying above the "
        "1e-6 tolerance longer than it is visible at the paper's plot scale.",
        "",
        "![bounds](fig2_3_bounds_1d.png)",
        "",
        "## paper_2d: Table 3",
        "",
        f"{sc2.n_agents} robots on a circle of radius {sc2.radius} m (not given in the paper), PD k = {sc2.k}, "
        f"c = {sc2.c}, r_s = {sc2.cbf.r_s}, T_c = {sc2.cbf.t_c}, dt = {sc2.dt}, {sc2.max_cycles} steps; initial "
        f"positions and velocities perturbed by Gaussian noise of std {sc2.position_perturbation} m and "
        f"{sc2.velocity_perturbation} m/s (not given in the paper). Seeds from SeedSequence({config.seed}), "
        f"chunks of {min(config.chunk_size, config.trials)} episodes, the same initial states for every scheme "
        "and gamma. "
        f"Collisions: robot pairs that came closer than r_s - {COLLISION_TOL:g} m.",
        "",
        markdown_table(rows, TABLE3_MD_COLUMNS),
        "",
        "The asymmetric column is the paper's: no no-solution at any gamma, and no pair closer than r_s beyond "
        "the zero-order hold's round-off. The symmetric and speed-ratio counts depend on what the paper leaves "
        "open (circle radius, perturbation size, which reading of (45)); see below. `no_solution_95` is the "
        "95 % Wilson interval of our count; `paper_outside_95` says whether the paper's count lies outside it "
        "(the paper's count is a sample of 100 too, so this is a screen, not a test).",
        "",
        *_table3_findings(summary, rows),
        "",
        "![margins](fig5_7_centralized_margin.png)",
        "",
        'The paper plots "the minimum constraint inequality (42)": each robot\'s own rows, `b_ij - a_ij . u_i`, '
        "with its applied input. Per robot it is >= 0 whenever its QP had a solution, and below zero exactly where "
        "the robot's input came from the fallback. Where each scheme goes below zero (over every episode):",
        "",
        markdown_table(
            summary["decentralized_below_zero"],
            [
                "scheme",
                "gamma",
                "episodes_below_zero",
                "episodes",
                "step_fraction_below_zero",
                "earliest_time_below_zero",
                "lowest",
            ],
        ),  # fmt: skip
        "",
        "![decentralized margins](fig5_7_decentralized_margin.png)",
        "",
        *_cost_section(summary, config),
        "## robot_experiment (Figs. 10-13)",
        "",
        f"r_s = {rex.cbf.r_s} m, T_c = {rex.cbf.t_c}, gamma = {rex.cbf.gamma}, dt = {rex.dt} s, outer robots "
        f"start {rex.gap} m from the centre at {rex.speed} m/s with u_nom = {rex.push} m/s^2; sensing noise "
        f"std {rex.position_noise} m and {rex.velocity_noise} m/s (seed {config.seed}).",
        "",
        f"- symmetric: closest approach {rail['symmetric']['closest_approach']:.4f} m, "
        f"{rail['symmetric']['no_solution_steps']} no-solution steps.",
        f"- asymmetric: closest approach {rail['asymmetric']['closest_approach']:.4f} m, "
        f"{rail['asymmetric']['no_solution_steps']} no-solution steps.",
        "",
        "![rail bounds](fig10_11_bounds_robot_experiment.png)",
        "",
        "![closest](fig12_13_closest_approach.png)",
        "",
        f"The paper gives neither the sensing noise nor the rail gap or duration; closest approach and "
        f"no-solution steps of the centre robot over {rex.max_cycles} steps as the noise grows (velocity noise "
        f"twice the position noise, in m/s):",
        "",
        markdown_table(rail["noise_sweep"], ["scheme", "position_noise", "no_solution_steps", "closest_approach"]),
        "",
        *_robot_effect_findings(summary["robot_effects"], rex.cbf.r_s),
        "",
    ]
    if "sensitivity" in summary:
        lines += [
            "## Sensitivity: what the paper leaves open",
            "",
            f"Episodes with any no-solution out of {config.sweep_trials} per cell, the same seeds (from "
            f"SeedSequence({config.seed + 1})) in every cell; perturbation = std of initial positions (m) and "
            "velocities (m/s). Full numbers in `sensitivity.csv`.",
            "",
            _sweep_markdown(summary["sensitivity"], config),
            "",
            *_perturbation_findings(summary["perturbation_fit"], config),
            "",
        ]
    lines += ["## Versions", "", "```", json.dumps(summary["versions"], indent=2), "```", ""]
    return "\n".join(lines)


_READING_WEIGHTS = {  # w2_ij of each reading, in Markdown (escaped bars)
    "speed_ratio": r"\|v_j\| / (\|v_i\| + \|v_j\|), sum 1 (as printed)",
    "speed_ratio_sum2": r"2 \|v_j\| / (\|v_i\| + \|v_j\|), sum 2",
    "speed_ratio_own": r"\|v_i\| / (\|v_i\| + \|v_j\|), sum 1",
    "speed_ratio_own_sum2": r"2 \|v_i\| / (\|v_i\| + \|v_j\|), sum 2",
}


def _cost_section(summary: dict, config: ReproduceConfig) -> list[str]:
    """The cost of decentralization over the Table 3 episodes (not in the paper)."""
    costs = summary.get("cost_of_decentralization")
    if not costs:
        return []
    return [
        "## The cost of decentralization (not in the paper)",
        "",
        f"On every {config.cost_every}th step of every Table 3 episode the centralized QP (one QP over all 40 "
        "inputs, subject to (10) for every pair: not decentralized) was solved on the state the scheme had "
        "reached, and the scheme's total correction `sum_i |u_i - u_nom_i|^2` divided by the centralized one. "
        "`comparable_steps` are the steps where the centralized QP corrects anything (else the ratio has no "
        "denominator; `needless_fraction`: steps where only the scheme corrected). A scheme whose inputs keep "
        "(10) for every pair costs at least the optimum (ratio >= 1); `pair_violation_fraction` is the "
        "fraction of steps where the applied inputs broke (10) for some pair. The `centralized` row is the "
        "reference itself.",
        "",
        markdown_table(costs, COST_COLUMNS),
        "",
        "![cost of decentralization](cost_of_decentralization.png)",
        "",
    ]


def _table3_findings(summary: dict, rows: list[dict]) -> list[str]:
    """The paragraphs on the uncertainty and on the speed-ratio readings, from the numbers."""
    compared = [r for r in rows if r["paper_outside_95"]]
    outside = [
        f"{r['scheme']} at gamma {r['gamma']:g} ({r['no_solution_episodes']} vs {r['paper_no_solution_episodes']})"
        for r in compared
        if r["paper_outside_95"] == "yes"
    ]
    lines = [
        f"**Uncertainty.** {len(outside)} of {len(compared)} cells differ from the paper beyond our 95 % "
        f"interval: {', '.join(outside) or 'none'}.",
        "",
    ]
    readings = [s for s in _READING_WEIGHTS if any(r["scheme"] == s for r in rows)]
    if len(readings) < 2:
        return lines
    counts = {s: [r for r in rows if r["scheme"] == s] for s in readings}
    distance = {s: sum(abs(100 * r["no_solution_episodes"] / r["trials"] - 100) for r in counts[s]) for s in readings}
    nearest = min(distance.values())
    best = [s for s in readings if distance[s] == nearest]
    gammas = " | ".join(f"gamma {r['gamma']:g}" for r in counts[readings[0]])
    lines += [
        "**Which reading of the speed-ratio scheme gives the paper's 100 / 100 / 100?** Episodes with any "
        "no-solution per gamma (distance: the sum over gammas of |100 k/n - 100|):",
        "",
        f"| reading | w2_ij | {gammas} | distance |",
        "|---|---|" + "---|" * len(counts[readings[0]]) + "---|",
    ]
    for s in readings:
        cells = " | ".join(f"{r['no_solution_episodes']}/{r['trials']}" for r in counts[s])
        lines.append(f"| {s} | {_READING_WEIGHTS[s]} | {cells} | {distance[s]:.0f} |")
    names = " and ".join(f"`{s}`" for s in best)
    exchanged = ""
    if all("own" in s for s in best):
        exchanged = " (the speeds of (45) exchanged: the faster robot of a pair gets the looser row)"
    lines += [
        "",
        f"Closest to the paper: {names}{exchanged}. A hypothesis, not a fact about the authors' code: the "
        f"paper's speed-ratio column is consistent with {names}, and not with (45) as printed at our "
        "perturbation. Rescaling the weights to add to 2, as (41) requires, is the same as doubling gamma "
        "(`speed_ratio_sum2` at gamma is `speed_ratio` at 2 gamma), so it only moves the counts along the gamma axis.",
    ]
    return lines


def _perturbation_findings(fits: list[dict], config: ReproduceConfig) -> list[str]:
    top = fits[:3]
    return [
        "## The perturbation the paper did not state",
        "",
        f"The symmetric column for each size (std, m and m/s) and distribution of the initial perturbation, "
        f"{config.perturbation_trials} episodes per cell on the same seeds (SeedSequence({config.seed + 2})); "
        "full counts with 95 % intervals in `perturbation.csv`, every setting's fit in `perturbation_fit.csv`. "
        "The fit is the log-likelihood of the paper's 74 / 85 / 100 (of 100) under binomials with our rates "
        "((k + 1/2) / (n + 1)), and the distance sum |100 k/n - paper|. Best settings:",
        "",
        markdown_table(top, ["perturbation", "size", "counts", "log_likelihood", "distance"]),
        "",
        f"Finding: the paper's symmetric counts are best explained by a {top[0]['perturbation']} perturbation of "
        f"about {top[0]['size']:g} (m, m/s) here; the defaults are not changed to match the paper.",
    ]


def _robot_effect_findings(rows: list[dict], r_s: float) -> list[str]:
    breached = {s: [r["effect"] for r in rows if r["scheme"] == s and r["breach"]] for s in ("symmetric", "asymmetric")}
    return [
        "### What real robots add: delay, actuator lag, saturation",
        "",
        "The same rail experiment with one effect at a time (a control delay in steps of 0.1 s, a first-order "
        "actuator lag in s, saturation of the applied input in m/s^2; the filter knows none of them). Theorem 2 "
        "assumes none of them. `breach`: closer than r_s - 1e-6.",
        "",
        markdown_table(rows, ["effect", "scheme", "closest_approach", "breach", "no_solution_steps"]),
        "",
        f"Symmetric breaches r_s = {r_s} m with: {', '.join(breached['symmetric']) or 'none of these'}; "
        f"asymmetric with: {', '.join(breached['asymmetric']) or 'none of these'}.",
        "",
        "![effects](fig12_13_robot_effects.png)",
    ]
