"""The numpy back end: the reference execution of every formula, on whole arrays, no compiled code.

Each method vectorizes over robots and envs and calls the formulas of :mod:`cbf_marl._formulas`
and :mod:`cbf_marl.schemes` on arrays; the exact QP's loop structure (Seidel's incremental
projection, the least-violation dual LP) lives here, robot-parallel. :mod:`cbf_marl.cbf` and
:mod:`cbf_marl.qp` build on the array helpers below (``norm``, ``relative_states``, ...).
"""

from __future__ import annotations

import itertools
from functools import cache

import numpy as np

from cbf_marl._formulas import (
    ARMIJO,
    COINCIDENT,
    ENUMERATE_MAX_ROWS,
    LEAST_GENERATION_ROUNDS,
    LEAST_GENERATION_SLACK,
    LEAST_START_ROWS,
    LEAST_WORKING_MAX_ROWS,
    PARALLEL,
    RELAX_HALVINGS,
    RELAX_ITERATIONS,
    circle_frame,
    clip_to_interval,
    distance,
    double_integrator,
    foot,
    frame,
    held_lower_bound,
    held_monotone_minimum,
    held_offset,
    held_segment_minimum,
    held_squared_minimum,
    line_cut,
    newton_2x2,
    obstacle_row,
    opposite_support,
    pair_condition,
    quadratic_min,
    relax_excess,
    relax_penalty,
    relax_row,
    relax_start,
    round_off,
    segment_frame,
    triple_support,
    unit,
    violation,
)
from cbf_marl.backends.base import Advanced, WarmStart
from cbf_marl.params import CBFParams
from cbf_marl.schemes import Scheme

CHUNK = 4096
"""Robots per chunk in the O(M^2) and O(M^3) stages, bounding memory."""


# ----------------------------------------------------------------------------- arrays of pairs


def norm(vectors: np.ndarray) -> np.ndarray:
    """``(...)`` the length of every 2-vector of ``vectors (..., 2)``: :func:`_formulas.distance`
    on the last axis."""
    return distance(vectors[..., 0], vectors[..., 1])


