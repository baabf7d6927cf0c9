"""A known control delay (Theorem 2-K) and bounded sensing noise (the measured envelope), measured:
the filter on the present state against the filter that predicts the delay (``predict_delay``),
and the filter told of the noise bound (``noise_bound``) against the one that is not.

    python benchmarks/noise_and_delay.py [--seeds 20] [--seed 1000] [--quick]

Per cell (asymmetric scheme, sampled-data rows, ``on_infeasible="relax"``): episodes with a
no-solution step, episodes with a collision (exact closest approach between samples below
``r_s``), the closest pair, the share of robot-steps whose certificate held, and success.
Seeds ``seed .. seed + seeds - 1`` (never the benchmarks'). Asserts nothing.
"""

from __future__ import annotations

import time

import _seeds
import numpy as np

from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params


def cell(name: str, changes: dict, options: dict, seeds: list[int], scheme: str = "asymmetric") -> dict:
    scenario = make_scenario(name, **changes)
    engine = RendezvousEngine(scenario, len(seeds))
    params = sampled_params(scenario.cbf, scenario.dt, True)
    shielded = ShieldedEngine(engine, CBFShield(scheme, params, **options))
    shielded.reset(seeds)
    collided = np.zeros(len(seeds), dtype=bool)
    certified = held = 0
    for _ in range(scenario.max_cycles):
        result, out = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        collided |= result.collision.any(axis=-1)
        certified += int(out.certified.sum())
        held += out.certified.size
    stats = shielded.stats
    return {
        "no_solution": int((stats.no_solution_steps.sum(-1) > 0).sum()), "collisions": int(collided.sum()),
        "closest": float(stats.min_distance.min()), "certified": certified / held,
        "success": float(engine.success().mean()), "r_s": scenario.cbf.r_s,
    }  # fmt: skip


def grid(quick: bool) -> list[tuple[str, str, dict, dict]]:
    rows = []
    places = [("paper_2d", {"gamma": 1.0}), ("paper_2d", {"gamma": 5.0})]
    if not quick:
        places.append(("antipodal_swap", {"gamma": 5.0, "n_agents": 20}))
    for name, base in places:
        where = f"{name} " + ", ".join(f"{k} {v:g}" for k, v in base.items())
        for k in (1, 2, 4):
            for predict in (False, True):
                rows.append((where, f"delay {k}, predict_delay={predict}", {**base, "control_delay": k},
                             {"predict_delay": predict}))  # fmt: skip
        for eps in (0.002, 0.005):
            noisy = {**base, "position_noise": eps, "noise": "bounded"}
            rows.append((where, f"bounded position noise {eps:g} m, untold", noisy, {}))
            rows.append((where, f"bounded position noise {eps:g} m, noise_bound", noisy, {"noise_bound": (eps, 0.0)}))
        noisy = {**base, "velocity_noise": 0.01, "noise": "bounded"}
        rows.append((where, "bounded velocity noise 0.01 m/s, untold", noisy, {}))
        rows.append((where, "bounded velocity noise 0.01 m/s, noise_bound", noisy, {"noise_bound": (0.0, 0.01)}))
        gauss = {**base, "position_noise": 0.002}
        rows.append((where, "Gaussian position noise std 0.002 m, untold", gauss, {}))
        for k in (1, 3):  # outside the conditions: a Gaussian has no bound; told k std
            rows.append((where, f"Gaussian position noise std 0.002 m, noise_bound {k} std", gauss,
                         {"noise_bound": (k * 0.002, 0.0)}))  # fmt: skip
        both = {**base, "position_noise": 0.002, "noise": "bounded", "control_delay": 2}
        rows.append((where, "bounded noise 0.002 m + delay 2, both declared", both,
                     {"noise_bound": (0.002, 0.0), "predict_delay": True}))  # fmt: skip
    robots = [("robot_2d", {}), ("robot_2d_crossing", {"liveness": "roundabout"})]
    if quick:
        robots = robots[:1]
    for name, live in robots:  # Section 6's robots in 2D, the LiDAR's noise as a bound (0.01 m, 0.02 m/s)
        bounded = {"noise": "bounded"}
        told = {**live, "noise_bound": (0.01, 0.02)}
        rows.append((name, "LiDAR noise, untold", bounded, dict(live)))
        rows.append((name, "LiDAR noise, noise_bound", bounded, told))
        rows.append((name, "LiDAR noise + delay 1, untold", {**bounded, "control_delay": 1}, dict(live)))
        rows.append((name, "LiDAR noise + delay 1, both declared", {**bounded, "control_delay": 1},
                     {**told, "predict_delay": True}))  # fmt: skip
        rows.append((name, "LiDAR noise + delay 3, both declared", {**bounded, "control_delay": 3},
                     {**told, "predict_delay": True}))  # fmt: skip
    return rows


def main() -> None:
    args, seeds = _seeds.parse(__doc__, quick="paper_2d only")
    print(f"seeds {seeds[0]}..{seeds[-1]}; cells: no-solution episodes / collision episodes / closest pair (r_s) / "
          "certified robot-steps / success")  # fmt: skip
    print("| where | setting | no-solution | collisions | closest / r_s | certified | success |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    start = time.perf_counter()
    for where, setting, changes, options in grid(args.quick):
        name = where.split()[0]
        r = cell(name, changes, options, seeds)
        print(f"| {where} | {setting} | {r['no_solution']} / {len(seeds)} | {r['collisions']} / {len(seeds)} | "
              f"{r['closest'] / r['r_s']:.4f} | {r['certified']:.3f} | {r['success']:.2f} |", flush=True)  # fmt: skip
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
