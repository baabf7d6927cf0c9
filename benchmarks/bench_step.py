"""Filtered stepping speed: batched engine, PettingZoo SafetyFilter, scaling in N, Table 3 protocol.

    python benchmarks/bench_step.py [--sections batch threads shield obstacles filter sampled scaling table3 parts]

Prints tables; asserts nothing about time. "numba" rows use the compiled kernels (the default
when numba is installed), "numpy" rows the reference implementation (``compute="numpy"``).
"""

from __future__ import annotations

import argparse
import copy
import time
import tracemalloc

import numpy as np

from cbf_marl import _compiled, rendezvous_v0
from cbf_marl.engine import RendezvousEngine
from cbf_marl.experiments import run_episodes
from cbf_marl.policies import PDPolicy
from cbf_marl.scenarios import CustomScenario, make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine
from cbf_marl.wrappers import SafetyFilter

COMPUTES = ("numba", "numpy") if _compiled.HAVE_NUMBA else ("numpy",)


def warm_engine(scenario, batch, compute, warm=60, **shield):
    engine = RendezvousEngine(scenario, batch, compute=compute)
    shielded = ShieldedEngine(engine, CBFShield("asymmetric", scenario.cbf, compute=compute, **shield))
    shielded.reset(list(range(batch)))
    for _ in range(warm):  # into the congested phase
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities))
    return engine, shielded


def time_steps(engine, shielded, scenario, steps):
    start = time.perf_counter()
    for _ in range(steps):
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities))
    return (time.perf_counter() - start) / steps


def section_batch() -> None:
    print("\n## Batched engine, asymmetric, N = 20 (paper_2d, gamma = 1, steps 60-100)\n")
    print("| compute | batch | ms per step | robot-steps/s |")
    print("|---|---|---|---|")
    scenario = make_scenario("paper_2d")
    for compute in COMPUTES:
        for batch in (1, 64, 1024):
            engine, shielded = warm_engine(scenario, batch, compute)
            per_step = time_steps(engine, shielded, scenario, 40)
            print(f"| {compute} | {batch} | {1e3 * per_step:.3f} | {batch * 20 / per_step:,.0f} |")


def section_threads() -> None:
    """Two-core scaling: the same warm batch (a fresh copy each repeat) stepped with one thread
    and with all, interleaved, so both see the same host; 9 repeats of steps 60-100 (as the
    batch section). The best repeat is the machine's idle speed (a busy host only adds time),
    the median what a run got."""
    if not _compiled.HAVE_NUMBA:
        return
    import numba

    threads = numba.get_num_threads()
    print(f"\n## Threads, asymmetric, N = 20 (paper_2d, gamma = 1, steps 60-100): 1 vs {threads} threads\n")
    print(f"| batch | ms/step, 1 thread: best, median | {threads} threads: best, median | "
          f"robot-steps/s, {threads} threads: best, median | speed-up: best, median |")  # fmt: skip
    print("|---|---|---|---|---|")
    scenario = make_scenario("paper_2d")
    for batch in (64, 1024):
        warm = warm_engine(scenario, batch, "numba")
        times: dict[int, list[float]] = {1: [], threads: []}
        for _ in range(9):
            for count in times:
                numba.set_num_threads(count)
                engine, shielded = copy.deepcopy(warm)
                times[count].append(time_steps(engine, shielded, scenario, 40))
        numba.set_num_threads(threads)
        one = (min(times[1]), float(np.median(times[1])))
        all_ = (min(times[threads]), float(np.median(times[threads])))
        print(
            f"| {batch} | {1e3 * one[0]:.3f}, {1e3 * one[1]:.3f} | {1e3 * all_[0]:.3f}, {1e3 * all_[1]:.3f} | "
            f"{batch * 20 / all_[0]:,.0f}, {batch * 20 / all_[1]:,.0f} | "
            f"{one[0] / all_[0]:.2f}x, {one[1] / all_[1]:.2f}x |"
        )


def best_shield_call(shielded, sensed, u_nominal, repeats: int) -> float:
    """The fastest of ``repeats`` calls of the shield on one state, s (after 3 warm-up calls)."""
    for _ in range(3):
        shielded.shield(sensed, u_nominal)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        shielded.shield(sensed, u_nominal)
        best = min(best, time.perf_counter() - start)
    return best


def section_shield() -> None:
    """The shield alone (``CBFShield.__call__``: rows, QP, fallbacks), N = 20, B = 1024, on one
    congested state (paper_2d after 60 steps), best of 30 calls, one thread and two."""
    if not _compiled.HAVE_NUMBA:
        return
    import numba

    print("\n## The shield alone, asymmetric, N = 20, B = 1024 (paper_2d after 60 steps), best of 30\n")
    print("| threads | ms per call | robot-steps/s |")
    print("|---|---|---|")
    scenario = make_scenario("paper_2d")
    engine, shielded = warm_engine(scenario, 1024, "numba")
    sensed, u_nominal = engine.sense(), scenario.nominal_input(engine.positions, engine.velocities)
    threads = numba.get_num_threads()
    for count in sorted({1, threads}):
        numba.set_num_threads(count)
        best = best_shield_call(shielded, sensed, u_nominal, 30)
        print(f"| {count} | {1e3 * best:.3f} | {1024 * 20 / best:,.0f} |")
    numba.set_num_threads(threads)


