"""Memory and time of the PettingZoo path at scale: ``SafetyFilter(parallel_env(N robots), neighbors=r)``.

    python benchmarks/bench_memory.py [--n 10000] [--steps 100] [--radius 0.3]

One dense swarm (a grid of spacing 0.1 m, heading inward) as a custom scenario; reset, then
``--steps`` PettingZoo steps with the PD policy on the observations. Prints the wall time of
reset and of the steps, and the process's peak resident memory. Each run is a fresh process
(peak RSS only grows). Asserts nothing.
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from cbf_marl import rendezvous_v0
from cbf_marl.policies import PDPolicy
from cbf_marl.scenarios import CustomScenario, make_scenario
from cbf_marl.wrappers import SafetyFilter


def swarm(n_agents: int) -> CustomScenario:
    side = int(np.ceil(np.sqrt(n_agents)))
    idx = np.arange(n_agents)
    p = np.stack([(idx % side) * 0.1, (idx // side) * 0.1], axis=-1)
    p -= p.mean(axis=0)
    v = -0.05 * p
    return CustomScenario(positions=tuple(map(tuple, p)), velocities=tuple(map(tuple, v)),
                          cbf=make_scenario("paper_2d", gamma=5.0).cbf, max_cycles=10_000)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=10_000)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--radius", type=float, default=0.3)
    args = parser.parse_args()
    start = time.perf_counter()
    scenario = swarm(args.n)
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario=scenario, action_bound=np.inf), neighbors=args.radius)
    obs, _ = env.reset(seed=0)
    reset = time.perf_counter() - start
    pd = PDPolicy.from_scenario(scenario)
    start = time.perf_counter()
    for _ in range(args.steps):
        stacked = pd(np.stack([obs[a] for a in env.agents]))
        obs, _, _, _, infos = env.step(dict(zip(env.agents, stacked, strict=True)))
    stepping = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    closest = min(info["nearest_distance"] for info in infos.values())
    print(f"| N | radius | reset s | {args.steps} steps s | peak RSS GiB | closest m |")
    print("|---|---|---|---|---|---|")
    print(f"| {args.n:,} | {args.radius} | {reset:.1f} | {stepping:.1f} | {peak:.2f} | {closest:.4f} |")


if __name__ == "__main__":
    main()
