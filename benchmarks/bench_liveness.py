"""The liveness methods on a large swarm: what the rule itself costs, and the whole step with it.

    python benchmarks/bench_liveness.py [--n-agents 10000] [--repeats 5]

One env of N robots on a jittered lattice of spacing 0.1 m heading to the centre at 0.2 m/s
(the state of ``benchmarks/side_by_side.py``'s ``n10000`` case), asymmetric, sensing radius 0.3 m,
``paper_2d`` at gamma 5. After 5 shielded steps under each method it prints, idle and then beside
one busy process (a Python loop):

- the method's reference alone (``liveness.reference``), numpy against the compiled back end's
  kernel over the grid (``Backend.liveness_turn``), best of ``--repeats``, and the largest
  difference between the two;
- one whole filtered step (reference, shield, the engine's step and exact statistics), best of 3
  from the same state, and its ratio to the step without a method.

Asserts nothing: the tests check that the kernel is the numpy rule (tests/test_liveness.py).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np

from cbf_marl import liveness
from cbf_marl.backends import available
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params

RADIUS = 0.3
METHODS = ("none", "right_hand", "roundabout")


def lattice(n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * 0.1
    p = grid + rng.uniform(-0.01, 0.01, grid.shape)
    c = p - p.mean(0)
    return p, -0.2 * c / np.linalg.norm(c, axis=-1, keepdims=True)


def best_of(repeats: int, call, *args) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        call(*args)
        best = min(best, time.perf_counter() - start)
    return best


def warm(shielded: ShieldedEngine, p: np.ndarray, v: np.ndarray) -> None:
    """The lattice, then 5 shielded steps toward the centre."""
    engine, scenario = shielded.engine, shielded.engine.scenario
    shielded.reset([0], positions=p, velocities=v)
    for _ in range(5):
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))


def one_method(n: int, method: str, repeats: int) -> tuple[dict, dict, float]:
    """``(references, their times, the whole step's time)`` of one method, s."""
    p, v = lattice(n)
    sc = make_scenario("paper_2d", n_agents=n, gamma=5.0)
    engine = RendezvousEngine(sc, 1)
    shield = CBFShield("asymmetric", sampled_params(sc.cbf, sc.dt, True), neighbors=RADIUS, liveness=method)
    shielded = ShieldedEngine(engine, shield)
    warm(shielded, p, v)
    sensed = engine.sense()
    u = sc.nominal_input(engine.positions, engine.velocities, engine.goals)
    refs, times = {}, {}
    for compute in (c for c in ("numpy", "numba") if c in available()):
        args = (method, sensed, u, shield.params, RADIUS, compute)
        refs[compute] = liveness.reference(*args)
        times[compute] = best_of(repeats, liveness.reference, *args)
    steps = []
    for _ in range(3):
        warm(shielded, p, v)
        steps.append(best_of(1, shielded.step, sc.nominal_input(engine.positions, engine.velocities, engine.goals)))
    return refs, times, min(steps)


def measure(n: int, repeats: int) -> None:
    print("| method | reference, numpy (ms) | reference, compiled (ms) | largest difference | whole step (ms) | "
          "over no method |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- |")
    without = None
    for method in METHODS:
        refs, times, step = one_method(n, method, repeats)
        without = step if without is None else without
        diff = np.abs(refs["numpy"] - refs[list(refs)[-1]]).max()
        cells = [f"{1e3 * times[c]:.2f}" if c in times else "-" for c in ("numpy", "numba")]
        print(f"| {method} | {cells[0]} | {cells[1]} | {diff:.1e} | {1e3 * step:.1f} | {step / without:.2f}x |",
              flush=True)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-agents", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    for load in ("idle", "one busy process"):
        print(f"\n## N = {args.n_agents}, {load}\n")
        busy = subprocess.Popen([sys.executable, "-c", "while True:\n    pass\n"]) if load != "idle" else None
        try:
            measure(args.n_agents, args.repeats)
        finally:
            if busy is not None:
                busy.kill()


if __name__ == "__main__":
    main()
