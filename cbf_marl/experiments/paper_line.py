"""The paper's runs on a line: Figs. 2-3 (``paper_1d``), Figs. 10-13 (the rail experiment) and
what real robots add on the rail (a control delay, an actuator lag, input saturation).

Each records one robot's input bounds along x over an episode (:func:`bounds_run`); the
reproduction (:func:`cbf_marl.experiments.paper.reproduce`) calls the three figure functions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cbf_marl import cbf
from cbf_marl.engine import RendezvousEngine
from cbf_marl.experiments.paper_plots import plot_bounds
from cbf_marl.experiments.paper_setup import NOISE_LEVELS, ROBOT_EFFECTS
from cbf_marl.experiments.tables import write_csv
from cbf_marl.params import collision_limit
from cbf_marl.scenarios import Scenario, make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine

__all__ = ["bounds_run", "figures_1d", "figures_robot_2d", "figures_robot_experiment", "robot_effects"]


# ----------------------------------------------------------------------------- 1D (Figs. 2-3)


def bounds_run(
    scenario: Scenario, scheme: str, *, seed: int = 0, robot: int = 1, compute: str = "auto"
) -> dict[str, np.ndarray]:
    """One episode with ``u_nom`` from the scenario, recording ``robot``'s input bounds along x.

    Returns arrays over steps: ``time``, ``lower``, ``upper`` (Figs. 2, 3, 10, 11), ``feasible``,
    ``u`` (applied input of ``robot``), ``x`` (every robot's x), and ``gap`` (closest approach of
    ``robot`` to its nearest neighbour over each step, between the samples too).
    """
    engine = RendezvousEngine(scenario, 1, compute=compute)
    shielded = ShieldedEngine(engine, CBFShield(scheme, scenario.cbf, compute=compute))
    shielded.reset([seed])
    record: dict[str, list] = {k: [] for k in ("time", "lower", "upper", "feasible", "u", "x", "gap")}
    for t in range(scenario.max_cycles):
        u_nom = scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
        record["time"].append(t * scenario.dt)
        record["x"].append(engine.positions[0, :, 0].copy())
        result, out = shielded.step(u_nom)
        assert out is not None  # the engine has a shield
        lower, upper = cbf.input_bounds_1d(out.constraints)
        record["lower"].append(lower[0, robot])
        record["upper"].append(upper[0, robot])
        record["feasible"].append(bool(out.result.feasible[0, robot]))
        record["u"].append(out.u[0, robot, 0])
        record["gap"].append(result.nearest_distance[0, robot])  # the closest approach over the step
    return {k: np.asarray(v) for k, v in record.items()}


def _crossing(run: dict[str, np.ndarray]) -> tuple[float | None, float | None, int]:
    bad = np.flatnonzero(~run["feasible"])
    if bad.size == 0:
        return None, None, 0
    return float(run["time"][bad[0]]), float(run["time"][bad[-1]]), int(bad.size)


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
    plot_bounds(runs, out / "fig2_3_bounds_1d.png", "paper_1d: robot 2's input bounds (Figs. 2 and 3)", ylim=60)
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
    plot_bounds(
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


def figures_robot_2d(out: Path, seed: int = 0, compute: str = "auto") -> dict[str, Any]:
    """Figs. 12-13 in 2D (the paper's future work): Section 6's robots without the rails
    (``robot_2d``: the centre robot squeezed by three, with the LiDAR's noise), symmetric beside
    asymmetric, as the paper's filter (its rows (10), no liveness method): each scheme's paths
    with the robots drawn at the closest approach, and the centre robot's closest approach."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenario = make_scenario("robot_2d")
    r_s = scenario.cbf.r_s
    fig, axes = plt.subplots(2, 2, figsize=(10, 8.6), gridspec_kw={"height_ratios": [2.2, 1]})
    summary: dict[str, Any] = {}
    for col, scheme in enumerate(("symmetric", "asymmetric")):
        engine = RendezvousEngine(scenario, 1, compute=compute)
        shielded = ShieldedEngine(engine, CBFShield(scheme, scenario.cbf, compute=compute))
        shielded.reset([seed])
        paths, gaps, infeasible = [engine.positions[0].copy()], [], 0
        for _ in range(scenario.max_cycles):
            result, out_step = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
            assert out_step is not None  # the engine has a shield
            paths.append(engine.positions[0].copy())
            gaps.append(result.nearest_distance[0, 0])  # the centre robot, between the samples too
            infeasible += int((~out_step.result.feasible[0]).sum())
        path, gap = np.asarray(paths), np.asarray(gaps)
        k = int(np.argmin(gap))
        ax = axes[0, col]
        for i in range(scenario.n_agents):
            ax.plot(path[:, i, 0], path[:, i, 1], lw=1)
            ax.add_patch(plt.Circle(tuple(path[k + 1, i]), r_s / 2, fill=False, color=f"C{i}"))
        ax.set_aspect("equal")
        ax.set_title(f"{scheme}: closest approach {gap[k]:.3f} m at t = {(k + 1) * scenario.dt:.1f} s")
        ax.grid(alpha=0.3)
        ax = axes[1, col]
        ax.plot(np.arange(1, gap.size + 1) * scenario.dt, gap, color="black")
        ax.axhline(r_s, color="tab:red", ls="--", label="r_s")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("centre robot to nearest (m)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        summary[scheme] = {"closest_approach": float(gap.min()), "no_solution_steps": infeasible,
                           "positions_at_closest": path[k + 1].tolist()}  # fmt: skip
    fig.suptitle(f"robot_2d: Section 6's robots without the rails, {scenario.n_agents} robots (Figs. 12, 13 in 2D)")
    fig.tight_layout()
    fig.savefig(out / "fig12_13_robot_2d.png", dpi=110)
    plt.close(fig)
    return summary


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
                         "breach": closest < collision_limit(r_s),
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
