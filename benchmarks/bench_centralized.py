"""The centralized QP per env-step: time, pair rows and active rows, on crowded states.

States: ``antipodal_swap`` (every pair, as the paper) and ``random_goals`` (sensing radius 1 m)
run under the asymmetric filter until the robots crowd each other, with their nominal inputs.
For each N: the time of :func:`cbf_marl.centralized.solve` per env (best of ``--repeats``),
with constraint generation (the default above 200 rows) and with all rows at once, and the
decentralized asymmetric shield on the same states for scale. Prints a table; asserts nothing.

    python benchmarks/bench_centralized.py [--n 8 20 100 300] [--envs 8] [--repeats 3]
"""

from __future__ import annotations

import argparse

import numpy as np
from bench_qp import best_of  # this folder is on the path when a benchmark runs as a script

from cbf_marl import centralized
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine


def crowded(name: str, n_agents: int, envs: int, steps: int):
    scenario = make_scenario(name, n_agents=n_agents)
    radius = getattr(scenario, "sensing_radius", None)
    engine = RendezvousEngine(scenario, envs)
    shielded = ShieldedEngine(engine, CBFShield("asymmetric", scenario.cbf, neighbors=radius))
    shielded.reset(list(range(envs)))
    for _ in range(steps):
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
    u_nom = scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
    return scenario, radius, engine, shielded, u_nom


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, nargs="+", default=[8, 20, 100, 300])
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=400, help="shielded steps before timing (crowding)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    columns = ["scenario", "N", "pair rows", "active rows", "centralized ms/env", "all rows at once ms/env",
               "asymmetric shield ms/env"]  # fmt: skip
    print("| " + " | ".join(columns) + " |")
    print("|---|---|---|---|---|---|---|")
    for name in ("antipodal_swap", "random_goals"):
        for n in args.n:
            scenario, radius, engine, shielded, u_nom = crowded(name, n, args.envs, args.steps)
            p, v = engine.positions, engine.velocities

            def solve(p=p, v=v, u=u_nom, params=scenario.cbf, radius=radius):
                return centralized.solve(u, p, v, params, radius=radius)

            result = solve()
            seconds = best_of(solve, args.repeats)
            default_rows = centralized.WORKING_SET_MIN_ROWS
            centralized.WORKING_SET_MIN_ROWS = 10**12
            try:
                all_rows = best_of(solve, args.repeats)
            finally:
                centralized.WORKING_SET_MIN_ROWS = default_rows
            shield, sensed = shielded.shield, engine.sense()
            decentralized = best_of(lambda s=shield, x=sensed, u=u_nom: s(x, u), args.repeats)
            pairs = int(result.n_rows.sum()) // 2
            active = int(result.n_active.sum()) // 2 / args.envs
            print(f"| {name} | {n} | {pairs // args.envs} | {active:.0f} | {1e3 * seconds / args.envs:.2f} | "
                  f"{1e3 * all_rows / args.envs:.2f} | {1e3 * decentralized / args.envs:.3f} |")  # fmt: skip
            assert np.all(result.feasible), "a crowded safe state must be feasible"


if __name__ == "__main__":
    main()