def relative_states(positions: np.ndarray, velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs' relative positions and velocities.

    Args:
        positions: ``(..., N, 2)`` positions, m.
        velocities: ``(..., N, 2)`` velocities, m/s.

    Returns:
        ``p_rel, v_rel``, each ``(..., N, N, 2)`` with ``p_rel[..., i, j] = p_j - p_i``.
    """
    p_rel = positions[..., None, :, :] - positions[..., :, None, :]
    v_rel = velocities[..., None, :, :] - velocities[..., :, None, :]
    return p_rel, v_rel


def pairwise_distance(positions: np.ndarray) -> np.ndarray:
    """``(..., N, N)`` distances between the robots of ``positions (..., N, 2)``, ``+inf`` on the diagonal."""
    dist = norm(positions[..., None, :, :] - positions[..., :, None, :])
    n_agents = positions.shape[-2]
    dist[..., np.arange(n_agents), np.arange(n_agents)] = np.inf
    return dist


def scheme_rows(
    p_rel: np.ndarray, v_rel: np.ndarray, v_self: np.ndarray, mask: np.ndarray, scheme: Scheme, params: CBFParams
) -> tuple[np.ndarray, np.ndarray]:
    """``(a (..., N, M, 2), b (..., N, M))`` of ``scheme`` from relative states ``(..., N, M, 2)``
    with no coincident pair where ``mask``; ``b`` zero where masked (see :func:`cbf_marl.cbf.rows`)."""
    t_c, t_gain, sampled, gamma, r_s, mass = params.terms()
    px, py = np.where(mask, p_rel[..., 0], 0.0), np.where(mask, p_rel[..., 1], 0.0)
    d = np.where(mask, norm(p_rel), 1.0)
    nx, ny = unit(px, py, d)
    vx, vy = np.where(mask, v_rel[..., 0], 0.0), np.where(mask, v_rel[..., 1], 0.0)
    d, nx, ny, bend = frame(px, py, vx, vy, d, nx, ny, t_c, sampled)
    vix, viy = v_self[..., :, None, 0], v_self[..., :, None, 1]
    b = scheme.rhs(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s)
    scale = 2.0 * t_gain / mass
    return scale * np.stack([nx, ny], axis=-1), np.where(mask, b, 0.0)


def centralized_condition(
    positions: np.ndarray, velocities: np.ndarray, inputs: np.ndarray, params: CBFParams
) -> np.ndarray:
    """Left side of the centralized pair condition (10) with the applied inputs of both robots
    (the sampled-data (10-D) when ``params.dt`` is set).

    ``Lf_h + Lg_h . (u_j - u_i) + gamma h``; negative means the pair's safety condition is
    broken. Arguments are ``(..., N, 2)``; returns ``(..., N, N)``, symmetric, with ``+inf`` on
    the diagonal (and for coincident robots, where (10) is undefined, ``-inf``).
    """
    p_rel, v_rel = relative_states(positions, velocities)
    u_rel = inputs[..., None, :, :] - inputs[..., :, None, :]
    n_agents = positions.shape[-2]
    eye = np.eye(n_agents, dtype=bool)
    d = norm(p_rel)
    coincident = (d < COINCIDENT) & ~eye
    undefined = eye | coincident
    d = np.where(undefined, 1.0, d)
    px, py = np.where(undefined, 1.0, p_rel[..., 0]), np.where(undefined, 0.0, p_rel[..., 1])
    nx, ny = unit(px, py, d)
    vx, vy = v_rel[..., 0], v_rel[..., 1]
    t_c, t_gain, sampled, gamma, r_s, mass = params.terms()
    d, nx, ny, bend = frame(px, py, vx, vy, d, nx, ny, t_c, sampled)
    value = pair_condition(d, nx, ny, vx, vy, u_rel[..., 0], u_rel[..., 1], bend, t_c, t_gain, gamma, r_s, mass)
    value = np.where(coincident, -np.inf, value)
    return np.where(eye, np.inf, value)


def nearest_held(
    positions: np.ndarray, velocities: np.ndarray, inputs: np.ndarray, new_positions: np.ndarray, mass: float, dt: float
) -> np.ndarray:
    """``(B, N)`` each robot's closest approach over a held step (see
    :meth:`~cbf_marl.backends.base.Backend.nearest_held`): the distances at the step's end, then
    for the pairs whose :func:`held_lower_bound` says they may come closer than either robot's
    nearest at the end, the nearer end where :func:`held_monotone_minimum` settles it, else
    :func:`held_squared_minimum`."""
    end = pairwise_distance(new_positions)
    nearest_end = end.min(axis=-1)
    p_rel, v_rel = relative_states(positions, velocities)
    q_rel = new_positions[..., None, :, :] - new_positions[..., :, None, :]
    a_rel = (inputs[..., None, :, :] - inputs[..., :, None, :]) / mass
    bound = held_lower_bound(
        p_rel[..., 0], p_rel[..., 1], q_rel[..., 0], q_rel[..., 1], a_rel[..., 0], a_rel[..., 1], dt
    )  # fmt: skip
    known = np.maximum(nearest_end[..., :, None], nearest_end[..., None, :])
    closer = (bound < known) & np.isfinite(end)
    if closer.any():
        p, v, a = p_rel[closer], v_rel[closer], a_rel[closer]
        held, settled = held_monotone_minimum(p[:, 0], p[:, 1], v[:, 0], v[:, 1], a[:, 0], a[:, 1], dt)
        if not settled.all():
            p, v, a = p[~settled], v[~settled], a[~settled]
            held[~settled] = held_squared_minimum(p[:, 0], p[:, 1], v[:, 0], v[:, 1], a[:, 0], a[:, 1], dt)
        end[closer] = np.minimum(end[closer], np.sqrt(held))
    return end.min(axis=-1)


# ----------------------------------------------------------------------------- the exact QP, robot-parallel


def row_violation(u: np.ndarray, a_hat: np.ndarray, b_hat: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``(R, M)`` scaled violation ``a . u - b`` of each row at ``u (R, 2)``, -inf where masked."""
    excess = violation(a_hat[..., 0], a_hat[..., 1], b_hat, u[:, None, 0], u[:, None, 1])
    return np.where(mask, excess, -np.inf)


def _line_interval(foot, tangent, a_hat, b_hat, mask, slack):
    """Interval ``[t_lo, t_hi]`` of ``foot + t tangent`` that rows ``a_hat . u <= b_hat`` leave.

    ``foot, tangent``: ``(R, K, 2)`` lines; rows ``(R, L, ...)``. Returns ``t_lo, t_hi, ok``
    with ``ok`` False where the interval is empty (a parallel row cuts the whole line off, or
    the bounds cross by more than ``slack``).
    """
    alpha, beta = line_cut(  # (R, K, L): row l on line k
        a_hat[:, None, :, 0], a_hat[:, None, :, 1], b_hat[:, None, :],
        foot[..., 0, None], foot[..., 1, None], tangent[..., 0, None], tangent[..., 1, None],
    )  # fmt: skip
    rows_l = mask[:, None, :]
    parallel = np.abs(alpha) <= PARALLEL
    ratio = np.divide(beta, alpha, out=np.zeros_like(beta), where=~parallel)
    t_hi = np.where(rows_l & (alpha > PARALLEL), ratio, np.inf).min(axis=-1, initial=np.inf)
    t_lo = np.where(rows_l & (alpha < -PARALLEL), ratio, -np.inf).max(axis=-1, initial=-np.inf)
    blocked = (rows_l & parallel & (beta < -slack[:, None, None])).any(axis=-1)
    return t_lo, t_hi, ~blocked & (t_lo <= t_hi + slack[:, None])


