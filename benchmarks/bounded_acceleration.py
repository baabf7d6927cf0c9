"""Bounded acceleration (Theorem 2-U), measured: paper_2d and the goal scenarios with ``u_max``,
the speed rows on (the default) and off, asymmetric and need_share.

    python benchmarks/bounded_acceleration.py [--seeds 20] [--seed 1000] [--quick]

Per cell: episodes with a no-solution step, episodes with a collision (exact between samples),
the closest pair, the largest input applied (must be <= u_max), fallbacks scaled onto the limit,
success and the speed limit; a start faster than the speed set allows is reported as such (the
reset refuses it). Seeds ``seed .. seed + seeds - 1`` (never the benchmarks'). Asserts nothing.
"""

from __future__ import annotations

import time

import _seeds
import numpy as np

from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import UnsafeStateError
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params
from cbf_marl.sources import InputLimit, SpeedLimit


def cell(name: str, n: int | None, gamma: float, u_max: float, scheme: str, speed_limit: bool, seeds: list[int]):
    changes = {"gamma": gamma} if n is None else {"gamma": gamma, "n_agents": n}
    scenario = make_scenario(name, **changes)
    params = sampled_params(scenario.cbf, scenario.dt, True)
    engine = RendezvousEngine(scenario, len(seeds))
    shielded = ShieldedEngine(engine, CBFShield(scheme, params, u_max=u_max, speed_limit=speed_limit))
    top = SpeedLimit(InputLimit(u_max)).top_speed(params)
    try:
        shielded.reset(seeds)
    except UnsafeStateError:
        return {"outside": True, "top": top}
    largest, collided = 0.0, np.zeros(len(seeds), dtype=bool)
    for _ in range(scenario.max_cycles):
        result, _ = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        largest = max(largest, float(np.linalg.norm(result.applied, axis=-1).max()))
        collided |= result.collision.any(axis=-1)
    stats = shielded.stats
    return {
        "outside": False, "top": top, "no_solution": int((stats.no_solution_steps.sum(-1) > 0).sum()),
        "collisions": int(collided.sum()), "closest": float(stats.min_distance.min()), "largest": largest,
        "clipped": int(stats.clipped_count.sum()), "success": float(engine.success().mean()),
    }  # fmt: skip


def main() -> None:
    args, seeds = _seeds.parse(__doc__, quick="paper_2d only")
    grid = [("paper_2d", None, g, u) for g in (0.5, 1.0, 5.0) for u in (5.0, 2.0, 1.0, 0.5)]
    if not args.quick:
        grid += [(s, n, 5.0, u) for s in ("antipodal_swap", "random_goals", "crossing_flows") for n in (8, 20, 100)
                 for u in (5.0, 1.0)]  # fmt: skip
    print(f"seeds {seeds[0]}..{seeds[-1]}; cells: no-solution episodes / collision episodes / closest pair (m) / "
          "largest |u| applied / fallbacks scaled onto the limit / success")  # fmt: skip
    print("| scenario | N | gamma | u_max | speed limit (m/s) | scheme | speed rows | fallbacks off (limit alone) |")
    print("|---|---|---|---|---|---|---|---|")
    started = time.perf_counter()
    for name, n, gamma, u_max in grid:
        for scheme in ("asymmetric", "need_share"):
            parts = []
            for speed_limit in (True, False):
                r = cell(name, n, gamma, u_max, scheme, speed_limit, seeds)
                if r["outside"]:
                    parts.append("start outside the speed set")
                else:
                    parts.append(f"{r['no_solution']} / {r['collisions']} / {r['closest']:.4g} / {r['largest']:.3g} / "
                                 f"{r['clipped']} / {r['success']:.2f}")  # fmt: skip
            head = f"| {name} | {n or ''} | {gamma:g} | {u_max:g} | {r['top']:.4g} | {scheme}"
            print(f"{head} | {parts[0]} | {parts[1]} |", flush=True)
    print(f"({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
