"""The relax fallback (robots without a solution), numpy against the compiled kernel, side by side.

Random empty polygons of unit rows (``--rows`` per robot, 80 % of them applying), ``--robots``
robots at once, the library's weight (:data:`cbf_marl.qp.RELAX_WEIGHT`): the time of
``Backend.relax`` on each back end (best of ``--repeats``), robots per second, and whether the
two gave the same bits. Asserts nothing about time.

    python benchmarks/bench_relax.py [--robots 1 100 10000] [--rows 19] [--repeats 5]
"""

from __future__ import annotations

import argparse

import numpy as np
from bench_qp import best_of  # this folder is on the path when a benchmark runs as a script

from cbf_marl import backends, qp


def problems(n_robots: int, n_rows: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, (n_robots, n_rows))
    a_hat = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    b_hat = rng.normal(-0.5, 1.0, (n_robots, n_rows))
    mask = rng.random((n_robots, n_rows)) < 0.8
    u0 = rng.normal(0.0, 3.0, (n_robots, 2))
    return u0, a_hat, b_hat, mask


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, nargs="+", default=[1, 100, 10_000])
    parser.add_argument("--rows", type=int, default=19, help="rows per robot (N = 20: 19 pairs)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    numpy_backend, numba_backend = backends.resolve("numpy"), backends.resolve("numba")
    print("| robots | numpy ms | numba ms | numba / numpy speed-up | robots/s (numba) | same bits |")
    print("|---|---|---|---|---|---|")
    for n_robots in args.robots:
        problem = (*problems(n_robots, args.rows), qp.RELAX_WEIGHT)
        numba_backend.relax(*problem)  # compile
        slow = best_of(lambda p=problem: numpy_backend.relax(*p), args.repeats)
        fast = best_of(lambda p=problem: numba_backend.relax(*p), args.repeats)
        same = np.array_equal(numpy_backend.relax(*problem), numba_backend.relax(*problem))
        speed = f"{slow / fast:.0f}x | {n_robots / fast:,.0f}"
        print(f"| {n_robots} | {1e3 * slow:.3f} | {1e3 * fast:.3f} | {speed} | {same} |")


if __name__ == "__main__":
    main()
