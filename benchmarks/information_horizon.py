"""How fast a file may cruise when its robots know only what is near: the information horizon.

    python benchmarks/information_horizon.py

Two files of robots meet head on along a line: gaps ``d``, every robot at speed ``V`` toward the
other file, the two front robots at the boundary of their sampled safe set (closing at ``2 V``).
A robot ``k`` places behind its front that cannot know the other file exists (it senses nothing
of it, and no message that reaches it this step carries it) has the same view as in a file with
nothing ahead, so rows that let a file coast at ``V`` let it coast here too. For each ``k`` this
prints the largest ``V`` at which some input of every robot still meets every pair's (10-D) with
the ``k``-th robot of both files coasting (bisection on an LP, ``centralized.inputs_exist``),
the closed form ``k gamma (d - r_s)`` (docs/liveness.md, "One round of messages") and need_share's
cruise limit ``gamma (d - r_s) / (1 + gamma T_c)``. ``k = 1``: no messages and a sensing radius
below ``d + s`` (``s`` the front pair's distance); ``k = 2``: one round of messages.
Asserts nothing (the test: tests/test_frames.py).
"""

from __future__ import annotations

import argparse

import numpy as np

from cbf_marl.centralized import inputs_exist
from cbf_marl.params import CBFParams


def head_on_files(speed: float, gap: float, depth: int, params: CBFParams) -> tuple[np.ndarray, np.ndarray]:
    """``(positions, velocities)`` of two files of ``depth`` robots meeting head on along x; the
    left file's robots are ``0 .. depth - 1`` (front first), the right file's ``depth ..``."""
    front = params.r_s + 2.0 * speed * params.t_c + 1e-9  # the sampled set's boundary, closing at 2 V
    x = front / 2.0 + gap * np.arange(depth)
    positions = np.zeros((2 * depth, 2))
    positions[:, 0] = np.concatenate([-x, x])
    velocities = np.zeros((2 * depth, 2))
    velocities[:, 0] = np.repeat([speed, -speed], depth)
    return positions, velocities


def largest_speed(gap: float, coasting: int, params: CBFParams, depth: int = 8) -> float:
    """The largest speed (to 1e-9 m/s) at which the files of :func:`head_on_files` have a joint
    input with robot ``coasting`` of each file coasting."""

    def exists(speed: float) -> bool:
        p, v = head_on_files(speed, gap, depth, params)
        return inputs_exist(p, v, params, {coasting: (0.0, 0.0), depth + coasting: (0.0, 0.0)})

    low, high = 0.0, 50.0
    while high - low > 1e-9:
        mid = 0.5 * (low + high)
        low, high = (mid, high) if exists(mid) else (low, mid)
    return low


def main() -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    print(
        "| gamma | gap d (m) | k | largest coasting speed, LP (m/s) | k gamma (d - r_s) | need_share's cruise limit |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for gamma in (1.0, 5.0):
        params = CBFParams(gamma, 0.025, 0.08, dt=0.025)  # the goal benchmarks' parameters
        for gap in (0.16, 0.24, 0.4):
            y = gap - params.r_s
            limit = gamma * y / (1.0 + gamma * params.t_c)
            for k in (1, 2, 3):
                print(f"| {gamma:g} | {gap:g} | {k} | {largest_speed(gap, k, params):.4f} | {k * gamma * y:.4f} | "
                      f"{limit:.4f} |")  # fmt: skip


if __name__ == "__main__":
    main()
