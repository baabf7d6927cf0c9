"""The obstacle stress set (issue: walls and obstacles): random worlds, every brake-certified
scheme with and without liveness; prints the counts (no-solution robot-steps, steps with a
collision, the closest approaches over r_s and over the obstacles' clearance).

    python benchmarks/stress_obstacles.py [--worlds 40] [--seed 0] [--steps 600] [--csv PATH]

World w is ``cbf_marl.experiments.stress.random_world(w)`` (N in [3, 50], gamma in [0.3, 20],
0-8 discs, 0-4 walls, a box; 4 envs of starts and goals each), so any row can be rerun.
Asserts nothing.
"""

from __future__ import annotations

import argparse
import time

from cbf_marl.experiments.stress import STRESS_LIVENESS, STRESS_SCHEMES, stress
from cbf_marl.experiments.tables import write_csv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--csv", default=None)
    args = parser.parse_args()
    started = time.perf_counter()
    rows = stress(args.worlds, args.seed, args.steps)
    if args.csv:
        write_csv(args.csv, rows, list(rows[0]))
    print(f"{args.worlds} worlds (seeds {args.seed}..{args.seed + args.worlds - 1}), {args.steps} steps, "
          f"{rows[0]['envs']} envs each; N {min(r['n_agents'] for r in rows)}-{max(r['n_agents'] for r in rows)}, "
          f"gamma {min(r['gamma'] for r in rows):.2f}-{max(r['gamma'] for r in rows):.2f}")  # fmt: skip
    print("| scheme | liveness | episodes | no-solution robot-steps | collision env-steps | min d / r_s | "
          "min obstacle d / r_o | success |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for scheme in STRESS_SCHEMES:
        for method in STRESS_LIVENESS:
            mine = [r for r in rows if r["scheme"] == scheme and r["liveness"] == method]
            episodes = sum(r["envs"] for r in mine)
            no_solution = sum(r["no_solution_robot_steps"] for r in mine)
            collisions = sum(r["collision_env_steps"] for r in mine)
            closest = min(r["min_distance_over_r_s"] for r in mine)
            obstacle = min(r["min_obstacle_distance_over_r_o"] for r in mine)
            success = sum(r["success"] * r["envs"] for r in mine) / episodes
            print(f"| {scheme} | {method} | {episodes} | {no_solution} | {collisions} | {closest:.6f} | "
                  f"{obstacle:.6f} | {success:.2f} |")  # fmt: skip
    print(f"({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