def section_obstacles() -> None:
    """The cost of static obstacles: the shield alone (1 and 2 threads) and the whole step, N = 20,
    B = 1024, asymmetric, with and without 10 discs and an arena box (14 rows per robot more)."""
    if not _compiled.HAVE_NUMBA:
        return
    import numba

    from cbf_marl.sources import Obstacles

    print("\n## Obstacles: 10 discs and a box, asymmetric, N = 20, B = 1024 (paper_2d after 60 steps), best of 20\n")
    print("| obstacles | shield, 1 thread ms | shield, 2 threads ms | whole step ms (2 threads) |")
    print("|---|---|---|---|")
    rng = np.random.default_rng(0)
    circles = np.column_stack([rng.uniform(-3, 3, (10, 2)) + [0.0, 5.0], rng.uniform(0.05, 0.1, 10)])
    field = Obstacles(circles=circles, box=(-3.0, -3.0, 3.0, 3.0))
    scenario = make_scenario("paper_2d")
    threads = numba.get_num_threads()
    times = {}
    for label, sources in (("none", None), ("10 discs + box", [field])):
        engine, shielded = warm_engine(scenario, 1024, "numba", sources=sources)
        sensed, u_nominal = engine.sense(), scenario.nominal_input(engine.positions, engine.velocities)
        row = []
        for count in (1, threads):
            numba.set_num_threads(count)
            row.append(best_shield_call(shielded, sensed, u_nominal, 20))
        row.append(min(time_steps(engine, shielded, scenario, 10) for _ in range(3)))
        times[label] = row
        print(f"| {label} | {1e3 * row[0]:.3f} | {1e3 * row[1]:.3f} | {1e3 * row[2]:.3f} |")
    ratio = [a / b for a, b in zip(times["none"], times["10 discs + box"], strict=True)]
    print(f"\nspeed with obstacles over without: {ratio[0]:.2f} / {ratio[1]:.2f} / {ratio[2]:.2f}")


def section_filter() -> None:
    print("\n## PettingZoo SafetyFilter(parallel_env()), asymmetric, N = 20, PD on observations\n")
    print("| compute | steps/s | robot-steps/s |")
    print("|---|---|---|")
    for compute in COMPUTES:
        env = SafetyFilter(rendezvous_v0.parallel_env(compute=compute), compute=compute)
        pd = PDPolicy.from_env(env)
        obs, _ = env.reset(seed=1)
        for _ in range(5):  # compiles (or loads) the kernels for one env before the clock starts
            obs, *_ = env.step({a: pd(obs[a]) for a in env.agents})
        obs, _ = env.reset(seed=0)
        steps, start = 0, time.perf_counter()
        while env.agents:
            obs, *_ = env.step({a: pd(obs[a]) for a in env.agents})
            steps += 1
        rate = steps / (time.perf_counter() - start)
        print(f"| {compute} | {rate:,.0f} | {20 * rate:,.0f} |")


def section_sampled() -> None:
    """The sampled-data rows (10-D) beside the paper's (10), interleaved, best of 5: the fused
    batched step at B = 1024 and the PettingZoo filter (which also measures the closest approach
    between samples every step, under both)."""
    print("\n## Sampled-data rows against the paper's, asymmetric, N = 20 (numba), best of 5 interleaved\n")
    print("| path | paper's rows (10) | sampled rows (10-D) | ratio |")
    print("|---|---|---|---|")
    scenario = make_scenario("paper_2d")
    batch: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(5):
        for sampled in (False, True):
            engine, shielded = warm_engine(scenario, 1024, "numba", dt=scenario.dt if sampled else None)
            batch[sampled].append(1024 * 20 / time_steps(engine, shielded, scenario, 20))
    paper, held = max(batch[False]), max(batch[True])
    print(f"| batched engine B = 1024, M robot-steps/s | {paper / 1e6:.2f} | {held / 1e6:.2f} | {held / paper:.2f} |")
    rates: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(5):
        for sampled in (False, True):
            env = SafetyFilter(rendezvous_v0.parallel_env(), discrete_time=sampled)
            pd = PDPolicy.from_env(env)
            obs, _ = env.reset(seed=1)
            for _ in range(5):
                obs, *_ = env.step({a: pd(obs[a]) for a in env.agents})
            obs, _ = env.reset(seed=0)
            steps, start = 0, time.perf_counter()
            while env.agents:
                obs, *_ = env.step({a: pd(obs[a]) for a in env.agents})
                steps += 1
            rates[sampled].append(steps / (time.perf_counter() - start))
    paper, held = max(rates[False]), max(rates[True])
    print(f"| SafetyFilter(parallel_env()), steps/s | {paper:,.0f} | {held:,.0f} | {held / paper:.2f} |")


