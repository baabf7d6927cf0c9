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


def drift_and_barrier(d, nx, ny, vx, vy, bend, t_c, r_s):
    """``(Lf_h, h)``: the drift term (13) and the ECBF (8) of a pair, with ``bend`` the drift's
    curvature term (:func:`frame`)."""
    vrn = nx * vx + ny * vy
    return vrn + bend, d + t_c * vrn - r_s


def witness(px, py, vx, vy, t_c, sampled):
    """The point ``q`` of the segment ``[p, p + T_c v]`` nearest the origin when ``sampled`` is 1,
    and ``p`` itself (exactly) when it is 0.

    ``p + T_c v`` is where the pair would be after ``T_c`` at its present relative velocity; the
    segment misses the open disk of radius ``r_s`` exactly when some unit ``e`` has
    ``e . p >= r_s`` and ``e . (p + T_c v) >= r_s``, and ``q / |q|`` is the ``e`` with the most room
    (``e . x >= |q|`` on the whole segment). It is the direction of the sampled-data rows
    (docs/guarantees.md)."""
    vv = squared_distance(vx, vy)
    scale = t_c * vv
    reach = -(px * vx + py * vy) / (scale + (scale == 0.0))
    s = sampled * np.minimum(np.maximum(reach, 0.0), 1.0)
    return px + s * t_c * vx, py + s * t_c * vy


def frame(px, py, vx, vy, d, nx, ny, t_c, sampled):
    """``(d_used, ex, ey, bend)``: the distance, unit direction and curvature term the rows of a
    pair are built from, given its distance ``d > 0`` and direction ``n``.

    Continuous time (``sampled`` 0, the paper): ``(d, n, T_c cross^2 / d^3)``, bit for bit.
    Sampled data (``sampled`` 1): the direction ``e = q / |q|`` of :func:`witness`, the distance
    along it ``e . p`` and no curvature term: the rows of the one-dimensional double integrator
    along a fixed ``e``, which a zero-order hold keeps exact (docs/guarantees.md). Where the
    segment passes within :data:`COINCIDENT` of the origin (far outside the safe set) ``e = n``.
    """
    qx, qy = witness(px, py, vx, vy, t_c, sampled)
    dq = distance(qx, qy)
    usable = sampled * (dq >= COINCIDENT)
    dq = dq + (dq < COINCIDENT)  # never a 0 division; unused there
    ex = nx + usable * (qx / dq - nx)
    ey = ny + usable * (qy / dq - ny)
    d_used = d + usable * (ex * px + ey * py - d)
    return d_used, ex, ey, (1.0 - sampled) * curvature(nx, ny, vx, vy, d, t_c)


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
    enough = (surplus >= 0.0) * 1.0  # a number, not a bool: 1 - enough on every array library
    return enough * (need_i + 0.5 * surplus) + (1.0 - enough) * total * share(need_i, need_i + need_j)


def input_gain(nx, ny, t_gain, mass):
    """``Lg_h = (T_c / m) n`` (12): how the pair's ECBF responds to ``u_j - u_i`` (``t_gain``:
    ``T_c``, or ``T_c + dt/2`` for the sampled-data condition)."""
    return (t_gain / mass) * nx, (t_gain / mass) * ny


def pair_condition(d, nx, ny, vx, vy, ux, uy, bend, t_c, t_gain, gamma, r_s, mass):
    """Left side of the centralized pair condition (10), ``Lf_h + Lg_h . (u_j - u_i) + gamma h``,
    with ``(ux, uy) = u_j - u_i``; negative means the pair's safety condition is broken.

    ``(d, n, bend)`` come from :func:`frame`; ``t_gain`` is the input's time constant, ``T_c``
    in continuous time (12) and ``T_c + dt/2`` for the sampled-data condition (10-D)."""
    drift, barrier = drift_and_barrier(d, nx, ny, vx, vy, bend, t_c, r_s)  # Lf_h (13), h (8)
    return pair_condition_of(drift, barrier, nx, ny, ux, uy, t_gain, gamma, mass)


