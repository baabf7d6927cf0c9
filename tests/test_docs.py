"""The docs' results come from the committed data: every marked table is regenerated from its
file, and the numbers quoted in prose are checked against theirs (a small checked list)."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MARK = re.compile(r"<!-- table from (\S+?)(?: as (\w+))? -->")


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def _label(row: dict[str, str]) -> str:
    return row["scheme"] if row["liveness"] == "none" else f"{row['scheme']} + {row['liveness']}"


def _gamma(value: str) -> str:
    return f"{float(value):g}"


def liveness_table(path: Path) -> list[str]:
    """The paper_2d tables of docs/liveness.md, from ``cbf-marl evaluate``'s CSV."""
    lines = [
        "| scheme + liveness | gamma | no-solution episodes | collision episodes | pair collisions | min distance "
        "| success | mean time to rendezvous (s) | mean correction | cost of decentralization, median / p90 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in _rows(path):
        lines.append(
            f"| {_label(row)} | {_gamma(row['gamma'])} | {row['no_solution_episodes']} | {row['collision_episodes']} "
            f"| {row['collisions']} | {float(row['min_distance']):.7f} | {float(row['success_rate']):.2f} "
            f"| {float(row['time_to_rendezvous']):.2f} | {float(row['mean_correction']):.3f} "
            f"| {float(row['cost_ratio_median']):.2f} / {float(row['cost_ratio_p90']):.2f} |"
        )
    return lines


def _ratio(value: float) -> str:
    return f"{value:.1e}" if value < 1e-3 else f"{value:.3f}"


def orca_table(folder: Path) -> list[str]:
    """docs/beyond.md's ORCA table: ORCA's rows (``folder``) beside the best filter's (need_share
    + roundabout at gamma 5 from docs/liveness/gamma5, need_share + detour from docs/obstacles),
    times over each method's lone robot (ORCA's at its top speed, the PD robot's simulated)."""
    from cbf_marl.experiments.runner import lone_robot
    from cbf_marl.scenarios import GOAL_SCENARIOS, OBSTACLE_SCENARIOS, make_scenario

    lines = [
        "| scenario | N | ORCA: collision episodes | ORCA: obstacle collision episodes | ORCA: closest pair / `r_s` "
        "| ORCA: no-solution episodes | ORCA: success | ORCA: time / lone | filter: collision episodes "
        "| filter: obstacle collision episodes | filter: closest pair / `r_s` | filter: success "
        "| filter: time / lone |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in GOAL_SCENARIOS + OBSTACLE_SCENARIOS:
        goal = name in GOAL_SCENARIOS
        theirs = {r["n_agents"]: r for r in _rows(folder / f"benchmark_{name}.csv")}
        path = ROOT / ("docs/liveness/gamma5" if goal else "docs/obstacles") / f"benchmark_{name}.csv"
        method = "roundabout" if goal else "detour"
        ours = {r["n_agents"]: r for r in _rows(path) if r["scheme"] == "need_share" and r["liveness"] == method}
        for n, orca in theirs.items():
            if n not in ours:
                continue
            scenario = make_scenario(name, n_agents=int(n))
            lone = lone_robot(scenario)
            start, goals = scenario.nominal_state()[0], scenario.nominal_goals()
            far = max(float(((goals - start) ** 2).sum(-1).max()) ** 0.5, 1e-12)
            orca_lone = (-(-far // (lone.top_speed * scenario.dt)) + 1) * scenario.dt
            r_s = scenario.cbf.r_s
            cells = []
            for row, alone in ((orca, orca_lone), (ours[n], lone.steps * scenario.dt)):
                cells += [row["collision_episodes"], row.get("obstacle_collision_episodes") or "-",
                          _ratio(float(row["min_distance"]) / r_s)]  # fmt: skip
                if row is orca:
                    cells.append(row["no_solution_episodes"])
                cells += [f"{float(row['success_rate']):.2f}", f"{float(row['time_to_goal_median']) / alone:.2f}"]
            lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
    return lines


RENDERERS = {"liveness": liveness_table, "orca": orca_table}


def _marked_tables() -> list[tuple[str, str, str | None, list[str]]]:
    found = []
    for doc in sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")]):
        lines = doc.read_text().splitlines()
        for k, line in enumerate(lines):
            match = MARK.search(line)
            if match:
                table = []
                for following in lines[k + 1 :]:
                    if not following.startswith("|"):
                        break
                    table.append(following)
                found.append((str(doc.relative_to(ROOT)), match.group(1), match.group(2), table))
    return found


def test_some_tables_are_marked():
    assert len(_marked_tables()) >= 3


@pytest.mark.parametrize(("doc", "source", "renderer", "table"), _marked_tables(), ids=lambda x: str(x)[:40])
def test_a_marked_table_is_its_data(doc, source, renderer, table):
    """A table marked ``<!-- table from PATH -->`` is PATH's table (a ``.md`` the library wrote),
    or with ``as NAME`` what the renderer NAME makes of PATH (a CSV): regenerated, not copied."""
    path = ROOT / source
    if renderer is None:
        want = [line for line in path.read_text().splitlines() if line.startswith("|")]
    else:
        want = RENDERERS[renderer](path)
    assert table == want, f"{doc}: the table from {source} differs from its data"


def _cell(path: str, column: str, **where: str) -> float:
    rows = [r for r in _rows(ROOT / path) if all(r[k] == v for k, v in where.items())]
    assert len(rows) == 1, (path, where, len(rows))
    return float(rows[0][column])


COST = "docs/reproduction/cost_of_decentralization.csv"
FIT = "docs/reproduction/perturbation_fit.csv"

# (doc, the text as it stands, the numbers it quotes, and the data they come from, rounded as quoted)
QUOTED = [
    (
        "docs/liveness.md",
        "a median of 45 (gamma 0.5) and 51 (gamma 1) with the paper's rows (44 and 45 with the sampled-data rows)",
        lambda: [
            round(_cell(COST, "cost_ratio_median", scheme="asymmetric", condition="paper", gamma="0.5")),
            round(_cell(COST, "cost_ratio_median", scheme="asymmetric", condition="paper", gamma="1.0")),
            round(_cell(COST, "cost_ratio_median", scheme="asymmetric", condition="sampled", gamma="0.5")),
            round(_cell(COST, "cost_ratio_median", scheme="asymmetric", condition="sampled", gamma="1.0")),
        ],
        [45, 51, 44, 45],
    ),
    (
        "docs/beyond.md",
        "total correction is a median 45x / 51x / 1.3x the centralized optimum at gamma 0.5 / 1 / 5",
        lambda: [
            round(_cell(COST, "cost_ratio_median", scheme="asymmetric", condition="paper", gamma=g), digits)
            for g, digits in (("0.5", None), ("1.0", None), ("5.0", 1))
        ],
        [45, 51, 1.3],
    ),
    (
        "docs/reproduction.md",
        "by a box of 0.003 (or 0.005 on positions only), which gives 32/50 50/50 50/50, then a Gaussian of 0.003 "
        "(25/50 50/50 50/50)",
        lambda: (
            [
                next(r["counts"] for r in _rows(ROOT / FIT) if (r["perturbation"], r["size"]) == key)
                for key in (("box", "0.003"), ("position_box", "0.005"), ("gaussian", "0.003"))
            ]
            + [[r["perturbation"], r["size"]] for r in _rows(ROOT / FIT)[:3]]
        ),
        ["32/50 50/50 50/50", "32/50 50/50 50/50", "25/50 50/50 50/50"]
        + [["box", "0.003"], ["position_box", "0.005"], ["gaussian", "0.003"]],  # the three best fits, in order
    ),
]


def _liveness_cost_range() -> list[float]:
    values = [
        float(r["cost_ratio_median"])
        for path in sorted((ROOT / "docs" / "liveness").glob("benchmark_*.csv"))
        for r in _rows(path)
        if r["n_agents"] == "20" and r["liveness"] != "none" and r["cost_ratio_median"] not in ("", "nan")
    ]
    return [round(min(values), 1), round(max(values), 1)]


QUOTED.append(
    (
        "docs/liveness.md",
        "The cost of decentralization with a liveness method is larger (median 2.1-27.3 at N = 20)",
        _liveness_cost_range,
        [2.1, 27.3],
    )
)


TABLE3 = "docs/reproduction/table3.csv"
LIVE = "docs/liveness/paper_2d.csv"
QUOTED.append(
    (
        "docs/liveness.md",
        "took pairs up to 1.2e-5 m inside `r_s` (43 of 100 episodes had such a step), and from there "
        "(`d < r_s`, outside the Proposition) 1 episode had a no-solution step; (42), which leaves each "
        "robot half the pair's slack as a margin, dipped 4.4e-7 m at most (40 episodes)",
        lambda: [
            float(f"{0.08 - _cell(LIVE, 'min_distance', scheme='need_share', liveness='none', gamma='5.0'):.1e}"),
            _cell(LIVE, "collision_episodes", scheme="need_share", liveness="none", gamma="5.0"),
            _cell(LIVE, "no_solution_episodes", scheme="need_share", liveness="none", gamma="5.0"),
            float(f"{0.08 - _cell(LIVE, 'min_distance', scheme='asymmetric', liveness='none', gamma='5.0'):.1e}"),
            _cell(LIVE, "collision_episodes", scheme="asymmetric", liveness="none", gamma="5.0"),
        ],
        [1.2e-5, 43, 1, 4.4e-7, 40],
    )
)
QUOTED.append(
    (
        "docs/liveness.md",
        "4,103 pair collisions in 99 of 100 episodes at gamma 5 in Table 3, condition `paper`",
        lambda: [
            _cell(TABLE3, "collisions", scheme="centralized", condition="paper", gamma="5.0"),
            _cell(TABLE3, "collision_episodes", scheme="centralized", condition="paper", gamma="5.0"),
        ],
        [4103, 99],
    )
)


@pytest.mark.parametrize(("doc", "text", "values", "quoted"), QUOTED, ids=[q[0] for q in QUOTED])
def test_a_quoted_number_is_its_data(doc, text, values, quoted):
    assert " ".join(text.split()) in " ".join((ROOT / doc).read_text().split()), f"{doc} no longer says: {text}"
    assert values() == quoted, f"{doc}: the data now gives {values()}, the text quotes {quoted}"
