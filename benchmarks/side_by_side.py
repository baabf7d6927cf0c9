"""This tree against an earlier commit, interleaved, idle and with one busy process: the filtered
step's speed where users wait.

    python benchmarks/side_by_side.py [--against HEAD] [--rounds 3] [--cases batch n1000 n10000]

Cases (each one full filtered step: the shield, the engine's step and its exact statistics):

- ``batch``: N = 20, B = 1024, PD inputs, ``paper_2d`` at gamma 5, sampled-data rows, steps 60-100;
  ``centralized``: the same under the centralized QP (warm-started from each env's previous step);
- ``n1000``, ``n10000``: one env of N robots on a jittered lattice of spacing 0.1 m heading to the
  centre at 0.2 m/s, asymmetric, sensing radius 0.3 m (about 28 neighbours), from the state;
  ``n10000:roundabout`` (any liveness method after the colon) with that method.

``--against REV`` is checked out into a temporary worktree and imported there in a subprocess
(with its own kernel cache); the two trees alternate, ``--rounds`` times, each round best of 3
repeats, first idle, then beside one busy process (a Python loop). Prints ms per step and robot-
steps per second, the range over the rounds. ``--cpu``: one numba thread, each step timed by
the thread's CPU clock (what another process on a shared host sways least). Asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

MEASURE = r"""
import json, os, sys, time
tree = os.environ["TREE"]
sys.meta_path = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
sys.path.insert(0, tree)
import numpy as np
import cbf_marl
assert cbf_marl.__file__.startswith(tree), cbf_marl.__file__
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params

case = os.environ["CASE"]
if case in ("batch", "centralized"):
    sc = make_scenario("paper_2d", gamma=5.0)
    engine = RendezvousEngine(sc, 1024)
    scheme = "asymmetric" if case == "batch" else "centralized"
    shielded = ShieldedEngine(engine, CBFShield(scheme, sampled_params(sc.cbf, sc.dt, True)))
    start = lambda: shielded.reset(list(range(1024)))
    warm, steps = 60, 40
else:
    size, _, method = case.partition(":")
    n = int(size[1:])
    rng = np.random.default_rng(0)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * 0.1
    p = grid + rng.uniform(-0.01, 0.01, grid.shape)
    c = p - p.mean(0)
    v = -0.2 * c / np.linalg.norm(c, axis=-1, keepdims=True)
    sc = make_scenario("paper_2d", n_agents=n, gamma=5.0)
    engine = RendezvousEngine(sc, 1)
    shield = CBFShield("asymmetric", sampled_params(sc.cbf, sc.dt, True), neighbors=0.3, liveness=method or "none")
    shielded = ShieldedEngine(engine, shield)
    start = lambda: shielded.reset([0], positions=p, velocities=v)
    warm, steps = 2, 10
clock = time.thread_time if os.environ.get("CPU") else time.perf_counter
times = []
for _ in range(3):
    start()
    for _ in range(warm):
        shielded.step(sc.nominal_input(engine.positions, engine.velocities, engine.goals))
    t0 = clock()
    for _ in range(steps):
        shielded.step(sc.nominal_input(engine.positions, engine.velocities, engine.goals))
    times.append((clock() - t0) / steps)
print(json.dumps({"ms": 1e3 * min(times), "robots": engine.n_envs * engine.n_agents}))
"""

BUSY = "while True:\n    pass\n"


def measure(tree: Path, case: str, cache: Path, cpu: bool = False) -> dict:
    env = {**os.environ, "TREE": str(tree), "CASE": case, "CBF_MARL_CACHE_DIR": str(cache)}
    if cpu:  # one thread, timed by its own CPU clock
        env.update(CPU="1", NUMBA_NUM_THREADS="1")
    command = [sys.executable, "-c", MEASURE]
    done = subprocess.run(command, env=env, capture_output=True, text=True, cwd=tempfile.gettempdir())
    if done.returncode:
        raise SystemExit(f"{tree} {case}: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", default="HEAD")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--cases", nargs="+", default=["batch", "n1000", "n10000"])
    parser.add_argument(
        "--cpu", action="store_true",
        help="one numba thread, each step timed by the thread's CPU clock: far less swayed by other "
        "processes on a shared host than the wall clock (but not the speed users get on two cores)",
    )  # fmt: skip
    args = parser.parse_args()
    here = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        before = Path(tmp) / "before"
        git = ["git", "-C", str(here), "worktree"]
        subprocess.run([*git, "add", "-q", "--detach", str(before), args.against], check=True)
        try:
            trees = {args.against: (before, Path(tmp) / "cache_before"), "this tree": (here, Path(tmp) / "cache_here")}
            for case in args.cases:  # compile both trees' kernels first
                for tree, cache in trees.values():
                    measure(tree, case, cache, args.cpu)
            clock = "CPU ms per step, one thread" if args.cpu else "ms per step"
            print(f"| case | load | tree | {clock} (range) | M robot-steps/s (range) |")
            print("| --- | --- | --- | --- | --- |")
            for load in ("idle", "one busy process"):
                busy = subprocess.Popen([sys.executable, "-c", BUSY]) if load != "idle" else None
                try:
                    for case in args.cases:
                        runs: dict[str, list[dict]] = {name: [] for name in trees}
                        for _ in range(args.rounds):
                            for name, (tree, cache) in trees.items():
                                runs[name].append(measure(tree, case, cache, args.cpu))
                        for name, results in runs.items():
                            ms = sorted(r["ms"] for r in results)
                            rate = [r["robots"] / r["ms"] / 1e3 for r in results]
                            print(f"| {case} | {load} | {name} | {ms[0]:.2f}-{ms[-1]:.2f} | "
                                  f"{min(rate):.2f}-{max(rate):.2f} |", flush=True)  # fmt: skip
                finally:
                    if busy is not None:
                        busy.kill()
        finally:
            subprocess.run([*git, "remove", "--force", str(before)], check=False)


if __name__ == "__main__":
    main()
