"""The reproduction's ``report.md``: the prose around the tables and figures, from a run's summary.

Nothing here runs an episode: every number comes from the summary :func:`cbf_marl.experiments.paper.reproduce`
computed and the scenarios' parameters.
"""

from __future__ import annotations

import json
from typing import Any

from cbf_marl.experiments.paper_setup import COST_COLUMNS, TABLE3_MD_COLUMNS, ReproduceConfig
from cbf_marl.experiments.tables import markdown_table
from cbf_marl.params import COLLISION_TOL
from cbf_marl.scenarios import make_scenario


def report_markdown(summary: dict, config: ReproduceConfig, rows: list[dict]) -> str:
    """``report.md``: every section, from the run's ``summary`` and Table 3's ``rows``."""
    lines = [
        "# cbf-marl: reproduction of Etchu, Origane and Kurabayashi",
        "",
        f"Run time {summary['run_time_s']:.1f} s. Command: `cbf-marl reproduce --out {config.out}"
        f"{' --quick' if config.trials == 10 and config.sweep_trials == 3 else ''} --seed {config.seed}`"
        f" (trials {config.trials}, sweep trials {config.sweep_trials}, executor {config.run.executor},"
        f" compute {config.run.compute}).",
        "",
        *_paper_1d_section(summary["paper_1d"]),
        *_table3_section(summary, config, rows),
        *_cost_section(summary, config),
        *_robot_experiment_section(summary, config),
    ]
    if "sensitivity" in summary:
        lines += [
            "## Sensitivity: what the paper leaves open",
            "",
            f"Episodes with any no-solution out of {config.sweep_trials} per cell, the same seeds (from "
            f"SeedSequence({config.seed + 1})) in every cell; perturbation = std of initial positions (m) and "
            "velocities (m/s). Full numbers in `sensitivity.csv`.",
            "",
            sweep_markdown(summary["sensitivity"], config),
            "",
            *_perturbation_findings(summary["perturbation_fit"], config),
            "",
        ]
    lines += ["## Versions", "", "```", json.dumps(summary["versions"], indent=2), "```", ""]
    return "\n".join(lines)


def _paper_1d_section(one_d: dict) -> list[str]:
    """Figs. 2-3: when the centre robot of paper_1d has no solution."""
    sc1 = make_scenario("paper_1d")

    def when(entry):
        if entry["first_no_solution_time"] is None:
            return "never"
        return (
            f"from t = {entry['first_no_solution_time']:.3f} s to {entry['last_no_solution_time']:.3f} s "
            f"({entry['no_solution_steps']} steps)"
        )

    return [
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
    ]


def _table3_section(summary: dict, config: ReproduceConfig, rows: list[dict]) -> list[str]:
    """Table 3, its findings and Figs. 5-7."""
    sc2: Any = make_scenario("paper_2d")
    return [
        "## paper_2d: Table 3",
        "",
        f"{sc2.n_agents} robots on a circle of radius {sc2.radius} m (not given in the paper), PD k = {sc2.k}, "
        f"c = {sc2.c}, r_s = {sc2.cbf.r_s}, T_c = {sc2.cbf.t_c}, dt = {sc2.dt}, {sc2.max_cycles} steps; initial "
        f"positions and velocities perturbed by Gaussian noise of std {sc2.position_perturbation} m and "
        f"{sc2.velocity_perturbation} m/s (not given in the paper). Seeds from SeedSequence({config.seed}), "
        f"chunks of {min(config.run.chunk_size, config.trials)} episodes, the same initial states for every scheme "
        "and gamma. "
        f"Collisions: robot pairs that came closer than r_s (1 - {COLLISION_TOL:g}) at any time of a step "
        "(the exact minimum between the samples).",
        "",
        markdown_table(rows, TABLE3_MD_COLUMNS),
        "",
        "`condition` `paper` is the paper's continuous-time rows (10), as printed; `sampled` the sampled-data "
        "rows (10-D) for the step's dt, which keep every pair at least r_s apart between the samples as well "
        "(docs/guarantees.md). `min_distance` and `collisions` are the exact closest approach over every held "
        "step, not the distance at the samples: under the paper's rows the hold takes pairs below r_s by a "
        "discrete-time amount, which counts as a collision; under the sampled rows it does not.",
        "",
        "The asymmetric column is the paper's: no no-solution at any gamma. The symmetric and speed-ratio counts "
        "depend on what the paper leaves "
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
    ]


def _robot_experiment_section(summary: dict, config: ReproduceConfig) -> list[str]:
    """Figs. 10-13: the rail robots, the sensing noise sweep and what real robots add."""
    rail = summary["robot_experiment"]
    rex: Any = make_scenario("robot_experiment")
    return [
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
        *_robot_2d_section(summary, config),
    ]


def _robot_2d_section(summary: dict, config: ReproduceConfig) -> list[str]:
    """Figs. 12-13 in 2D: the paper's robots without the rails (its stated future work)."""
    if "robot_2d" not in summary:  # a summary from before the 2D figure
        return []
    run = summary["robot_2d"]
    robots: Any = make_scenario("robot_2d")
    return [
        "### Figs. 12-13 in 2D (the paper's future work)",
        "",
        f"`robot_2d`: the same robots and parameters without the rails, the centre robot squeezed by "
        f"{robots.n_agents - 1} robots that start {robots.gap} m away at {robots.speed} m/s from every side, "
        f"the same noise (seed {config.seed}; the paper's rows (10)).",
        "",
        *(
            f"- {scheme}: closest approach of the centre robot {run[scheme]['closest_approach']:.4f} m, "
            f"{run[scheme]['no_solution_steps']} no-solution robot-steps."
            for scheme in ("symmetric", "asymmetric")
        ),
        "",
        "![robot_2d](fig12_13_robot_2d.png)",
        "",
    ]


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
    rows = [r for r in rows if r["condition"] == "paper"]  # the readings are of the paper's rows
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
        "assumes none of them. `breach`: closer than r_s (1 - 1e-10).",
        "",
        markdown_table(rows, ["effect", "scheme", "closest_approach", "breach", "no_solution_steps"]),
        "",
        f"Symmetric breaches r_s = {r_s} m with: {', '.join(breached['symmetric']) or 'none of these'}; "
        f"asymmetric with: {', '.join(breached['asymmetric']) or 'none of these'}.",
        "",
        "![effects](fig12_13_robot_effects.png)",
    ]


def sweep_markdown(rows: list[dict], config: ReproduceConfig) -> str:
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
