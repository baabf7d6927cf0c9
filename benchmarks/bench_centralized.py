"""The centralized QP's solvers side by side, on the same crowded trajectories.

For each case: ``antipodal_swap`` (every pair, as the paper; the sampled rows, the library's
default) is run under the asymmetric filter into the crowd (``--warmup`` steps), then
``--steps`` steps under ``scheme="centralized"`` are recorded (states and nominal inputs).
Every solver then solves the same recorded steps, and prints robot-steps/s (robots x steps
filtered per second):

- ``exact warm``: ``solver="exact"`` (the compiled dual active-set method), each env starting
  from its previous step's active rows, as :class:`~cbf_marl.shield.ShieldedEngine` runs it;
- ``exact cold``: the same method from no active rows (what a one-off call costs);
- ``clarabel``: the qpsolvers path (interior point, polished), one env at a time;
- ``proxsuite``: batched dense ProxQP (``BatchQP`` + ``solve_in_parallel`` on every CPU,
  ``eps_abs`` 1e-9, its matrices built in numpy), when proxsuite is installed; its Python
  set-up is timed apart from its solve;
- ``asymmetric``: the decentralized shield on the same states, for scale.

Sections: ``batch`` (N = 20 at B = 1, 64, 1024) and ``size`` (N = 100 and 300, per env-step,
against the asymmetric shield). ``--busy`` runs every section again beside one competing busy
process. Solvers slower than ``--budget`` seconds per case are timed on fewer steps (said in
the table). Asserts nothing about time; checks that every solver found the same inputs.

    python benchmarks/bench_centralized.py [--sections batch size] [--busy] [--steps 20]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from bench_contention import Busy  # this folder is on the path when a benchmark runs as a script

from cbf_marl import backends, centralized
from cbf_marl.engine import RendezvousEngine, Sensed
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine


def record(n_agents: int, envs: int, warmup: int, steps: int):
    """``(params, [(positions, velocities, goals, u_nominal)] * steps)`` along a centralized run."""
    scenario = make_scenario("antipodal_swap", n_agents=n_agents)
    params = scenario.cbf.replace(dt=scenario.dt)
    engine = RendezvousEngine(scenario, envs)
    shielded = ShieldedEngine(engine, CBFShield("asymmetric", params))
    shielded.reset(list(range(envs)))
    for _ in range(warmup):
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
    shielded = ShieldedEngine(engine, CBFShield("centralized", params))
    states = []
    for _ in range(steps):
        u_nom = scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
        states.append((engine.positions.copy(), engine.velocities.copy(), engine.goals.copy(), u_nom))
        shielded.step(u_nom)
    return params, states


def proxsuite_solve(params, p, v, u_nom):
    """Batched dense ProxQP on every env of one step: ``(u, setup seconds, solve seconds)``."""
    from proxsuite import proxqp

    start = time.perf_counter()
    batch = proxqp.dense.BatchQP()
    n_envs, n_agents = u_nom.shape[:2]
    for env in range(n_envs):
        rows = centralized.pair_rows(p[env], v[env], params)
        G, h = centralized._matrix(rows, n_agents, None)
        qp = batch.init_qp_in_place(2 * n_agents, 0, h.size)
        qp.settings.eps_abs = 1e-9
        qp.settings.verbose = False
        qp.init(np.eye(2 * n_agents), -u_nom[env].ravel(), None, None, G.toarray(), np.full(h.size, -1e20), h)
    setup = time.perf_counter() - start
    start = time.perf_counter()
    proxqp.dense.solve_in_parallel(batch, len(os.sched_getaffinity(0)))
    solve = time.perf_counter() - start
    u = np.stack([batch.get(env).results.x.reshape(n_agents, 2) for env in range(n_envs)])
    return u, setup, solve


def have_proxsuite() -> bool:
    try:
        import proxsuite  # noqa: F401
    except ImportError:
        return False
    return True


def run_case(n_agents: int, envs: int, args) -> dict[str, tuple[float, int, float]]:
    """Each solver's ``(robot-steps/s, steps timed, largest input difference from exact warm)``."""
    params, states = record(n_agents, envs, args.warmup, args.steps)
    robots = envs * n_agents
    out: dict[str, tuple[float, int, float]] = {}
    warm = backends.resolve("numba").warm_start(envs, n_agents)
    p0, v0, _, u0 = states[0]
    centralized.solve(u0, p0, v0, params, warm=backends.resolve("numba").warm_start(envs, n_agents))  # compile
    reference, seconds = [], 0.0
    for p, v, _, u in states:  # exact warm: the whole run
        start = time.perf_counter()
        result = centralized.solve(u, p, v, params, warm=warm)
        seconds += time.perf_counter() - start
        reference.append(result.u)
    out["exact warm"] = (robots * len(states) / seconds, len(states), 0.0)

    def timed(name, solve_one):
        seconds, done, worst = 0.0, 0, 0.0
        for k, (p, v, goals, u) in enumerate(states):
            start = time.perf_counter()
            u_out = solve_one(p, v, goals, u)
            seconds += time.perf_counter() - start
            done += 1
            if u_out is not None:
                worst = max(worst, float(np.abs(u_out - reference[k]).max()))
            if seconds > args.budget:
                break
        out[name] = (robots * done / seconds, done, worst)

    timed("exact cold", lambda p, v, g, u: centralized.solve(u, p, v, params).u)
    timed("clarabel", lambda p, v, g, u: centralized.solve(u, p, v, params, solver="clarabel").u)
    if have_proxsuite() and n_agents <= 100:
        setups = []

        def prox(p, v, g, u):
            u_out, setup, _ = proxsuite_solve(params, p, v, u)
            setups.append(setup)
            return u_out

        timed("proxsuite", prox)
        rate, done, worst = out["proxsuite"]
        setup_share = sum(setups) / (robots * done / rate)
        out["proxsuite solve only"] = (rate / max(1e-12, 1.0 - setup_share), done, worst)
    shield = CBFShield("asymmetric", params)
    shield(Sensed(states[0][0], states[0][1], None, None, states[0][2]), states[0][3])  # compile, warm caches
    timed("asymmetric", lambda p, v, g, u: (shield(Sensed(p, v, None, None, g), u), None)[1])
    return out


