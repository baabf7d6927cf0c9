"""Soak: many filtered PettingZoo steps with memory measured along the way (flat is the target).

    python benchmarks/bench_soak.py [--steps 100000] [--scenario paper_2d] [--scheme symmetric]

Prints resident memory (RSS) every 10% of the run, and with ``--tracemalloc`` the traced Python
allocations too (tracemalloc slows every allocation down several times). The symmetric scheme
exercises the no-solution path (dual LP and relax fallback) too.
"""

from __future__ import annotations

import argparse
import resource
import time
import tracemalloc

from cbf_marl import rendezvous_v0
from cbf_marl.policies import PDPolicy
from cbf_marl.wrappers import SafetyFilter


def rss_mib() -> float:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--scenario", default="paper_2d")
    parser.add_argument("--scheme", default="symmetric")
    parser.add_argument("--tracemalloc", action="store_true")
    args = parser.parse_args()
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario=args.scenario), scheme=args.scheme)
    pd = PDPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step({a: pd(obs[a]) for a in env.agents})  # compiled kernels load before measuring
    if args.tracemalloc:
        tracemalloc.start()
    episodes, infeasible = 0, 0
    start = time.perf_counter()
    print("| steps | RSS MiB | traced MiB | traced peak MiB | steps/s |")
    print("|---|---|---|---|---|")
    for step in range(1, args.steps + 1):
        obs, _, _, _, infos = env.step({a: pd(obs[a]) for a in env.agents})
        infeasible += sum(not info["cbf"]["feasible"] for info in infos.values())
        if not env.agents:
            episodes += 1
            obs, _ = env.reset(seed=episodes)
        if step % max(1, args.steps // 10) == 0:
            current, peak = tracemalloc.get_traced_memory() if args.tracemalloc else (float("nan"),) * 2
            rate = step / (time.perf_counter() - start)
            print(f"| {step} | {rss_mib():.1f} | {current / 2**20:.2f} | {peak / 2**20:.2f} | {rate:.0f} |", flush=True)
    print(f"\n{args.steps} filtered steps, {episodes} episodes, {infeasible} infeasible robot-steps")


if __name__ == "__main__":
    main()
