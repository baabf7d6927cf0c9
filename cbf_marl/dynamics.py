"""Double-integrator robots (1) under a zero-order hold, and the PD nominal input."""

from __future__ import annotations

import numpy as np

from cbf_marl._formulas import double_integrator
from cbf_marl.cbf import norm


def step(
    positions: np.ndarray, velocities: np.ndarray, inputs: np.ndarray, *, mass: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Advance ``m p'' = u`` by ``dt`` with ``u`` held constant (exact for the hold).

    ``p <- p + v dt + (u/m) dt^2 / 2``, ``v <- v + (u/m) dt``.

    Args:
        positions, velocities, inputs: ``(..., N, 2)``: m, m/s and N (kg m/s^2).
        mass: robot mass m, kg.
        dt: step length, s.

    Returns:
        The new ``(positions, velocities)``.
    """
    return double_integrator(positions, velocities, inputs, mass, dt)


def pd_input(
    goal_offset: np.ndarray, velocities: np.ndarray, *, k: float, c: float, push: float = 0.0, deadband: float = 0.0
) -> np.ndarray:
    """Nominal input (1) ``u = k (goal - p) - c v``, plus an optional constant ``push``.

    Args:
        goal_offset: ``(..., 2)`` ``goal - p``, m.
        velocities: ``(..., 2)`` ``v``, m/s.
        k: position gain, N/m. c: damping, N s/m.
        push: magnitude of a constant input toward the goal (the rail experiment's 0.05 m/s^2),
            applied only farther than ``deadband`` from the goal.
        deadband: m.
    """
    u = k * goal_offset - c * velocities
    if push:
        dist = norm(goal_offset)[..., None]
        far = dist > deadband
        u = u + np.where(far, push * goal_offset / np.where(far, dist, 1.0), 0.0)
    return u