def pair_condition_of(drift, barrier, nx, ny, ux, uy, t_gain, gamma, mass):
    """:func:`pair_condition` from the pair's drift and ECBF (:func:`drift_and_barrier`) and its
    direction, for ``u_j - u_i = (ux, uy)``: what a pair's terms kept from building its rows need
    to give its (10) for any inputs."""
    gx, gy = input_gain(nx, ny, t_gain, mass)
    return drift + (gx * ux + gy * uy) + gamma * barrier


# ----------------------------------------------------------------------------- static obstacles

# A robot and a static convex obstacle O are a pair whose second member does not move and takes
# no share: the robot takes the whole row (10) with u_j = 0 and v_j = 0. Seen from the robot at p,
# with v its velocity, the obstacle sweeps over the horizon T_c the convex set
# P = {s - p - lam T_c v : s in O, lam in [0, sampled]}; its point nearest the origin is the
# witness q, e = q / |q| the row's direction, and the support of O along e, min_s e . (s - p),
# its distance (docs/guarantees.md, "Obstacles"). For a point obstacle P is the pair's segment
# and this is :func:`frame`.


def segment_nearest(ax, ay, bx, by):
    """The point of the segment ``[a, b]`` nearest the origin (``a`` for a degenerate one)."""
    wx = bx - ax
    wy = by - ay
    ww = squared_distance(wx, wy)
    t = -(ax * wx + ay * wy) / (ww + (ww == 0.0))
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    return ax + t * wx, ay + t * wy


def nearer(qx, qy, rx, ry):
    """Of the points ``q`` and ``r``, the one nearer the origin (``q`` on a tie)."""
    take = squared_distance(rx, ry) < squared_distance(qx, qy)
    return qx + take * (rx - qx), qy + take * (ry - qy)


def swept_segment_nearest(ax, ay, bx, by, wx, wy):
    """The point nearest the origin of the parallelogram ``{a + t (b - a) + lam w}``, ``t``,
    ``lam`` in [0, 1], from its four edges (the origin inside it is outside every safe set: the
    nearest edge point is returned, which no row then certifies). ``w = 0``: the segment's own."""
    qx, qy = segment_nearest(ax, ay, bx, by)
    rx, ry = segment_nearest(ax + wx, ay + wy, bx + wx, by + wy)
    qx, qy = nearer(qx, qy, rx, ry)
    rx, ry = segment_nearest(ax, ay, ax + wx, ay + wy)
    qx, qy = nearer(qx, qy, rx, ry)
    rx, ry = segment_nearest(bx, by, bx + wx, by + wy)
    return nearer(qx, qy, rx, ry)


def obstacle_row(ex, ey, d, vix, viy, bend, t_c, t_gain, gamma, r_o, mass):
    """Robot i's whole row ``a . u_i <= b`` for a static obstacle, from its frame: direction
    ``e`` toward the obstacle, distance ``d`` along it (the obstacle's support), the curvature
    term ``bend`` (0 for a wall or in sampled data) and the clearance ``r_o``: (10) with the
    obstacle as a neighbour at rest, ``a = (t_gain / m) e``, ``b = Lf_h + gamma h`` with
    ``v_ij = -v_i``. Returns ``(ax, ay, b)``. Theorem 2's brake input satisfies it whenever
    ``d >= r_o``: ``a . u = -(1 + gamma T_c) e . v_i``, and ``b`` exceeds that by
    ``bend + gamma (d - r_o)``."""
    drift, barrier = drift_and_barrier(d, ex, ey, -vix, -viy, bend, t_c, r_o)
    gx, gy = input_gain(ex, ey, t_gain, mass)
    return gx, gy, drift + gamma * barrier


def circle_frame(cx, cy, vix, viy, t_c, sampled):
    """``(ex, ey, d, bend)`` of a disc obstacle whose centre is at ``c`` from the robot (the
    disc's radius is added to the clearance): :func:`frame` of the pair (robot, centre at rest)."""
    d = distance(cx, cy)
    dd = d + (d < COINCIDENT)  # a robot at the centre is far outside the set; no 0 division
    nx, ny = unit(cx, cy, dd)
    d_used, ex, ey, bend = frame(cx, cy, -vix, -viy, dd, nx, ny, t_c, sampled)
    return ex, ey, d_used, bend


