"""The library's arithmetic, written once: pair terms, the pair condition (10) and the QP geometry.

Every function here takes floats or numpy arrays that broadcast together and uses only
arithmetic, comparisons and numpy ufuncs that numba also compiles for floats. The numpy path
(:mod:`cbf_marl.cbf`, :mod:`cbf_marl.qp`) calls them on whole arrays; the compiled path
(:mod:`cbf_marl._compiled`) compiles this file's source as it stands and calls the same
functions robot by robot. So the tests that compare the two compare two executions of one
definition, and a change here reaches both.

Rules for this file: no branches on values (use arithmetic on comparisons), no array-only
methods (``.sum``, ``axis=``), no imports but numpy. The scheme right-hand sides live in
:mod:`cbf_marl.schemes` under the same rules.

Conventions: ``(px, py) = p_j - p_i`` and ``(vx, vy) = v_j - v_i`` as robot i senses them,
``(vix, viy) = v_i``, ``d = |p_ij|``, ``(nx, ny) = p_ij / d``. Equation numbers are the paper's.
"""

from __future__ import annotations

import numpy as np

COINCIDENT = 1e-12
"""Distances below this (m) are coincident robots: no direction n exists."""
SLACK = 1e-12
"""Relative round-off allowance of the exact QP geometry (far below any ``tol``)."""
PARALLEL = 1e-14
"""``|a_l . t| <= PARALLEL``: row l is parallel to the line with tangent t."""
ACTIVE = 1e-9
"""A unit-scaled row within ``ACTIVE (1 + |b|)`` of equality counts as active."""
OPPOSITE = 1e-9
"""Two unit normals with ``|a_k + a_l| <= OPPOSITE`` are antiparallel (a dual LP support)."""
DEGENERATE = 1e-14
"""Three normals whose barycentric weights sum to at most this in size span no triangle."""
BARYCENTRIC = -1e-15
"""Barycentric weights at least this are taken as >= 0 (the normals surround the origin)."""


# ----------------------------------------------------------------------------- pair terms


def squared_distance(px, py):
    """``|p|^2`` of the vector ``(px, py)``."""
    return px * px + py * py


def distance(px, py):
    """``|p|`` of the vector ``(px, py)`` (the square root is monotone and correctly rounded, so
    the smallest of several distances is the root of the smallest :func:`squared_distance`)."""
    return np.sqrt(squared_distance(px, py))


def unit(px, py, d):
    """``(nx, ny) = p / d``, the unit direction of ``p`` given its length ``d > 0``."""
    return px / d, py / d


def curvature(nx, ny, vx, vy, d, t_c):
    """``T_c cross^2 / d^3`` of (13), with ``cross = p_ij.y v_ij.x - p_ij.x v_ij.y`` written as
    ``d (n.y v.x - n.x v.y)``."""
    cross = ny * vx - nx * vy
    return t_c * cross * cross / d


def drift_and_barrier(d, nx, ny, vx, vy, t_c, r_s):
    """``(Lf_h, h)``: the drift term (13) and the ECBF (8) of a pair."""
    vrn = nx * vx + ny * vy
    return vrn + curvature(nx, ny, vx, vy, d, t_c), d + t_c * vrn - r_s


def share(part, whole):
    """``part / whole`` of two speeds, and 1/2 when both are 0: the speed-ratio weight.

    At ``(0, 0)`` the ratio has no limit (it depends on the direction of approach); 1/2 is the
    only value that keeps a pair's two weights adding up to 1 and treats both robots alike.
    """
    at_rest = whole == 0.0
    return (part + 0.5 * at_rest) / (whole + at_rest)


def need_split(need_i, need_j, total):
    """Robot i's part of a pair's slack ``total`` when the two robots need ``need_i``, ``need_j``
    (each >= 0): its need plus half of what is left when both needs fit, else ``total`` split in
    proportion to the needs (equally when neither needs any). The two parts add up to ``total``
    and are continuous in the needs; both are >= 0 when ``total`` is."""
    surplus = total - need_i - need_j
    enough = surplus >= 0.0
    return enough * (need_i + 0.5 * surplus) + (1.0 - enough) * total * share(need_i, need_i + need_j)


def input_gain(nx, ny, t_c, mass):
    """``Lg_h = (T_c / m) n`` (12): how the pair's ECBF responds to ``u_j - u_i``."""
    return (t_c / mass) * nx, (t_c / mass) * ny