def round_off_slack(u0, b_hat, mask):
    """``(R,)`` the exact geometry's absolute slack of each robot (:func:`~cbf_marl._formulas.round_off`)."""
    return round_off(u0[:, 0], u0[:, 1], np.where(mask, np.abs(b_hat), 0.0).max(axis=-1, initial=0.0))


def _foot(a_hat, b_hat, u0):
    """Feet ``(..., 2)`` of ``u0 (R, 2)`` on the lines of rows ``(R, ..., 2)`` and their tangents."""
    shape = (u0.shape[0],) + (1,) * (b_hat.ndim - 1)
    fx, fy = foot(a_hat[..., 0], a_hat[..., 1], b_hat, u0[:, 0].reshape(shape), u0[:, 1].reshape(shape))
    return np.stack([fx, fy], axis=-1), np.stack([-a_hat[..., 1], a_hat[..., 0]], axis=-1)


def project_enumerate(u0, a_hat, b_hat, mask):
    """Reference exact projection of ``u0 (R, 2)`` onto each polygon ``{a_hat . u <= b_hat}``.

    For every row that ``u0`` violates, project ``u0`` onto its line and clip to the interval
    all rows leave there; the nearest such point is the projection (O(M^2) per robot).
    Returns ``(u (R, 2), found (R,))``; ``found`` is False where the polygon is empty.
    """
    slack = round_off_slack(u0, b_hat, mask)
    lines = row_violation(u0, a_hat, b_hat, mask) > 0  # only violated rows' lines can hold the solution
    feet, tangent = _foot(a_hat, b_hat, u0)  # (R, K, 2) projection onto line k
    t_lo, t_hi, ok = _line_interval(feet, tangent, a_hat, b_hat, mask, slack)
    ok &= lines
    t = np.where(ok, clip_to_interval(t_lo, t_hi), 0.0)
    candidate = feet + t[..., None] * tangent
    step = candidate - u0[:, None]
    dist = np.where(ok, np.einsum("rkj,rkj->rk", step, step), np.inf)
    best = np.argmin(dist, axis=-1)
    u = np.take_along_axis(candidate, best[:, None, None], axis=1)[:, 0]
    return u, np.isfinite(dist.min(axis=-1))


def project_incremental(u0, a_hat, b_hat, mask):
    """Exact projection as :func:`project_enumerate`, usually in a few O(M) passes per robot.

    Seidel's incremental method with a greedy order: keep the projection ``u`` of ``u0`` onto
    the polygon of the rows taken so far; while some row is violated at ``u``, take the most
    violated one. The new projection lies on that row's line (``u`` was optimal for the rows
    taken, and violates the new one), so it is ``u0`` projected onto the line and clipped to
    the interval the rows taken leave there; an empty interval means an empty polygon. When
    no row is violated, ``u`` is feasible and optimal for a superset of the polygon, hence
    optimal. Each pass takes a new row, so at most M passes; robots that are done drop out.
    """
    slack = round_off_slack(u0, b_hat, mask)
    u = u0.copy()
    alive = np.ones(u0.shape[0], dtype=bool)
    taken = np.zeros(mask.shape, dtype=bool)
    todo = np.arange(u0.shape[0])
    for _ in range(mask.shape[1]):
        if todo.size == u0.shape[0]:  # first pass: no gathering
            viol = row_violation(u, a_hat, b_hat, mask)
        else:
            viol = row_violation(u[todo], a_hat[todo], b_hat[todo], mask[todo])
        k = np.argmax(viol, axis=-1)
        going = viol[np.arange(todo.size), k] > slack[todo]
        todo, k = todo[going], k[going]
        if todo.size == 0:
            break
        feet, tangent = _foot(a_hat[todo, k], b_hat[todo, k], u0[todo])
        t_lo, t_hi, ok = _line_interval(
            feet[:, None], tangent[:, None], a_hat[todo], b_hat[todo], taken[todo], slack[todo]
        )
        t = clip_to_interval(t_lo[:, 0], t_hi[:, 0])
        u[todo] = feet + t[:, None] * tangent
        taken[todo, k] = True
        dead = ~ok[:, 0]
        alive[todo[dead]] = False
        todo = todo[~dead]
    return u, alive