def segment_frame(ax, ay, bx, by, vix, viy, t_c, sampled):
    """``(ex, ey, d, bend)`` of a segment obstacle ``[a, b]`` (from the robot): the witness of
    its sweep over ``T_c`` (:func:`swept_segment_nearest`; in continuous time its nearest point),
    the support ``min(e . a, e . b)`` along it, and no curvature term (conservative: the distance
    to a convex set is a convex function, so its curvature term is >= 0)."""
    wx = -sampled * t_c * vix
    wy = -sampled * t_c * viy
    qx, qy = swept_segment_nearest(ax, ay, bx, by, wx, wy)
    dq = distance(qx, qy)
    dq = dq + (dq < COINCIDENT)
    ex = qx / dq
    ey = qy / dq
    d = np.minimum(ex * ax + ey * ay, ex * bx + ey * by)
    return ex, ey, d, 0.0 * d


def quadratic_value(c0, c1, c2, t):
    """``c0 + c1 t + c2 t^2 / 2``: a coordinate of the held step at time ``t``."""
    return c0 + c1 * t + 0.5 * c2 * t * t


def quadratic_min(c0, c1, c2, dt):
    """``min`` over ``t`` in ``[0, dt]`` of ``c0 + c1 t + c2 t^2 / 2``: the ends, or the vertex
    where the parabola opens upward inside the step."""
    ends = np.minimum(c0, quadratic_value(c0, c1, c2, dt))
    curved = c2 > 0.0
    t = -c1 / (c2 + (1.0 - curved))
    t = t * (curved * (t > 0.0) * (t < dt))  # 0 (an end) where the vertex does not count
    return np.minimum(ends, quadratic_value(c0, c1, c2, t))


def quadratic_roots(c0, c1, c2):
    """``(t1, t2, real)``: the roots of ``c0 + c1 t + c2 t^2 / 2 = 0`` (the linear one twice where
    ``c2`` is 0) and whether they exist."""
    disc = c1 * c1 - 2.0 * c2 * c0
    root = np.sqrt(np.maximum(disc, 0.0))
    quad = c2 != 0.0
    line = (1.0 - quad) * (c1 != 0.0)
    linear = -c0 / (c1 + (c1 == 0.0))
    t1 = quad * (-c1 - root) / (c2 + (1.0 - quad)) + (1.0 - quad) * linear
    t2 = quad * (-c1 + root) / (c2 + (1.0 - quad)) + (1.0 - quad) * linear
    return t1, t2, quad * (disc >= 0.0) + line


SEGMENT_FOOT = 1e-12
"""A robot's foot this far past an end of a segment still counts as on it (round-off)."""


def held_line_candidate(s0, s1, s2, f0, f1, f2, t, real, dt, best):
    """``best`` lowered to ``|s(t)|`` where the time ``t`` is real, in the step, and the foot
    ``f(t)`` on the segment (``s``: the signed distance to its line, ``f``: the foot's place
    along it, both quadratics of the held step)."""
    ok = real * (t >= 0.0) * (t <= dt)
    t = t * ok
    foot = quadratic_value(f0, f1, f2, t)
    ok = ok * (foot >= -SEGMENT_FOOT) * (foot <= 1.0 + SEGMENT_FOOT)
    return np.minimum(best, abs(quadratic_value(s0, s1, s2, t)) + (1.0 - ok) * 1e300)


