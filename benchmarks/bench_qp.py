"""QP solve time per env-step: "exact" (batched) against qpsolvers back ends robot by robot.

"rows+exact (public, numba|numpy)" is the documented math API, ``cbf.constraints`` then
``qp.solve(solver="exact", compute=...)``, its time including the rows; "rows+exact (shield)" is
the shield's fused kernel, which builds the rows and solves the QPs in one pass.

States are congested rendezvous states: ``paper_2d`` (N robots, gamma = 1) run under the
asymmetric filter until the robots crowd the goal. Prints a table; asserts nothing about time.

    python benchmarks/bench_qp.py [--n 3 20 100] [--batch 256] [--solvers daqp quadprog clarabel]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cbf_marl import _compiled, cbf, qp
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine


def congested_states(n_agents: int, batch: int, steps: int = 70, scheme: str = "asymmetric"):
    """``batch`` states of ``paper_2d`` after ``steps`` shielded PD steps, with their nominal inputs."""
    scenario = make_scenario("paper_2d", n_agents=n_agents, gamma=1.0, radius=max(1.0, 0.05 * n_agents))
    engine = RendezvousEngine(scenario, batch)
    shielded = ShieldedEngine(engine, CBFShield(scheme, scenario.cbf))
    shielded.reset(list(range(batch)))
    for _ in range(steps):
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities))
    u_nom = scenario.nominal_input(engine.positions, engine.velocities)
    return scenario, engine.positions.copy(), engine.velocities.copy(), u_nom


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, nargs="+", default=[3, 20, 100])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--solvers", nargs="+", default=["daqp", "quadprog", "clarabel"], help="qpsolvers back ends")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    available = set(qp.solver_names())
    print("| N | solver | batch | ms per env-step | robot-steps/s | daqp / this |")
    print("|---|---|---|---|---|---|")
    for n in args.n:
        scenario, p, v, u_nom = congested_states(n, args.batch)
        rows = cbf.constraints(p, v, scheme="asymmetric", params=scenario.cbf)
        active = qp.solve(u_nom, rows)
        results = {}
        computes = ("numba", "numpy") if _compiled.HAVE_NUMBA else ("numpy",)
        for compute in computes:
            for batch in (1, args.batch):

                def public(p=p[:batch], v=v[:batch], u=u_nom[:batch], params=scenario.cbf, compute=compute):
                    sub = cbf.constraints(p, v, scheme="asymmetric", params=params, compute=compute)
                    return qp.solve(u, sub, compute=compute)

                results[(f"rows+exact (public, {compute})", batch)] = best_of(public, args.repeats) / batch
        if _compiled.HAVE_NUMBA:
            from cbf_marl.engine import Sensed

            shield = CBFShield("asymmetric", scenario.cbf, compute="numba")
            for batch in (1, args.batch):
                sensed = Sensed(p[:batch], v[:batch], None, None, np.zeros_like(p[:batch]))
                seconds = best_of(lambda sensed=sensed, u=u_nom[:batch], f=shield: f(sensed, u), args.repeats)
                results[("rows+exact (shield)", batch)] = seconds / batch
        one = cbf.constraints(p[:1], v[:1], scheme="asymmetric", params=scenario.cbf)
        for solver in args.solvers:
            if solver not in available:
                print(f"| {n} | {solver} | - | not installed | | |")
                continue
            solve_one = lambda solver=solver, u=u_nom[:1], one=one: qp.solve(u, one, solver=solver)  # noqa: E731
            seconds = best_of(solve_one, max(1, args.repeats // 2))
            results[(solver, 1)] = seconds
        ref = results.get(("daqp", 1))
        for (label, batch), per_step in results.items():
            ratio = f"{ref / per_step:.1f}x" if ref else "-"
            print(f"| {n} | {label} | {batch} | {1e3 * per_step:.3f} | {n / per_step:,.0f} | {ratio} |")
        corrected = float((np.linalg.norm(active.u - u_nom, axis=-1) > 1e-9).mean())
        active_rows = int(active.n_active.sum())
        print(f"|   | (state: {100 * corrected:.0f}% of robots corrected, {active_rows} active rows) | | | | |")


if __name__ == "__main__":
    main()