def pair_condition(d, nx, ny, vx, vy, ux, uy, t_c, gamma, r_s, mass):
    """Left side of the centralized pair condition (10), ``Lf_h + Lg_h . (u_j - u_i) + gamma h``,
    with ``(ux, uy) = u_j - u_i``; negative means the pair's safety condition is broken."""
    vrn = nx * vx + ny * vy
    drift = vrn + curvature(nx, ny, vx, vy, d, t_c)  # Lf_h (13)
    gx, gy = input_gain(nx, ny, t_c, mass)
    return drift + (gx * ux + gy * uy) + gamma * (d + t_c * vrn - r_s)


# ----------------------------------------------------------------------------- the robots and the task


def double_integrator(p, v, u, mass, dt):
    """One step ``dt`` of ``m p'' = u`` (1) with ``u`` held constant, exact for the hold, per
    coordinate: ``(p + v dt + (u/m) dt^2 / 2, v + (u/m) dt)``."""
    acceleration = u / mass
    return p + v * dt + acceleration * (0.5 * dt * dt), v + acceleration * dt


def step_reward(before, after, ux, uy, collided, progress, effort, collision, dt):
    """The dense rendezvous reward of one robot for one step: ``progress`` times the distance
    to the goal it made up (``before - after``), less ``effort |u|^2 dt``, less ``collision``
    while it collides (``collided`` 1 or 0)."""
    return progress * (before - after) - effort * (ux * ux + uy * uy) * dt - collision * collided


# ----------------------------------------------------------------------------- QP geometry


def violation(ax, ay, b, ux, uy):
    """``a . u - b``: how far ``u`` is past the row's line (positive: violated)."""
    return ax * ux + ay * uy - b


def round_off(u0x, u0y, largest_b):
    """The exact geometry's absolute slack for a robot with nominal ``u0`` and ``max |b|``."""
    return SLACK * (1.0 + abs(u0x) + abs(u0y) + largest_b)


def foot(ax, ay, b, u0x, u0y):
    """``u0`` projected onto the line ``a . u = b`` of a unit row: ``(fx, fy)``."""
    excess = violation(ax, ay, b, u0x, u0y)
    return u0x - excess * ax, u0y - excess * ay


def line_cut(ax, ay, b, fx, fy, tx, ty):
    """Row ``a . u <= b`` on the line ``f + t (tx, ty)``: ``alpha t <= beta``; returns ``(alpha, beta)``."""
    return ax * tx + ay * ty, b - (ax * fx + ay * fy)


def clip_to_interval(t_lo, t_hi):
    """The point of ``[t_lo, t_hi]`` nearest 0 (``t_lo`` if the interval is empty by round-off)."""
    return np.minimum(np.maximum(0.0, t_lo), np.maximum(t_lo, t_hi))


def is_active(ax, ay, b, ux, uy):
    """The unit row holds with equality at ``u``, to :data:`ACTIVE`."""
    return abs(violation(ax, ay, b, ux, uy)) <= ACTIVE * (1.0 + abs(b))


def cross2(px, py, qx, qy):
    """``p x q`` of two plane vectors."""
    return px * qy - py * qx


def opposite_support(akx, aky, alx, aly, bk, bl):
    """A two-row vertex of the least-violation dual LP: ``(valid, value)``, valid when the unit
    normals are antiparallel; then ``min_u max(a_k.u - b_k, a_l.u - b_l) = -(b_k + b_l) / 2``."""
    return distance(akx + alx, aky + aly) <= OPPOSITE, -0.5 * (bk + bl)


def triple_support(akx, aky, alx, aly, amx, amy, bk, bl, bm):
    """A three-row vertex of the dual LP ``max -lambda . b  s.t.  sum lambda a = 0, sum lambda = 1,
    lambda >= 0``: ``(valid, value)``, valid when the normals surround the origin, with
    ``lambda`` the barycentric weights ``(a_l x a_m, a_m x a_k, a_k x a_l) / total``."""
    l0 = cross2(alx, aly, amx, amy)
    l1 = cross2(amx, amy, akx, aky)
    l2 = cross2(akx, aky, alx, aly)
    total = l0 + l1 + l2
    spans = abs(total) > DEGENERATE
    total = total + (1.0 - spans)  # unchanged where it spans; 1 elsewhere, never a 0 division
    l0 = l0 / total
    l1 = l1 / total
    l2 = l2 / total
    valid = spans & (l0 >= BARYCENTRIC) & (l1 >= BARYCENTRIC) & (l2 >= BARYCENTRIC)
    return valid, -(l0 * bk + l1 * bl + l2 * bm)