def held_line_minimum(s0, s1, s2, f0, f1, f2, dt, best):
    """``min(best, min |s(t)|)`` over the times of the step whose foot is on the segment: on each
    stretch between the candidate times (the ends, the vertex of ``s``, its roots and the times the
    foot reaches an end) ``|s|`` is monotone, so the least candidate is the minimum (exact)."""
    best = held_line_candidate(s0, s1, s2, f0, f1, f2, 0.0 * s0, 1.0 + 0.0 * s0, dt, best)
    best = held_line_candidate(s0, s1, s2, f0, f1, f2, 0.0 * s0 + dt, 1.0 + 0.0 * s0, dt, best)
    curved = s2 != 0.0
    best = held_line_candidate(s0, s1, s2, f0, f1, f2, -s1 / (s2 + (1.0 - curved)), curved, dt, best)
    for c0, c1, c2 in ((s0, s1, s2), (f0, f1, f2), (f0 - 1.0, f1, f2)):
        t1, t2, real = quadratic_roots(c0, c1, c2)
        best = held_line_candidate(s0, s1, s2, f0, f1, f2, t1, real, dt, best)
        best = held_line_candidate(s0, s1, s2, f0, f1, f2, t2, real, dt, best)
    return best


def held_segment_minimum(ax, ay, bx, by, vx, vy, ux, uy, dt):
    """The exact closest approach over a held step of a robot to the segment ``[a, b]`` (``a``,
    ``b`` relative to the robot at the step's start, ``v``, ``u`` its velocity and acceleration):
    the ends' :func:`held_squared_minimum`, and its line where the foot is on the segment."""
    end_a = held_squared_minimum(ax, ay, -vx, -vy, -ux, -uy, dt)
    end_b = held_squared_minimum(bx, by, -vx, -vy, -ux, -uy, dt)
    best = np.sqrt(np.minimum(end_a, end_b))
    wx = bx - ax
    wy = by - ay
    length2 = squared_distance(wx, wy)
    length = np.sqrt(length2)
    nx = -wy / length
    ny = wx / length
    s0 = -(ax * nx + ay * ny)  # the robot's signed distance to the line, and its foot along [a, b]
    f0 = -(ax * wx + ay * wy) / length2
    s1 = vx * nx + vy * ny
    f1 = (vx * wx + vy * wy) / length2
    s2 = ux * nx + uy * ny
    f2 = (ux * wx + uy * wy) / length2
    return held_line_minimum(s0, s1, s2, f0, f1, f2, dt, best)


# ----------------------------------------------------------------------------- the robots and the task


def double_integrator(p, v, u, mass, dt):
    """One step ``dt`` of ``m p'' = u`` (1) with ``u`` held constant, exact for the hold, per
    coordinate: ``(p + v dt + (u/m) dt^2 / 2, v + (u/m) dt)``."""
    acceleration = u / mass
    return p + v * dt + acceleration * (0.5 * dt * dt), v + acceleration * dt


HOLD_SCREEN = 1e-9
"""The relative margin of :func:`held_screen`: far beyond the round-off of a closest approach."""


def held_screen(known, reach):
    """The squared end distance beyond which a pair cannot come within ``sqrt(known)`` during a
    held step in which its two robots stray at most ``reach`` in all from their end positions
    (:func:`held_stray`): the pair's distance stays above its end distance less ``reach``. With the
    margin :data:`HOLD_SCREEN`, a pair past it has its computed closest approach above ``known``."""
    return held_screen_root(np.sqrt(known), reach)


def held_screen_root(root, reach):
    """:func:`held_screen` of ``known = root^2``, for a caller that has the root."""
    return (root * (1.0 + HOLD_SCREEN) + reach) ** 2


def held_stray(vx, vy, ux, uy, mass, dt):
    """The farthest a robot at velocity ``v`` with input ``u`` held is from its end position
    during the step: going back from the end, ``|p(t) - p(dt)| <= |v_end| s + |u/m| s^2 / 2`` with
    ``s = dt - t``, so at most ``|v + (u/m) dt| dt + |u/m| dt^2 / 2``."""
    ax, ay = ux / mass, uy / mass
    return distance(vx + ax * dt, vy + ay * dt) * dt + distance(ax, ay) * (0.5 * dt * dt)


HOLD_BISECTIONS = 48
"""Bisection steps of :func:`held_squared_minimum` on each monotone piece: the time of a minimum
to ``dt / 2^48``, so the squared distance there to round-off (it is flat at a minimum)."""


