"""Differential-drive robots (unicycles with acceleration inputs) guarded through a look-ahead point.

A unicycle at axle position ``p`` with heading ``theta``, forward speed ``v`` and turn rate
``omega`` has inputs ``(a, alpha) = (v', omega')``. The point ``q = p + l h`` a distance ``l``
ahead of the axle (``h = (cos theta, sin theta)``, ``h_perp = (-sin theta, cos theta)``) moves with

    q' = v h + l omega h_perp,
    q'' = (a - l omega^2) h + (v omega + l alpha) h_perp,

so for ``l > 0`` the map ``(a, alpha) <-> w = q''`` is invertible at every state
(:func:`point_input`, :func:`unicycle_input`): the point is a double integrator (1) with input
``w`` (unit mass), exactly, when the drive applies the map continuously (the robot's inner loop,
faster than the filter). Every CBF row of the library then applies to the points unchanged, and
since ``|p - q| = l`` always, points kept ``r_s`` apart keep the bodies' axles ``r_s - 2 l`` apart
at every time (the body guarantee, ``Scenario.body_distance``).

The heading follows the point's velocity: ``theta' = omega = (q' . h_perp) / l``; over a held step
``q'(t) = q'(0) + w t`` is known, and :func:`heading_after` integrates ``theta`` with RK4.
"""

from __future__ import annotations

import numpy as np

HEADING_STEP = 0.05
"""The heading's RK4 substep: at most ``HEADING_STEP`` over the fastest rate ``|q'| / l`` of the
step (``theta`` relaxes toward ``q'`` at that rate), at least 8 substeps a step; the local error
is ``O(HEADING_STEP^5)``. Against a fine simulation of the whole unicycle: below 1e-7 rad per
0.05 s step (``tests/test_unicycle.py``). The heading moves only the axle behind the point, by
``l`` times its error; the point, which the filter guards, is exact."""


def heading_vectors(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(h, h_perp)``, each ``(..., 2)``: the heading's unit vector and its left normal."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)


def point_of(axle: np.ndarray, theta: np.ndarray, look_ahead: float) -> np.ndarray:
    """``q = p + l h``: the look-ahead point of axles ``(..., 2)`` with headings ``(...)``."""
    return axle + look_ahead * heading_vectors(theta)[0]


def axle_of(point: np.ndarray, theta: np.ndarray, look_ahead: float) -> np.ndarray:
    """``p = q - l h``: the axle behind the look-ahead point."""
    return point - look_ahead * heading_vectors(theta)[0]


def drive_speeds(point_velocity: np.ndarray, theta: np.ndarray, look_ahead: float) -> tuple[np.ndarray, np.ndarray]:
    """``(v, omega)``: the forward speed and turn rate that move the point at ``q'``:
    ``v = q' . h``, ``omega = q' . h_perp / l``."""
    h, h_perp = heading_vectors(theta)
    forward = np.einsum("...k,...k->...", point_velocity, h)
    return forward, np.einsum("...k,...k->...", point_velocity, h_perp) / look_ahead


def unicycle_input(
    w: np.ndarray, point_velocity: np.ndarray, theta: np.ndarray, look_ahead: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(a, alpha)`` that give the point the acceleration ``w (..., 2)``:
    ``a = w . h + l omega^2``, ``alpha = (w . h_perp - v omega) / l``."""
    h, h_perp = heading_vectors(theta)
    v, omega = drive_speeds(point_velocity, theta, look_ahead)
    a = np.einsum("...k,...k->...", w, h) + look_ahead * omega * omega
    alpha = (np.einsum("...k,...k->...", w, h_perp) - v * omega) / look_ahead
    return a, alpha


def point_input(
    a: np.ndarray, alpha: np.ndarray, point_velocity: np.ndarray, theta: np.ndarray, look_ahead: float
) -> np.ndarray:
    """``w = (a - l omega^2) h + (v omega + l alpha) h_perp``: the point's acceleration under the
    drive's ``(a, alpha)`` (the inverse of :func:`unicycle_input`)."""
    h, h_perp = heading_vectors(theta)
    v, omega = drive_speeds(point_velocity, theta, look_ahead)
    return (a - look_ahead * omega * omega)[..., None] * h + (v * omega + look_ahead * alpha)[..., None] * h_perp


def heading_rate(theta: np.ndarray, point_velocity: np.ndarray, look_ahead: float) -> np.ndarray:
    """``theta' = (q' . h_perp) / l``."""
    return (point_velocity[..., 1] * np.cos(theta) - point_velocity[..., 0] * np.sin(theta)) / look_ahead


def heading_after(
    theta: np.ndarray, point_velocity: np.ndarray, w: np.ndarray, look_ahead: float, dt: float
) -> np.ndarray:
    """The headings ``(...)`` after a step ``dt`` in which every point's velocity goes
    ``q'(t) = point_velocity + w t`` (``w`` held): RK4 on :func:`heading_rate`, whole arrays,
    in substeps of :data:`HEADING_STEP` over the fastest rate."""
    fastest = float(np.max(np.hypot(*np.moveaxis(np.abs(point_velocity) + np.abs(w) * dt, -1, 0)), initial=0.0))
    substeps = int(min(4096, max(8, np.ceil(fastest * dt / (look_ahead * HEADING_STEP)))))
    h = dt / substeps
    for k in range(substeps):
        t = k * h
        k1 = heading_rate(theta, point_velocity + w * t, look_ahead)
        k2 = heading_rate(theta + 0.5 * h * k1, point_velocity + w * (t + 0.5 * h), look_ahead)
        k3 = heading_rate(theta + 0.5 * h * k2, point_velocity + w * (t + 0.5 * h), look_ahead)
        k4 = heading_rate(theta + h * k3, point_velocity + w * (t + h), look_ahead)
        theta = theta + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return theta


def initial_headings(velocities: np.ndarray, goal_offset: np.ndarray) -> np.ndarray:
    """``(...)`` a start's headings: along the velocity where the robot moves, else toward the
    goal, else 0."""
    toward = np.where((np.abs(velocities) > 0).any(axis=-1, keepdims=True), velocities, goal_offset)
    return np.arctan2(toward[..., 1], toward[..., 0])
