"""A horizon per pair against one for both: how often a robot in a file is left without an input.

    python benchmarks/horizons.py [--states 20000] [--seed 0]

A robot i between a leader j ahead and a follower k behind on one line (distances uniform in
0.0801-0.4 m, speeds uniform in -1 to 1.5 m/s), the goal benchmarks' parameters (gamma 1,
``T_c = dt = 0.025`` s, ``r_s = 0.08`` m), the (42) rows. Each pair gets the horizon ``T_c`` of
the rule "longer while the pair closes" (``T_large``), ``dt`` while it separates; states where a
pair is outside its sampled set are skipped. Prints, for each ``T_large``, how many states leave
robot i's two rows (``u_x <= b_j``, ``-u_x <= b_k``) without a common input, and the same count
with one horizon for both pairs (Theorem 2-D: none). docs/liveness.md, "Beyond the brake
certificate". Asserts nothing (the test of one such state: tests/test_frames.py).
"""

from __future__ import annotations

import argparse

import numpy as np

from cbf_marl import cbf
from cbf_marl.params import CBFParams

PARAMS = CBFParams(1.0, 0.025, 0.08, dt=0.025)


def row_bound(p: np.ndarray, v: np.ndarray, other: int, params: CBFParams) -> float:
    """Robot 0's unit-scaled (42) row bound for its pair with robot ``other`` (normal along x)."""
    one = cbf.rows((p[other] - p[0])[None, None, None], (v[other] - v[0])[None, None, None], v[:1][None],
                   np.ones((1, 1, 1), dtype=bool), scheme="asymmetric", params=params)  # fmt: skip
    return float(one.b[0, 0, 0] / one.row_norm)


def in_sets(p: np.ndarray, v: np.ndarray, horizons: tuple[float, float]) -> bool:
    return all(
        cbf.h_sampled((p[o] - p[0])[None], (v[o] - v[0])[None], PARAMS.replace(t_c=t))[0] >= 0
        for o, t in zip((1, 2), horizons, strict=True)
    )


def count(states: int, seed: int, t_large: float, per_pair: bool) -> tuple[int, int]:
    """``(states in both sets, of them with no input for robot 0)``."""
    rng = np.random.default_rng(seed)
    kept = empty = 0
    for _ in range(states):
        dj, dk = rng.uniform(0.0801, 0.4, 2)
        vi, vj, vk = rng.uniform(-1.0, 1.5, 3)
        p = np.array([[0.0, 0.0], [dj, 0.0], [-dk, 0.0]])
        v = np.array([[vi, 0.0], [vj, 0.0], [vk, 0.0]])
        if per_pair:  # i closes on j when vi > vj; k closes on i when vk > vi
            horizons = (t_large if vi > vj else PARAMS.t_c, t_large if vk > vi else PARAMS.t_c)
        else:
            horizons = (t_large, t_large)
        if not in_sets(p, v, horizons):
            continue
        kept += 1
        b_j = row_bound(p, v, 1, PARAMS.replace(t_c=horizons[0]))
        b_k = row_bound(p, v, 2, PARAMS.replace(t_c=horizons[1]))
        empty += b_j + b_k < -1e-9
    return kept, empty


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--states", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"{args.states} random files, seed {args.seed}\n")
    print("| T_large (s) | rule | states in both sets | no input for the middle robot |")
    print("| --- | --- | --- | --- |")
    for t_large in (0.1, 0.25, 0.5):
        for per_pair, label in ((True, "per pair: T_large while closing, dt while separating"),
                                (False, "one horizon, T_large, for both pairs")):  # fmt: skip
            kept, empty = count(args.states, args.seed, t_large, per_pair)
            print(f"| {t_large} | {label} | {kept} | {empty} |", flush=True)


if __name__ == "__main__":
    main()
