"""Files of robots that move together: the cruise limit of the brake-certified splits, and the
certificate in a moving frame (``frame_velocity``: one broadcast velocity every robot knows).

    python benchmarks/files.py [--seeds 20] [--seed 1000] [--quick]

A file (or a block of two files side by side) of N robots, 3 r_s apart along x, starts at rest
and goes to goals 4 m ahead (each robot's own goal: the start moved by (4, 0)), with the goal
scenarios' parameters (gamma 1, T_c = dt = 0.025 s, r_s = 0.08 m, the PD input of
``random_goals``), starts jittered by up to 1 cm (seeded). Per cell: success (every robot on its
goal and slow), the median time to goal over the successful episodes, no-solution robot-steps,
episodes with a collision (the exact closest approach), the closest pair over r_s. Cells: the
centralized QP, the asymmetric split (42), need_share, both splits in the frame of each env's
mean velocity (``frame_velocity="mean"``: one broadcast per env and step), and the split around
the shared certificate (``scheme="shared_certificate"``: no message, every robot sees the swarm).

Then the goal benchmarks' cells of issue 38 (``antipodal_swap``, ``random_goals``,
``crossing_flows``, N = 20, gamma 1, the roundabout, the scenario's own episode length) with the
same seeds: success and median time, with and without the mean frame, against the centralized
QP. Asserts nothing.
"""

from __future__ import annotations

import time

import _seeds
import numpy as np

from cbf_marl.engine import RendezvousEngine
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params

LENGTH = 4.0
STEPS = 800  # 20 s


def starts(n_agents: int, rows: int, seeds: list[int], r_s: float) -> tuple[np.ndarray, np.ndarray]:
    per_row = n_agents // rows
    x = np.arange(per_row) * 3 * r_s
    grid = np.concatenate([np.stack([x, np.full(per_row, k * 3 * r_s)], axis=-1) for k in range(rows)])
    jitter = np.stack([np.random.default_rng(seed).uniform(-0.01, 0.01, grid.shape) for seed in seeds])
    positions = grid[None] + jitter
    return positions, positions + np.array([LENGTH, 0.0])


def cell(n_agents: int, rows: int, scheme: str, seeds: list[int], **options) -> dict:
    scenario = make_scenario("random_goals", n_agents=n_agents, max_cycles=STEPS)
    params = sampled_params(scenario.cbf, scenario.dt, True)
    engine = RendezvousEngine(scenario, len(seeds))
    shielded = ShieldedEngine(engine, CBFShield(scheme, params, **options))
    positions, goals = starts(n_agents, rows, seeds, params.r_s)
    shielded.reset(seeds, positions=positions, goals=goals)
    done_at = np.full(len(seeds), -1)
    start = time.perf_counter()
    for step in range(STEPS):
        result, _ = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        newly = result.success & (done_at < 0)
        done_at[newly] = step + 1
    stats = shielded.stats
    ok = done_at > 0
    return {
        "success": ok.mean(),
        "time": np.median(done_at[ok]) * scenario.dt if ok.any() else float("nan"),
        "no_solution": int(stats.no_solution_steps.sum()),
        "collisions": int((stats.min_distance < params.r_s * (1 - 1e-10)).sum()),
        "closest": float(stats.min_distance.min() / params.r_s),
        "wall": time.perf_counter() - start,
    }


def main() -> None:
    args, seeds = _seeds.parse(__doc__, quick="5 seeds, one file of 8")
    if args.quick:
        seeds = seeds[:5]
    shapes = [(8, 1)] if args.quick else [(8, 1), (20, 1), (20, 2)]
    cells = [
        ("centralized QP", "centralized", {}),
        ("asymmetric (42)", "asymmetric", {}),
        ("need_share", "need_share", {}),
        ("asymmetric, the mean frame", "asymmetric", {"frame_velocity": "mean"}),
        ("need_share, the mean frame", "need_share", {"frame_velocity": "mean"}),
        ("shared certificate", "shared_certificate", {}),
    ]
    print(f"seeds {seeds[0]}-{seeds[-1]}; {LENGTH:g} m to go, {STEPS} steps (20 s); gamma 1\n")
    print(
        "| robots | filter | success | median time to goal (s) | no-solution robot-steps | collision episodes "
        "| closest / r_s | wall (s) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for n_agents, rows in shapes:
        for label, scheme, options in cells:
            r = cell(n_agents, rows, scheme, seeds, **options)
            shape = f"{n_agents} in {'a file' if rows == 1 else f'{rows} files'}"
            print(f"| {shape} | {label} | {r['success']:.2f} | {r['time']:.2f} | {r['no_solution']} | "
                  f"{r['collisions']} | {r['closest']:.3f} | {r['wall']:.1f} |", flush=True)  # fmt: skip
    goal_cells(seeds, 8 if args.quick else 20)


def goal_cells(seeds: list[int], n_agents: int) -> None:
    print(f"\nthe goal benchmarks, N = {n_agents}, gamma 1, seeds {seeds[0]}-{seeds[-1]}\n")
    print("| scenario | filter | success | median time (s) | no-solution robot-steps | collision episodes |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in ("antipodal_swap", "random_goals", "crossing_flows"):
        scenario = make_scenario(name, n_agents=n_agents)
        for label, scheme, options in (
            ("centralized QP", "centralized", {}),
            ("asymmetric + roundabout", "asymmetric", {"liveness": "roundabout"}),
            ("need_share + roundabout", "need_share", {"liveness": "roundabout"}),
            ("asymmetric + roundabout, mean frame", "asymmetric", {"liveness": "roundabout", "frame_velocity": "mean"}),
            ("need_share + roundabout, mean frame", "need_share", {"liveness": "roundabout", "frame_velocity": "mean"}),
            ("shared certificate", "shared_certificate", {}),
            ("shared certificate + roundabout", "shared_certificate", {"liveness": "roundabout"}),
        ):
            batch = run_episodes(scenario, scheme, seeds=seeds, **options)
            time_ok = batch.time_to_rendezvous[np.isfinite(batch.time_to_rendezvous)]
            median = np.median(time_ok) if time_ok.size else float("nan")
            cells = (name, label, f"{batch.success.mean():.2f}", f"{median:.2f}", int(batch.no_solution_steps.sum()),
                     int((batch.collisions > 0).sum()))  # fmt: skip
            print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)


if __name__ == "__main__":
    main()
