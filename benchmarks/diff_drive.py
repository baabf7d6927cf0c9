"""Differential-drive robots guarded through a look-ahead point, measured: ``diff_drive_swap``.

    python benchmarks/diff_drive.py [--seeds 20] [--seed 1000]

Per cell: episodes with a no-solution step, episodes where two points came closer than ``r_s``
(exact between samples), the closest pair of axles over the samples against ``body_distance``,
the largest drive inputs ``|a|`` (m/s^2) and ``|alpha|`` (rad/s^2) the look-ahead map asked for
(for the filtered inputs, at the start of each step),
success and the median time to goal. Seeds ``seed .. seed + seeds - 1``. Asserts nothing.
"""

from __future__ import annotations

import time

import _seeds
import numpy as np

from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params
from cbf_marl.unicycle import unicycle_input


def cell(n: int, scheme: str, liveness: str, seeds: list[int], u_max: float | None) -> dict:
    scenario = make_scenario("diff_drive_swap", n_agents=n)
    engine = RendezvousEngine(scenario, len(seeds))
    params = sampled_params(scenario.cbf, scenario.dt, True)
    shielded = ShieldedEngine(engine, CBFShield(scheme, params, liveness=liveness, u_max=u_max))
    shielded.reset(seeds)
    collided = np.zeros(len(seeds), dtype=bool)
    axle_gap, largest_a, largest_alpha = np.inf, 0.0, 0.0
    reached = np.full(len(seeds), np.nan)
    eye = 1e9 * np.eye(n)
    for t in range(scenario.max_cycles):
        u = scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
        velocities, headings = engine.velocities, engine.headings
        result, out = shielded.step(u)
        # what the look-ahead map asks of the drive for the filtered input, at the step's start
        a, alpha = unicycle_input(out.u / scenario.cbf.mass, velocities, headings, scenario.look_ahead)
        a, alpha = (np.abs(x) for x in (a, alpha))
        largest_a, largest_alpha = max(largest_a, float(a.max())), max(largest_alpha, float(alpha.max()))
        collided |= result.collision.any(axis=-1)
        axles = engine.axles()
        axle_gap = min(axle_gap, float((np.linalg.norm(axles[:, :, None] - axles[:, None], axis=-1) + eye).min()))
        reached[np.isnan(reached) & result.success] = (t + 1) * scenario.dt
    stats = shielded.stats
    return {"no_solution": int((stats.no_solution_steps.sum(-1) > 0).sum()), "collisions": int(collided.sum()),
            "axle_gap": axle_gap, "body": scenario.body_distance, "a": largest_a, "alpha": largest_alpha,
            "success": float(np.isfinite(reached).mean()),
            "time": float(np.nanmedian(reached)) if np.isfinite(reached).any() else float("nan")}  # fmt: skip


def main() -> None:
    _, seeds = _seeds.parse(__doc__)
    print(f"diff_drive_swap, seeds {seeds[0]}..{seeds[-1]}")
    print("| N | scheme | liveness | u_max | no-solution | collisions | closest axles (m) | body_distance | "
          "max drive a | max drive alpha | success | median time (s) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    start = time.perf_counter()
    for n in (8, 12):
        for scheme in ("asymmetric", "need_share"):
            for liveness in ("none", "roundabout"):
                for u_max in (None, 2.0):
                    r = cell(n, scheme, liveness, seeds, u_max)
                    print(f"| {n} | {scheme} | {liveness} | {u_max} | {r['no_solution']} / {len(seeds)} | "
                          f"{r['collisions']} / {len(seeds)} | {r['axle_gap']:.4f} | {r['body']:.2f} | {r['a']:.1f} | "
                          f"{r['alpha']:.0f} | {r['success']:.2f} | {r['time']:.1f} |", flush=True)  # fmt: skip
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