def held_offset(px, py, vx, vy, ax, ay, t):
    """``p + v t + a t^2 / 2``: a pair's relative position ``t`` into a step with its relative
    acceleration ``a = (u_j - u_i) / m`` held (the double integrator (1) under the hold)."""
    return px + t * (vx + 0.5 * t * ax), py + t * (vy + 0.5 * t * ay)


def held_slope(px, py, vx, vy, ax, ay, t):
    """Half the time derivative of ``|p(t)|^2`` along the held step: ``p(t) . (v + a t)``."""
    qx, qy = held_offset(px, py, vx, vy, ax, ay, t)
    return qx * (vx + t * ax) + qy * (vy + t * ay)


def held_descent(px, py, vx, vy, ax, ay, lo, hi):
    """The time of the least distance on ``[lo, hi]``, a piece where :func:`held_slope` is
    monotone: ``lo`` where the slope is already non-negative there (the distance grows from
    ``lo``), ``hi`` where it is still negative at ``hi`` (the distance falls up to ``hi``), else
    (a sign change from negative to non-negative: the one minimum of an increasing piece) the time
    of the change, by :data:`HOLD_BISECTIONS` bisection steps. On a decreasing piece the result is
    an end, a valid candidate. Only pieces with a sign change bisect (22 of the 17,043 pieces
    that :func:`held_lower_bound` let through in 80 steps of five symmetric ``paper_2d``
    episodes), and none at all when no element of the call has one."""
    falling = held_slope(px, py, vx, vy, ax, ay, lo) < 0.0
    change = falling & (held_slope(px, py, vx, vy, ax, ay, hi) >= 0.0)
    end = lo + falling * (hi - lo)
    if not np.any(change):
        return end
    for _ in range(HOLD_BISECTIONS):
        mid = 0.5 * (lo + hi)
        down = held_slope(px, py, vx, vy, ax, ay, mid) < 0.0
        lo = lo + down * (mid - lo)
        hi = mid + down * (hi - mid)
    return end + change * (0.5 * (lo + hi) - end)


def held_squared_minimum(px, py, vx, vy, ax, ay, dt):
    """``min_{0 <= t <= dt} |p + v t + a t^2/2|^2``: the exact closest approach of a pair within a
    step of the zero-order hold (``p``, ``v`` relative at the step's start, ``a`` the relative
    acceleration), not only at the samples.

    The squared distance is a quartic in ``t``; its minima are the ends or roots of the cubic
    :func:`held_slope`, which is monotone between the roots of its derivative
    ``1.5 |a|^2 t^2 + 3 (v . a) t + |v|^2 + p . a``. So the step splits into at most three
    monotone pieces, each holding at most one minimum, found by :func:`held_descent`; the least
    of the five candidates (ends and pieces) is the minimum. Every candidate is a time of the step,
    so the result is never below the true minimum by more than round-off."""
    qa = 1.5 * squared_distance(ax, ay)
    qb = 3.0 * (vx * ax + vy * ay)
    qc = squared_distance(vx, vy) + px * ax + py * ay
    disc = qb * qb - 4.0 * qa * qc
    real = (qa > 0.0) * (disc > 0.0)
    root = np.sqrt(np.maximum(disc, 0.0))
    twice = 2.0 * qa + (qa == 0.0)
    t1 = np.minimum(np.maximum(real * (-qb - root) / twice, 0.0), dt)
    t2 = np.minimum(np.maximum(real * (-qb + root) / twice, t1), dt)
    best = squared_distance(px, py)
    for lo, hi in ((0.0 * t1, t1), (t1, t2), (t2, 0.0 * t2 + dt)):
        t = held_descent(px, py, vx, vy, ax, ay, lo, hi)
        qx, qy = held_offset(px, py, vx, vy, ax, ay, t)
        best = np.minimum(best, squared_distance(qx, qy))
    qx, qy = held_offset(px, py, vx, vy, ax, ay, dt)
    return np.minimum(best, squared_distance(qx, qy))


