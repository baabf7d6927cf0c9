"""A limited field of view, measured: the responsibility rule (``field_of_view=``) against the
plain rule (each robot keeps its own share of the pairs it senses, nothing else), which this
script builds by overriding the rule (for the comparison only).

    python benchmarks/field_of_view.py [--seeds 20] [--seed 1000]

Per cell (asymmetric, sampled-data rows; the goal scenarios with the roundabout): episodes with a
no-solution step, episodes with a collision (exact between samples), the closest pair over
``r_s``, success. Seeds ``seed .. seed + seeds - 1``. Asserts nothing.
"""

from __future__ import annotations

import time

import _seeds
import numpy as np

from cbf_marl.cbf import Constraints
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, _sees, norm, sampled_params


class PlainRule(CBFShield):
    """Rows only for the neighbours a robot senses, each its own share (no responsibility)."""

    def _field_of_view(self, rows, p_rel, v_rel, v_self, mask):
        half = np.cos(np.radians(self.field_of_view) / 2.0)
        d = norm(p_rel)
        n = p_rel / np.where(d > 0.0, d, 1.0)[..., None]
        kept = mask & _sees(np.broadcast_to(v_self[..., None, :], p_rel.shape), n, half)
        return Constraints(a=np.where(kept[..., None], rows.a, 0.0), b=np.where(kept, rows.b, 0.0), mask=kept,
                           brake=rows.brake, row_norm=rows.row_norm)  # fmt: skip


def cell(name: str, changes: dict, fov: float | None, rule: type, seeds: list[int]) -> dict:
    scenario = make_scenario(name, **changes)
    engine = RendezvousEngine(scenario, len(seeds))
    liveness = "none" if name == "paper_2d" else "roundabout"
    options = {} if fov is None else {"field_of_view": fov}
    shield = rule("asymmetric", sampled_params(scenario.cbf, scenario.dt, True), liveness=liveness, **options)
    shielded = ShieldedEngine(engine, shield)
    shielded.reset(seeds)
    collided = np.zeros(len(seeds), dtype=bool)
    for _ in range(scenario.max_cycles):
        result, _ = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        collided |= result.collision.any(axis=-1)
    stats = shielded.stats
    return {
        "no_solution": int((stats.no_solution_steps.sum(-1) > 0).sum()), "collisions": int(collided.sum()),
        "closest": float(stats.min_distance.min()) / scenario.cbf.r_s, "success": float(engine.success().mean()),
    }  # fmt: skip


def main() -> None:
    _, seeds = _seeds.parse(__doc__)
    print(f"seeds {seeds[0]}..{seeds[-1]}")
    print("| scenario | field of view | rule | no-solution | collisions | closest / r_s | success |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    start = time.perf_counter()
    places = [
        ("paper_2d", {"gamma": 1.0}), ("paper_2d", {"gamma": 5.0}),
        ("antipodal_swap", {"gamma": 5.0, "n_agents": 20}), ("random_goals", {"gamma": 5.0, "n_agents": 20}),
    ]  # fmt: skip
    for name, changes in places:
        where = f"{name} " + ", ".join(f"{k} {v:g}" for k, v in changes.items())
        rows = [(None, CBFShield, "all directions")]
        rows += [(fov, rule, label) for fov in (240.0, 180.0, 120.0)
                 for rule, label in ((CBFShield, "responsibility"), (PlainRule, "plain"))]  # fmt: skip
        for fov, rule, label in rows:
            r = cell(name, changes, fov, rule, seeds)
            shown = "360" if fov is None else f"{fov:g}"
            print(f"| {where} | {shown} | {label} | {r['no_solution']} / {len(seeds)} | {r['collisions']} / "
                  f"{len(seeds)} | {r['closest']:.4f} | {r['success']:.2f} |", flush=True)  # fmt: skip
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
