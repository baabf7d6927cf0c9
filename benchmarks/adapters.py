"""The filter on mpe2's envs, measured in MPE's own physics (distances from the world's positions).

    python benchmarks/adapters.py [--seeds 50] [--seed 1000] [--quick]

Per cell (an env, a nominal policy): the first ``--seeds`` seeds from ``--seed`` whose start has
every pair (and, in simple_tag, every agent and obstacle) in the safe set; how many seeds were
passed over for an unsafe start (MPE places agents uniformly and may put two in contact);
with the filter (asymmetric, gamma 2, T_c = dt): steps without a solution, episodes with a pair
closer than r_s (on the straight path of each Euler step), the closest pair minus r_s; without
it: episodes in which two bodies touch (closer than the sum of their sizes); the time of a
filtered step and of the bare env's step. Nominal policies: ``centre``, a PD push of every agent
to the origin (they meet there), and ``random``, uniform random actions. Asserts nothing.
"""

from __future__ import annotations

import time

import _seeds
import numpy as np
from mpe2 import simple_spread_v4, simple_tag_v4

from cbf_marl.adapters.mpe import pd_actions
from cbf_marl.wrappers import SafetyFilter


def centre(env, rng):
    return pd_actions(env)


def random_actions(env, rng):
    return {name: rng.uniform(0, 1, 5).astype(np.float32) for name in env.agents}


def world_gaps(env):
    """(closest pair, closest pair minus the sum of its sizes), from the world's positions."""
    bodies = env.unwrapped.world.agents
    p = np.array([body.state.p_pos for body in bodies])
    size = np.array([body.size for body in bodies])
    gaps = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.diag(np.full(len(p), np.inf))
    return gaps.min(), (gaps - size[:, None] - size[None]).min()


def run(make, policy, seeds_wanted, first):
    rows = {"skipped": 0, "no_solution": 0, "below_r_s": 0, "closest": np.inf, "touch_alone": 0}
    filtered_time = bare_time = 0.0
    steps = 0
    seed, done = first, 0
    while done < seeds_wanted:
        env = SafetyFilter(make())
        _, infos = env.reset(seed=seed)
        if not all(info["cbf"]["in_safe_set"] for info in infos.values()):
            rows["skipped"] += 1
            seed += 1
            continue
        r_s, below = env.shield.params.r_s, False
        rng = np.random.default_rng(seed)
        while env.agents:
            actions = policy(env, rng)
            start = time.perf_counter()
            _, _, _, _, infos = env.step(actions)
            filtered_time += time.perf_counter() - start
            steps += 1
            rows["no_solution"] += sum(not info["cbf"]["feasible"] for info in infos.values())
            nearest = min(info["nearest_distance"] for info in infos.values())
            rows["closest"] = min(rows["closest"], nearest - r_s)
            below |= nearest < r_s - 1e-9
        rows["below_r_s"] += below
        alone = make()
        alone.reset(seed=seed)
        rng, touched = np.random.default_rng(seed), False
        while alone.agents:
            actions = policy(alone, rng)
            start = time.perf_counter()
            alone.step(actions)
            bare_time += time.perf_counter() - start
            touched |= world_gaps(alone)[1] < 0.0
        rows["touch_alone"] += touched
        seed, done = seed + 1, done + 1
    rows["filtered_ms"] = 1e3 * filtered_time / steps
    rows["bare_ms"] = 1e3 * bare_time / steps
    return rows


def main() -> None:
    args, seeds = _seeds.parse(__doc__, quick="5 seeds per cell")
    wanted = 5 if args.quick else len(seeds)
    envs = {
        "simple_spread_v4 N=3": lambda: simple_spread_v4.parallel_env(continuous_actions=True, N=3, max_cycles=100),
        "simple_spread_v4 N=6": lambda: simple_spread_v4.parallel_env(continuous_actions=True, N=6, max_cycles=100),
        "simple_tag_v4 (3 + 1, 2 obstacles)": lambda: simple_tag_v4.parallel_env(
            continuous_actions=True, max_cycles=100
        ),
    }
    print(f"first {wanted} safe-start seeds from {args.seed}; 100 steps each\n")
    print(
        "| env | nominal | seeds passed over | no-solution robot-steps | episodes below r_s "
        "| closest - r_s (m) | alone: episodes with bodies touching | filtered step (ms) | bare step (ms) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, make in envs.items():
        for label, policy in (("centre", centre), ("random", random_actions)):
            r = run(make, policy, wanted, args.seed)
            cells = (name, label, r["skipped"], r["no_solution"], f"{r['below_r_s']} of {wanted}",
                     f"{r['closest']:.2e}", f"{r['touch_alone']} of {wanted}", f"{r['filtered_ms']:.2f}",
                     f"{r['bare_ms']:.2f}")  # fmt: skip
            print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)


if __name__ == "__main__":
    main()