@cache
def _supports(n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    pairs = np.array(list(itertools.combinations(range(n_rows), 2)), dtype=np.intp).reshape(-1, 2)
    triples = np.array(list(itertools.combinations(range(n_rows), 3)), dtype=np.intp).reshape(-1, 3)
    return pairs, triples


def _least_violation_chunk(a_hat, b_hat, mask):
    """Exact ``min_u max_k (a_hat_k . u - b_hat_k)`` for each robot, via the dual LP.

    ``max -lambda . b  s.t.  sum lambda a = 0, sum lambda = 1, lambda >= 0``: its vertices
    are two antiparallel rows (lambda = 1/2, 1/2) or three rows whose normals surround the
    origin (barycentric lambda). Returns ``(R,)``; ``-inf`` where the polygon is unbounded.
    """
    n_rows = a_hat.shape[1]
    best = np.full(a_hat.shape[0], -np.inf)
    pairs, triples = _supports(n_rows)
    if len(pairs):
        ak, al = a_hat[:, pairs[:, 0]], a_hat[:, pairs[:, 1]]
        opposite, value = opposite_support(
            ak[..., 0], ak[..., 1], al[..., 0], al[..., 1], b_hat[:, pairs[:, 0]], b_hat[:, pairs[:, 1]]
        )
        opposite &= mask[:, pairs[:, 0]] & mask[:, pairs[:, 1]]
        best = np.maximum(best, np.where(opposite, value, -np.inf).max(axis=-1))
    if len(triples):
        a0, a1, a2 = (a_hat[:, triples[:, c]] for c in range(3))
        b0, b1, b2 = (b_hat[:, triples[:, c]] for c in range(3))
        valid, value = triple_support(
            a0[..., 0], a0[..., 1], a1[..., 0], a1[..., 1], a2[..., 0], a2[..., 1], b0, b1, b2
        )
        valid &= mask[:, triples].all(axis=-1)
        best = np.maximum(best, np.where(valid, value, -np.inf).max(axis=-1))
    return best


_TRIPLE_BUDGET = 1_000_000  # (robot, triple) pairs per chunk of the dual enumeration


_LP_FLOOR = -1e12  # t >= this in the block LP, so a robot whose worst violation is unbounded below cannot
# make the whole LP unbounded; such a robot's value is -inf


def _rank_by_bound(b_hat, mask):
    """``(R, M)`` each applying row's rank among its robot's rows by ``b`` (smallest first: the
    rows that can bind); the constraint generations start from the lowest ranks."""
    keyed = np.where(mask, b_hat, np.inf)
    return np.argsort(np.argsort(keyed, axis=-1, kind="stable"), axis=-1, kind="stable")


def _block_lp(a_hat, b_hat, mask):
    """One HiGHS LP for every robot: ``(t (R,), u (R, 2))`` or None if HiGHS fails."""
    import scipy.sparse as sp
    from scipy.optimize import linprog

    n_robots = a_hat.shape[0]
    robot, row = np.nonzero(mask)
    index = np.arange(robot.size)
    a_ub = sp.csr_matrix(
        (np.stack([a_hat[robot, row, 0], a_hat[robot, row, 1], -np.ones(robot.size)], axis=-1).ravel(),
         (np.repeat(index, 3), (3 * robot[:, None] + np.arange(3)).ravel())),
        shape=(robot.size, 3 * n_robots),
    )  # fmt: skip
    cost = np.tile([0.0, 0.0, 1.0], n_robots)
    bounds = np.tile([[-np.inf, np.inf], [-np.inf, np.inf], [_LP_FLOOR, np.inf]], (n_robots, 1))
    lp = linprog(cost, A_ub=a_ub, b_ub=b_hat[robot, row], bounds=bounds, method="highs")
    if lp.status != 0:
        return None
    x = lp.x.reshape(n_robots, 3)
    return x[:, 2], x[:, :2]


def least_violation_lp(a_hat, b_hat, mask):
    """``min_u max_k (a_k . u - b_k)`` by LP (scipy's HiGHS) for all robots at once: for robots
    with more rows than the O(M^3) enumeration should take. Exact to HiGHS's 1e-9 tolerances.

    One block-diagonal LP (variables ``(u_x, u_y, t)`` per robot, objective ``sum t``: its optimum
    is every robot's own), one call instead of one per robot (HiGHS's set-up is about 1 ms a
    call), by constraint generation: each robot starts from its rows of smallest ``b`` (the ones
    that can bind), and rows that the solution violates by more than 1e-12 join until none
    does. The value on a subset of rows never exceeds the full one, and a ``u`` that keeps every
    row within it attains it, so the result is the full LP's.
    """
    n_robots = a_hat.shape[0]
    out = np.full(n_robots, -np.inf)
    if not mask.any():
        return out
    rank = _rank_by_bound(b_hat, mask)
    working = mask & (rank < LEAST_START_ROWS)
    for _ in range(mask.shape[1]):
        solved = _block_lp(a_hat, b_hat, working)
        if solved is None:  # not expected: the LP is bounded and feasible
            break
        t, u = solved
        excess = a_hat[..., 0] * u[:, None, 0] + a_hat[..., 1] * u[:, None, 1] - b_hat - t[:, None]
        violated = mask & ~working & (excess > 1e-12 * (1.0 + np.abs(t[:, None])))
        if not violated.any():
            return np.where(mask.any(axis=-1) & (t > 0.5 * _LP_FLOOR), t, -np.inf)
        working |= violated
    from scipy.optimize import linprog

    for r in range(n_robots):  # the fallback: robot by robot on every row
        rows = mask[r]
        single = np.concatenate([a_hat[r][rows], -np.ones((int(rows.sum()), 1))], axis=1)
        one = linprog([0.0, 0.0, 1.0], A_ub=single, b_ub=b_hat[r][rows], bounds=[(None, None)] * 3, method="highs")
        if one.status == 0:
            out[r] = one.fun
    return out


def least_violation_generated(a_hat, b_hat, mask, few, project):
    """``min_u max_k (a_k . u - b_k)`` for robots with more rows than the enumeration takes, by
    constraint generation on it: each robot starts from its :data:`LEAST_START_ROWS` rows of
    smallest ``b`` (the ones that can bind); ``few(a, b, mask)`` (the back end's enumeration,
    exact) gives the value ``t`` on those rows, ``project`` a point ``u`` of the polygon
    ``a . u <= b + t (1 + 1e-9)`` of them; if ``u`` keeps every other row within that too, ``t``
    is the full value (a subset's value never exceeds it, and ``u`` attains ``t`` on all rows, to
    the 1e-9 relative slack, as HiGHS's tolerances); else the rows ``u`` violates join (and where
    the subset's value is unbounded, twice as many rows by ``b``). Robots whose working rows
    exceed :data:`LEAST_WORKING_MAX_ROWS` or not done in :data:`LEAST_GENERATION_ROUNDS` rounds go
    to :func:`least_violation_lp` (HiGHS)."""
    n_robots = a_hat.shape[0]
    out = np.full(n_robots, -np.inf)
    rank = _rank_by_bound(b_hat, mask)
    working = mask & (rank < LEAST_START_ROWS)
    todo = np.flatnonzero(mask.any(axis=-1))
    to_lp: list[np.ndarray] = []
    for _ in range(LEAST_GENERATION_ROUNDS):
        if todo.size == 0:
            break
        counts = working[todo].sum(axis=-1)
        over = counts > LEAST_WORKING_MAX_ROWS
        to_lp.append(todo[over])
        todo = todo[~over]
        if todo.size == 0:
            break
        width = int(working[todo].sum(axis=-1).max())
        pick = np.argsort(~working[todo], axis=-1, kind="stable")[:, :width]  # each robot's working rows first
        a_w = np.take_along_axis(a_hat[todo], pick[..., None], axis=1)
        b_w = np.take_along_axis(b_hat[todo], pick, axis=1)
        m_w = np.take_along_axis(working[todo], pick, axis=1)
        t = few(a_w, b_w, m_w)
        bounded = np.isfinite(t)
        slack = LEAST_GENERATION_SLACK * (1.0 + np.abs(np.where(bounded, t, 0.0)))
        t_safe = np.where(bounded, t, 0.0)
        u, found, _ = project(np.zeros((todo.size, 2)), a_w, b_w + (t_safe + slack)[:, None], m_w, 1.0)
        usable = bounded & found
        # an unbounded subset (its normals in one half-plane): the next rows by b join, twice as many
        grow = ~bounded
        working[todo[grow]] |= mask[todo[grow]] & (rank[todo[grow]] < 2 * counts[~over][grow, None])
        to_lp.append(todo[~usable & ~grow])
        excess = row_violation(u, a_hat[todo], b_hat[todo] + t_safe[:, None], mask[todo])  # -inf where masked
        violated = ~working[todo] & (excess > 2.0 * slack[:, None]) & usable[:, None]
        done = usable & ~violated.any(axis=-1)
        out[todo[done]] = t[done]
        working[todo] |= violated
        todo = todo[(usable & ~done) | grow]
    to_lp.append(todo)
    rest = np.concatenate(to_lp) if to_lp else np.zeros(0, dtype=np.intp)
    if rest.size:
        out[rest] = least_violation_lp(a_hat[rest], b_hat[rest], mask[rest])
    return out


def _enumerate_working(a_hat, b_hat, mask):
    """:func:`least_violation_enumerate` of a generation's working rows (at most
    :data:`LEAST_WORKING_MAX_ROWS`: enumerated, never generated again)."""
    return least_violation_enumerate(a_hat, b_hat, mask, limit=LEAST_WORKING_MAX_ROWS)


def _project_rows(u0, a_hat, b_hat, mask, scale):
    """:meth:`NumpyBackend.project` as a function (for :func:`least_violation_generated`)."""
    return NumpyBackend().project(u0, a_hat, b_hat, mask, scale)


def least_violation_enumerate(a_hat, b_hat, mask, limit=ENUMERATE_MAX_ROWS):
    """:func:`_least_violation_chunk` for ``(R, M)`` rows, in chunks of robots with similar row
    counts, each trimmed to its own rows, so memory stays bounded for up to hundreds of rows;
    robots with more than ``limit`` rows by :func:`least_violation_generated`, whose working
    sets it enumerates up to :data:`LEAST_WORKING_MAX_ROWS` rows (as the kernel does)."""
    n_robots = a_hat.shape[0]
    out = np.full(n_robots, -np.inf)
    if n_robots == 0:
        return out
    order = np.argsort(~mask, axis=-1, kind="stable")  # each robot's applying rows first
    a_hat = np.take_along_axis(a_hat, order[..., None], axis=1)
    b_hat = np.take_along_axis(b_hat, order, axis=1)
    mask = np.take_along_axis(mask, order, axis=1)
    counts = mask.sum(axis=-1)
    many = np.flatnonzero(counts > limit)
    if many.size:
        out[many] = least_violation_generated(a_hat[many], b_hat[many], mask[many], _enumerate_working, _project_rows)
    by_count = np.argsort(-counts, kind="stable")  # most rows first: a chunk's first is its largest
    by_count = by_count[counts[by_count] <= limit]
    start = 0
    while start < by_count.size:
        m = int(counts[by_count[start]])
        per_robot = max(1, m * (m - 1) * (m - 2) // 6 + m * (m - 1) // 2)
        stop = start + max(1, _TRIPLE_BUDGET // per_robot)
        idx = by_count[start:stop]
        out[idx] = _least_violation_chunk(a_hat[idx, :m], b_hat[idx, :m], mask[idx, :m])
        start = stop
    return out


# ----------------------------------------------------------------------------- the back end


_STEP_SIZES = 0.5 ** np.arange(RELAX_HALVINGS)


def _relax_objective(u, u0, a_hat, b_hat, mask, weight):
    """The relax objective ``F`` at ``u (R, ..., 2)`` (candidates per robot), rows in order."""
    extra = (slice(None),) + (None,) * (u.ndim - 2)
    f = relax_start(u[..., 0], u[..., 1], u0[extra + (0,)], u0[extra + (1,)])[0]
    for k in range(b_hat.shape[1]):
        excess = relax_excess(
            a_hat[extra + (k, 0)], a_hat[extra + (k, 1)], b_hat[extra + (k,)], u[..., 0], u[..., 1], mask[extra + (k,)]
        )
        f = relax_penalty(f, excess, weight)
    return f


def relax_damped_newton(u0, a_hat, b_hat, mask, weight: float):
    """Each robot's minimiser of ``F(u) = |u - u0|^2 + weight sum_k max(0, a_k . u - b_k)^2``
    (unit rows ``(R, M, ...)``): the relax fallback.

    ``F`` is strictly convex and piecewise quadratic. Damped Newton: the Newton step of the
    currently violated rows (:func:`cbf_marl._formulas.newton_2x2`), halved until ``F``
    decreases by :data:`~cbf_marl._formulas.ARMIJO` of the slope; a robot is done when a full
    step keeps its set of violated rows, which makes the step exact. Deterministic, and
    vectorized over robots with the rows added one at a time in order, so the compiled kernel
    (``_kernel_source.relax``, robot by robot over the same formulas) gives the same bits.
    """
    u = u0.copy()
    todo = np.arange(u0.shape[0])
    for _ in range(RELAX_ITERATIONS):
        a_t, b_t, m_t, u0_t, u_t = a_hat[todo], b_hat[todo], mask[todo], u0[todo], u[todo]
        f_now, g0, g1, h00, h01, h11 = relax_start(u_t[:, 0], u_t[:, 1], u0_t[:, 0], u0_t[:, 1])
        violated = np.empty(b_t.shape, dtype=bool)
        for k in range(b_t.shape[1]):
            excess = relax_excess(a_t[:, k, 0], a_t[:, k, 1], b_t[:, k], u_t[:, 0], u_t[:, 1], m_t[:, k])
            f_now = relax_penalty(f_now, excess, weight)
            g0, g1, h00, h01, h11 = relax_row(a_t[:, k, 0], a_t[:, k, 1], excess, weight, g0, g1, h00, h01, h11)
            violated[:, k] = excess > 0.0
        d0, d1 = newton_2x2(h00, h01, h11, g0, g1)
        direction = np.stack([d0, d1], axis=-1)
        slope = g0 * d0 + g1 * d1
        # the full step first (almost always taken); the shorter ones only where it is not
        first = np.zeros(todo.size, dtype=np.intp)
        full = u_t + _STEP_SIZES[0] * direction
        short = np.flatnonzero(_relax_objective(full, u0_t, a_t, b_t, m_t, weight) > f_now + ARMIJO * 1.0 * slope)
        if short.size:
            trial = u_t[short, None, :] + _STEP_SIZES[None, :, None] * direction[short, None, :]
            f_trial = _relax_objective(trial, u0_t[short], a_t[short], b_t[short], m_t[short], weight)
            accept = f_trial <= f_now[short, None] + ARMIJO * _STEP_SIZES[None, :] * slope[short, None]
            first[short] = np.where(accept.any(axis=-1), accept.argmax(axis=-1), RELAX_HALVINGS - 1)
        new = u_t + _STEP_SIZES[first][:, None] * direction
        u[todo] = new
        after = relax_excess(a_t[..., 0], a_t[..., 1], b_t, new[:, None, 0], new[:, None, 1], m_t) > 0.0
        same = (after == violated).all(axis=-1) & (first == 0)
        tiny = np.maximum(np.abs(d0), np.abs(d1)) <= 1e-15 * (1.0 + np.maximum(np.abs(u_t[:, 0]), np.abs(u_t[:, 1])))
        todo = todo[~(same | tiny)]
        if todo.size == 0:
            break
    return u


def obstacle_rows(positions, velocities, circles, segments, box, params, r_o):
    """Every robot's unit row ``(a (B, N, K, 2), b (B, N, K))`` for every static obstacle: discs
    (:func:`~cbf_marl._formulas.circle_frame`, the clearance plus the radius), segments
    (:func:`~cbf_marl._formulas.segment_frame`), then the four walls of ``box`` (length 4, or 0),
    each :func:`~cbf_marl._formulas.obstacle_row` over its gain ``t_gain / m``."""
    t_c, t_gain, sampled, gamma, r_s, mass = params.terms()
    gain = t_gain / mass
    px, py = positions[..., 0, None], positions[..., 1, None]
    vix, viy = velocities[..., 0, None], velocities[..., 1, None]
    parts = []
    if len(circles):
        ex, ey, d, bend = circle_frame(circles[:, 0] - px, circles[:, 1] - py, vix, viy, t_c, sampled)
        parts.append(
            (ex, ey, obstacle_row(ex, ey, d, vix, viy, bend, t_c, t_gain, gamma, r_o + circles[:, 2], mass)[2])
        )
    if len(segments):
        ax, ay, bx, by = segments[:, 0] - px, segments[:, 1] - py, segments[:, 2] - px, segments[:, 3] - py
        ex, ey, d, bend = segment_frame(ax, ay, bx, by, vix, viy, t_c, sampled)
        parts.append((ex, ey, obstacle_row(ex, ey, d, vix, viy, bend, t_c, t_gain, gamma, r_o, mass)[2]))
    if len(box):  # left, bottom, right, top: the outward normal and the distance to each wall
        ex = np.broadcast_to(np.array([-1.0, 0.0, 1.0, 0.0]), (*positions.shape[:-1], 4))
        ey = np.broadcast_to(np.array([0.0, -1.0, 0.0, 1.0]), (*positions.shape[:-1], 4))
        d = np.concatenate([px - box[0], py - box[1], box[2] - px, box[3] - py], axis=-1)
        parts.append((ex, ey, obstacle_row(ex, ey, d, vix, viy, 0.0, t_c, t_gain, gamma, r_o, mass)[2]))
    a = np.stack([np.concatenate([part[k] for part in parts], axis=-1) for k in (0, 1)], axis=-1)
    return a, np.concatenate([part[2] for part in parts], axis=-1) / gain


def obstacle_held(positions, velocities, inputs, mass, dt, circles, segments, box):
    """``(B, N, K)`` each robot's exact closest approach to each obstacle over a held step (discs:
    :func:`~cbf_marl._formulas.held_squared_minimum` to the centre, minus the radius; segments:
    :func:`~cbf_marl._formulas.held_segment_minimum`; walls: :func:`~cbf_marl._formulas.quadratic_min`)."""
    px, py = positions[..., 0, None], positions[..., 1, None]
    vx, vy = velocities[..., 0, None], velocities[..., 1, None]
    ux, uy = inputs[..., 0, None] / mass, inputs[..., 1, None] / mass
    parts = []
    if len(circles):
        squared = held_squared_minimum(circles[:, 0] - px, circles[:, 1] - py, -vx, -vy, -ux, -uy, dt)
        parts.append(np.sqrt(squared) - circles[:, 2])
    if len(segments):
        ax, ay, bx, by = segments[:, 0] - px, segments[:, 1] - py, segments[:, 2] - px, segments[:, 3] - py
        parts.append(held_segment_minimum(ax, ay, bx, by, vx, vy, ux, uy, dt))
    if len(box):
        parts += [quadratic_min(px - box[0], vx, ux, dt), quadratic_min(py - box[1], vy, uy, dt),
                  quadratic_min(box[2] - px, -vx, -ux, dt), quadratic_min(box[3] - py, -vy, -uy, dt)]  # fmt: skip
    return np.concatenate([np.broadcast_to(part, (*positions.shape[:-1], part.shape[-1])) for part in parts], axis=-1)


class NumpyBackend:
    """The reference back end: numpy on whole arrays (see :class:`~cbf_marl.backends.base.Backend`).

    Args:
        projection: the exact projection for :meth:`project` (default :func:`project_incremental`;
            tests pass :func:`project_enumerate`, the brute-force reference).
    """

    name = "numpy"

    def __init__(self, projection=None):
        self.projection = projection or project_incremental

    def __reduce__(self):
        return (NumpyBackend, (None if self.projection is project_incremental else self.projection,))

    def dense_rows(self, positions, velocities, mask, scheme, params):
        p_rel, v_rel = relative_states(positions, velocities)
        coincident = mask & (norm(p_rel) < COINCIDENT)
        a, b = scheme_rows(p_rel, v_rel, velocities, mask & ~coincident, scheme, params)
        return a, b, coincident

    def sensed_rows(self, p_rel, v_rel, v_self, mask, scheme, params):
        return scheme_rows(p_rel, v_rel, v_self, mask, scheme, params)

    def project(self, u0, a, b, mask, scale):
        a_hat, b_hat = (a, b) if scale == 1.0 else (a / scale, b / scale)
        u = u0.copy()
        found = np.ones(u0.shape[0], dtype=bool)
        outside = np.flatnonzero((row_violation(u0, a_hat, b_hat, mask) > 0).any(axis=-1))
        for start in range(0, outside.size, CHUNK):
            idx = outside[start : start + CHUNK]
            u[idx], found[idx] = self.projection(u0[idx], a_hat[idx], b_hat[idx], mask[idx])
        return u, found, None

    def least_violation(self, a_hat, b_hat, mask):
        return least_violation_enumerate(a_hat, b_hat, mask)

    def relax(self, u0, a_hat, b_hat, mask, weight):
        out = np.empty_like(u0)
        for start in range(0, u0.shape[0], CHUNK):
            part = slice(start, min(u0.shape[0], start + CHUNK))
            out[part] = relax_damped_newton(u0[part], a_hat[part], b_hat[part], mask[part], weight)
        return out

    def shield_step(self, positions, velocities, p_noise, v_noise, u_nominal, **options):
        return None  # rows, then project: the shield composes them

    def nearest_distance(self, positions):
        return pairwise_distance(positions).min(axis=-1)

    def nearest_held(self, positions, velocities, inputs, new_positions, *, mass, dt):
        return nearest_held(positions, velocities, inputs, new_positions, mass, dt)

    def held_closest(self, positions, velocities, inputs, env_idx, robot_idx, *, limit, mass, dt):
        rows = np.arange(env_idx.size)
        p = positions[env_idx] - positions[env_idx, robot_idx][:, None, :]
        v = velocities[env_idx] - velocities[env_idx, robot_idx][:, None, :]
        a = (inputs[env_idx] - inputs[env_idx, robot_idx][:, None, :]) / mass
        qx, qy = held_offset(p[..., 0], p[..., 1], v[..., 0], v[..., 1], a[..., 0], a[..., 1], dt)  # the step's end
        near = held_lower_bound(p[..., 0], p[..., 1], qx, qy, a[..., 0], a[..., 1], dt) < limit
        near[rows, robot_idx] = False
        closest = np.full(near.shape, np.inf)  # the exact minimum only where the chord bound allows a hit
        pn, vn, an = p[near], v[near], a[near]
        closest[near] = np.sqrt(held_squared_minimum(pn[:, 0], pn[:, 1], vn[:, 0], vn[:, 1], an[:, 0], an[:, 1], dt))
        return closest

    def centralized_margin(self, positions, velocities, inputs, params, radius):
        condition = centralized_condition(positions, velocities, inputs, params)
        if radius is not None:
            condition = np.where(pairwise_distance(positions) <= radius, condition, np.inf)
        return condition.min(axis=(-2, -1))

    def centralized_qp(self, u_nominal, positions, velocities, params, radius, limit_rows, warm, env_margin=False):
        return None  # the reference: the centralized QP through qpsolvers, one env at a time

    def warm_start(self, n_envs, n_agents):
        return WarmStart(n_envs, n_agents)

    def obstacle_rows(self, positions, velocities, circles, segments, box, params, r_o):
        return obstacle_rows(positions, velocities, circles, segments, box, params, r_o)

    def obstacle_held_nearest(self, positions, velocities, inputs, new_positions, mass, dt, circles, segments, box):
        return obstacle_held(positions, velocities, inputs, mass, dt, circles, segments, box).min(axis=-1)

    def obstacle_held(self, positions, velocities, inputs, mass, dt, circles, segments, box):
        return obstacle_held(positions, velocities, inputs, mass, dt, circles, segments, box)

    def k_nearest(self, positions, k):
        return None  # the engine sorts the sensed distances

    def liveness_turn(self, positions, velocities, heading, env, robot, *, cutoff, radius, reach, r_s, move_speed):
        return None  # the rule's own numpy over the grid's candidate lists

    def advance(self, positions, velocities, inputs, goals, *, mass, dt, goal_radius, success_speed):
        new_p, new_v = double_integrator(positions, velocities, inputs, mass, dt)
        finite = np.isfinite(new_p).all(axis=(1, 2)) & np.isfinite(new_v).all(axis=(1, 2))
        goal_distance = norm(goals - new_p)
        success = np.all((goal_distance <= goal_radius) & (norm(new_v) <= success_speed), axis=-1)
        return Advanced(new_p, new_v, goal_distance, success, finite, None)