HOLD_MONOTONE = 1e-9
"""The relative margin of :func:`held_monotone_minimum`'s sign test, against the round-off of
the slope's coefficients (about 1e-16 of the sum of their terms' sizes)."""


def held_monotone_minimum(px, py, vx, vy, ax, ay, dt):
    """``(value, settled)``: where the distance of a pair over a held step is monotone, its
    minimum is the nearer end, ``value = min(|p|^2, |p(dt)|^2)``, and ``settled`` is true; elsewhere
    ``settled`` is false and only :func:`held_squared_minimum` gives the minimum.

    The slope :func:`held_slope` is the cubic ``c0 + c1 t + c2 t^2 + c3 t^3`` with ``c0 = p . v``,
    ``c1 = |v|^2 + p . a``, ``c2 = 1.5 v . a`` and ``c3 = |a|^2 / 2 >= 0``. On ``[0, dt]`` it is at
    least ``c0 + min(c1, 0) dt + min(c2, 0) dt^2`` and at most ``c0 + max(c1, 0) dt +
    max(c2, 0) dt^2 + c3 dt^3``: a lower bound above 0 (the distance only grows) or an upper
    bound below 0 (it only falls), each by :data:`HOLD_MONOTONE` of the terms' sizes, settles it.
    Within one step most pairs are one or the other (a turn of the relative motion within 25 ms
    is rare), and the test costs no root, square root or division."""
    c0 = px * vx + py * vy
    c1 = squared_distance(vx, vy) + px * ax + py * ay
    c2 = 1.5 * (vx * ax + vy * ay)
    c3 = 0.5 * squared_distance(ax, ay)
    size = (
        abs(px * vx) + abs(py * vy) + (squared_distance(vx, vy) + abs(px * ax) + abs(py * ay)) * dt
        + 1.5 * (abs(vx * ax) + abs(vy * ay)) * dt * dt + c3 * dt * dt * dt
    )  # fmt: skip
    slack = HOLD_MONOTONE * size
    low = c0 + np.minimum(c1, 0.0) * dt + np.minimum(c2, 0.0) * (dt * dt)
    high = c0 + np.maximum(c1, 0.0) * dt + np.maximum(c2, 0.0) * (dt * dt) + c3 * (dt * dt * dt)
    qx, qy = held_offset(px, py, vx, vy, ax, ay, dt)
    return np.minimum(squared_distance(px, py), squared_distance(qx, qy)), (low > slack) | (high < -slack)


def held_lower_bound(px, py, qx, qy, ax, ay, dt):
    """A cheap lower bound on the closest approach within a held step from ``p`` (start) to ``q``
    (end): the distance from the origin to the chord ``[p, q]`` less ``|a| dt^2 / 8``, the most the
    parabola strays from its chord. Pairs whose bound exceeds what is already known skip
    :func:`held_squared_minimum`."""
    cx = qx - px
    cy = qy - py
    cc = squared_distance(cx, cy)
    s = np.minimum(np.maximum(-(px * cx + py * cy) / (cc + (cc == 0.0)), 0.0), 1.0)
    return distance(px + s * cx, py + s * cy) - distance(ax, ay) * (0.125 * dt * dt)


def step_reward(before, after, ux, uy, collided, progress, effort, collision, dt):
    """The dense rendezvous reward of one robot for one step: ``progress`` times the distance
    to the goal it made up (``before - after``), less ``effort |u|^2 dt``, less ``collision``
    while it collides (``collided`` 1 or 0)."""
    return progress * (before - after) - effort * (ux * ux + uy * uy) * dt - collision * collided


# ----------------------------------------------------------------------------- liveness


def unit_clip(x):
    """``x`` clipped to ``[0, 1]``."""
    return np.minimum(np.maximum(x, 0.0), 1.0)


def turn_weight(d, reach, r_s):
    """``w(d)`` of the right-hand rule (:class:`cbf_marl.liveness.RightHandRule`): 1 up to
    ``r_s``, 0 from ``reach r_s``, linear between."""
    return unit_clip((reach * r_s - d) / ((reach - 1.0) * r_s))