def grid_swarm(n_agents: int) -> CustomScenario:
    side = int(np.ceil(np.sqrt(n_agents)))
    idx = np.arange(n_agents)
    p = np.stack([(idx % side) * 0.1, (idx // side) * 0.1], axis=-1)
    p -= p.mean(axis=0)
    return CustomScenario(
        positions=tuple(map(tuple, p)),
        velocities=tuple(map(tuple, -0.5 * p)),
        cbf=make_scenario("paper_2d", gamma=5.0).cbf,
    )


def section_scaling() -> None:
    print("\n## Scaling in N: one filtered step of one dense swarm (grid spacing 0.1 m, heading inward)\n")
    print("| compute | N | neighbors | ms per step | peak traced MiB per step |")
    print("|---|---|---|---|---|")
    for compute in COMPUTES:
        times = {}
        for n_agents in (20, 100, 1000, 3000, 10000):
            for neighbors in (None, 0.18):  # a radius of 0.18 m: about 10 neighbours per robot
                if (neighbors is None and n_agents > 1000) or (compute == "numpy" and n_agents > 1000):
                    continue
                scenario = grid_swarm(n_agents)
                engine, shielded = warm_engine(scenario, 1, compute, warm=2, neighbors=neighbors)
                per_step = min(time_steps(engine, shielded, scenario, 3 if n_agents >= 3000 else 10) for _ in range(3))
                tracemalloc.start()
                shielded.step(scenario.nominal_input(engine.positions, engine.velocities))
                peak = tracemalloc.get_traced_memory()[1] / 2**20
                tracemalloc.stop()
                label = "all" if neighbors is None else f"radius {neighbors}"
                print(f"| {compute} | {n_agents} | {label} | {1e3 * per_step:.2f} | {peak:.1f} |", flush=True)
                if neighbors is not None:
                    times[n_agents] = per_step
        if 1000 in times and 10000 in times:
            exponent = np.log(times[10000] / times[1000]) / np.log(10.0)
            print(f"\n{compute}, radius 0.18 m: time grows as N^{exponent:.2f} from N = 1,000 to 10,000\n")


def section_table3() -> None:
    print("\n## Full Table 3 protocol: 9 configurations x 100 episodes x 400 steps x 20 robots\n")
    print("| compute | wall time s | robot-steps/s |")
    print("|---|---|---|")
    for compute in COMPUTES:
        start = time.perf_counter()
        for gamma in (0.5, 1.0, 5.0):
            scenario = make_scenario("paper_2d", gamma=gamma)
            for scheme in ("asymmetric", "speed_ratio", "symmetric"):
                run_episodes(scenario, scheme, seeds=np.arange(100), compute=compute)
        wall = time.perf_counter() - start
        print(f"| {compute} | {wall:.1f} | {900 * 400 * 20 / wall:,.0f} |", flush=True)


def section_parts() -> None:
    """Where a step of B = 1024 envs goes: the calls of ``ShieldedEngine.step``, timed one by one."""
    from cbf_marl import cbf

    print("\n## One shielded step, N = 20, B = 1024, part by part (ms, mean of 40 steps)\n")
    scenario = make_scenario("paper_2d")
    engine, shielded = warm_engine(scenario, 1024, "numba")
    shield = shielded.shield
    parts = dict.fromkeys(("nominal input", "check inputs", "sense", "shield", "centralized margin", "engine step",
                           "statistics"), 0.0)  # fmt: skip
    for _ in range(40):
        marks = [time.perf_counter()]
        u = scenario.nominal_input(engine.positions, engine.velocities)
        marks.append(time.perf_counter())
        u = engine.check_inputs(u)
        marks.append(time.perf_counter())
        sensed = engine.sense()
        marks.append(time.perf_counter())
        out = shield(sensed, u)
        marks.append(time.perf_counter())
        margin = out.centralized_margin  # the shield's kernel computes it with the inputs, up to 64 robots
        if margin is None:
            margin = cbf.centralized_margin(engine.positions, engine.velocities, out.u, shield.params, compute="numba")
        marks.append(time.perf_counter())
        result = engine.apply(out.u)
        marks.append(time.perf_counter())
        shielded.stats.update(out.result.feasible, out.fallback_used, margin, result.nearest_distance)
        marks.append(time.perf_counter())
        for name, start, stop in zip(parts, marks, marks[1:], strict=False):
            parts[name] += (stop - start) / 40
    print("| " + " | ".join(parts) + " | total |")
    print("|" + "---|" * (len(parts) + 1))
    print("| " + " | ".join(f"{1e3 * v:.3f}" for v in parts.values()) + f" | {1e3 * sum(parts.values()):.3f} |")


def main() -> None:
    global COMPUTES
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--sections",
        nargs="+",
        default=["batch", "threads", "shield", "obstacles", "filter", "sampled", "scaling", "table3", "parts"],
    )
    parser.add_argument("--computes", nargs="+", default=list(COMPUTES), choices=["numba", "numpy"])  # noqa: F823
    args = parser.parse_args()
    COMPUTES = tuple(args.computes)
    for name in args.sections:
        globals()[f"section_{name}"]()


if __name__ == "__main__":
    main()