def print_rows(label: str, n_agents: int, envs: int, out: dict[str, tuple[float, int, float]]) -> None:
    warm = out["exact warm"][0]
    for name, (rate, done, worst) in out.items():
        ratio = warm / rate
        print(f"| {label} | {n_agents} | {envs} | {name} | {rate:,.0f} | {done} | {worst:.1e} | {ratio:.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sections", nargs="+", default=["batch", "size"], choices=["batch", "size"])
    parser.add_argument("--busy", action="store_true", help="also run beside one competing busy process")
    parser.add_argument("--steps", type=int, default=20, help="recorded centralized steps per case")
    parser.add_argument("--warmup", type=int, default=150, help="asymmetric steps into the crowd first")
    parser.add_argument("--budget", type=float, default=10.0, help="seconds per solver per case (then fewer steps)")
    args = parser.parse_args()
    cases = []
    if "batch" in args.sections:
        cases += [(20, 1), (20, 64), (20, 1024)]
    if "size" in args.sections:
        cases += [(100, 4), (300, 1)]
    print("| machine | N | B | solver | robot-steps/s | steps timed | max input diff vs exact warm | exact warm / it |")
    print("|---|---|---|---|---|---|---|---|")
    for busy in (False, True) if args.busy else (False,):
        for n_agents, envs in cases:
            if busy:
                with Busy(1):
                    out = run_case(n_agents, envs, args)
            else:
                out = run_case(n_agents, envs, args)
            print_rows("1 busy process" if busy else "as is", n_agents, envs, out)


if __name__ == "__main__":
    main()