def blocking(vx, vy, nx, ny, move_speed):
    """How much a neighbour of velocity ``v`` in the sensed direction ``n`` blocks (the
    roundabout, :class:`cbf_marl.liveness.Roundabout`): standing (``1 - |v| / move_speed``) plus
    coming toward the robot (``-v . n / move_speed``), each clipped to ``[0, 1]``, capped at 1."""
    standing = unit_clip(1.0 - distance(vx, vy) / move_speed)
    coming = unit_clip(-(vx * nx + vy * ny) / move_speed)
    return np.minimum(1.0, standing + coming)


def turn_gain(nx, ny, hx, hy, weight, blocks):
    """How hard one neighbour pushes a robot to its right in the right-hand rule: ``weight
    max(0, n . h) blocks``, with ``weight = w(d)`` (:func:`turn_weight`), ``h`` the robot's unit
    heading and ``blocks`` :func:`blocking` (1 for the plain rule). The push is along ``R n =
    (n_y, -n_x)``, n turned by -90 degrees."""
    return weight * np.maximum(0.0, nx * hx + ny * hy) * blocks


# ----------------------------------------------------------------------------- QP geometry


def speed_row_bound(nx, ny, c, vx, vy, brake_gain, gain):
    """The bound ``b`` of a speed row ``n . u <= b`` (Theorem 2-U): the input-limit row
    ``n . u <= c`` scaled to speeds, ``n . v <= c / K`` with ``K`` Theorem 2's brake gain, as a
    CBF row ``n . u <= gain (c / K - n . v)`` (``gain = K`` in continuous time, ``m / dt`` for
    the hold: then it says ``n . v+ <= c / K`` at the next sample). The brake input ``-K v``
    satisfies it whenever ``n . v <= c / K`` for every row of a centrally symmetric limit."""
    return gain * (c / brake_gain - (nx * vx + ny * vy))


def scale_into(ux, uy, worst):
    """``u`` scaled toward 0 onto a limit polygon it leaves: ``worst`` is ``max_k n_k . u / c_k``
    over the polygon's rows (``<= 1``: inside, unchanged)."""
    scale = 1.0 / np.maximum(worst, 1.0)
    return ux * scale, uy * scale


def violation(ax, ay, b, ux, uy):
    """``a . u - b``: how far ``u`` is past the row's line (positive: violated)."""
    return ax * ux + ay * uy - b


def round_off(u0x, u0y, largest_b):
    """The exact geometry's absolute slack for a robot with nominal ``u0`` and ``max |b|``."""
    return SLACK * (1.0 + abs(u0x) + abs(u0y) + largest_b)


def tol_relaxation(least, slack, tol):
    """How far a polygon empty by its least violation ``least`` (at most ``tol``) is relaxed to
    be solved: by ``least`` plus the geometry's round-off ``slack``, never by more than ``tol``."""
    return np.minimum(tol, least + slack)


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


ENUMERATE_MAX_ROWS = 40
"""Rows up to which a robot's least violation enumerates the dual LP's vertices (O(M^3)); above
it, constraint generation on the enumeration (working sets of at most
:data:`LEAST_WORKING_MAX_ROWS` rows)."""

LEAST_WORKING_MAX_ROWS = 64
"""The most rows a working set of the constraint generation enumerates; a robot whose set grows
past it goes to HiGHS. Measured: in a crowd of 100 (``antipodal_swap``, symmetric) the 12 rows of
smallest ``b`` are often all on one side of the robot, the doubling that bounds them passes 40
rows, and at a cap of 40 all 875 such robots of 5 episodes went to HiGHS (about 1 ms each, and the
Python path around it); at 64, one did."""
LEAST_START_ROWS = 12
"""Rows of a robot's first working set in the least violation's constraint generation (its
rows of smallest ``b``: the ones that can bind); also the HiGHS LP's first working set."""
LEAST_GENERATION_ROUNDS = 8
"""Rounds of the constraint generation before a robot goes to HiGHS."""
LEAST_GENERATION_SLACK = 1e-9
"""Relative slack of the generation's check: a point of the working rows relaxed by their value
``t (1 + this)`` that keeps every other row within twice that attains ``t`` (HiGHS's tolerance)."""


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


# ----------------------------------------------------------------------------- the fallback policy

WITHIN_TOL = 0
"""A robot whose polygon is empty by at most ``tol`` has a solution: the relaxed projection."""
FALLBACK_RELAX = 1
"""``on_infeasible="relax"``: the relax fallback's minimiser (:func:`relax_start` ...)."""
FALLBACK_NOMINAL = 2
"""``on_infeasible="nominal"``: the reference input unchanged."""
FALLBACK_BRAKE = 3
"""``on_infeasible="brake"``: Theorem 2's brake input ``-brake_gain v_i``."""
FALLBACK_RAISE = 4
"""``on_infeasible="raise"``: the input is left as the reference and the caller raises."""


def empty_action(least, tol, fallback):
    """What a robot whose polygon is empty gets, from its least worst violation ``least`` and
    the policy's ``fallback`` code: :data:`WITHIN_TOL` where ``least <= tol`` (a solution), else
    ``fallback``. The one decision both back ends follow (:class:`cbf_marl.qp.FallbackPolicy`)."""
    return fallback * (least > tol)


# ----------------------------------------------------------------------------- the relax fallback

RELAX_ITERATIONS = 100
"""Damped Newton iterations of the relax fallback at most (a robot is done much sooner)."""
RELAX_HALVINGS = 30
"""Step sizes ``1, 1/2, ..., 2^-(RELAX_HALVINGS - 1)`` of its line search."""
ARMIJO = 1e-4
"""Sufficient decrease of its line search: ``F(u + s d) <= F(u) + ARMIJO s (grad F . d)``."""


def relax_start(ux, uy, u0x, u0y):
    """The relax objective ``F`` and its gradient and Hessian ``(f, g0, g1, h00, h01, h11)`` at
    ``u`` before any row: ``|u - u0|^2``, ``2 (u - u0)``, ``2 I``. Rows join by :func:`relax_row`
    and :func:`relax_penalty`, in row order on both paths."""
    dx = ux - u0x
    dy = uy - u0y
    two = 2.0 + 0.0 * dx
    return dx * dx + dy * dy, 2.0 * dx, 2.0 * dy, two, 0.0 * dx, two


def relax_penalty(f, excess, weight):
    """``F`` with one more row's penalty ``weight excess^2`` added."""
    return f + weight * excess * excess


def relax_excess(ax, ay, b, ux, uy, applies):
    """A unit row's violation at ``u`` where positive and the row applies, else 0: the
    relax penalty's term is ``weight`` times its square."""
    return applies * np.maximum(violation(ax, ay, b, ux, uy), 0.0)


def relax_row(ax, ay, excess, weight, g0, g1, h00, h01, h11):
    """The gradient ``(g0, g1)`` and Hessian ``(h00, h01, h11)`` of the relax objective
    ``F(u) = |u - u0|^2 + weight sum_k excess_k^2`` with one more row added (its excess >= 0)."""
    pull = 2.0 * weight * excess
    on = 2.0 * weight * (excess > 0.0)
    return g0 + pull * ax, g1 + pull * ay, h00 + on * ax * ax, h01 + on * ax * ay, h11 + on * ay * ay


def newton_2x2(h00, h01, h11, g0, g1):
    """The Newton step ``-H^{-1} g`` of a symmetric positive definite 2 x 2 ``H``, in closed form
    (one definition for both paths: the same bits, unlike a LAPACK solve): elimination on
    ``h00`` (the Schur complement ``h11 - h01^2 / h00``), backward stable for a positive
    definite ``H`` without pivoting. (The determinant formula is not: with the relax weight
    1e6 its cancellation left gradients 1e-5 from zero.)"""
    ratio = h01 / h00
    d1 = (ratio * g0 - g1) / (h11 - ratio * h01)
    return -(g0 + h01 * d1) / h00, d1
