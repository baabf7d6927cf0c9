"""Each robot's CBF quadratic program (5)/(18), solved for every robot of every env at once.

Robot ``i`` solves ``minimize 1/2 |u - u_nom|^2  subject to  a_ik . u <= b_ik`` over its rows
``k``. The default solver ``"exact"`` works on the rows scaled to unit ``|a|`` and is exact:

1. if ``u_nom`` satisfies every row it is the solution;
2. otherwise the solution lies on the line of a violated row: Seidel's incremental method
   takes the most violated row, projects ``u_nom`` onto its line and clips to the interval the
   rows taken so far leave there, until no row is violated (:func:`_project_incremental`);
   the reference :func:`_project_enumerate` tries every violated row's line instead;
3. if no line has a non-empty interval the polygon is empty, and the least achievable worst
   violation ``min_u max_k (a_k . u - b_k)`` is computed exactly from the dual LP, whose
   optimum has a support of two antiparallel rows or three rows that surround the origin
   (for robots with more than 40 rows, by scipy's HiGHS LP instead).

**No-solution** means that least worst violation exceeds ``tol``. Robots whose polygon is empty
but within ``tol`` are feasible and get the projection onto the rows relaxed by ``tol``.

Any solver name that qpsolvers knows solves robot by robot through qpsolvers instead (for
cross-checks, and for users who want a particular back end).
"""

from __future__ import annotations

import enum
import itertools
from dataclasses import dataclass
from functools import cache

import numpy as np

from cbf_marl import _compiled
from cbf_marl._formulas import (
    PARALLEL,
    clip_to_interval,
    foot,
    is_active,
    line_cut,
    opposite_support,
    round_off,
    triple_support,
    violation,
)
from cbf_marl._validation import as_float_array, check_choice
from cbf_marl.cbf import Constraints
from cbf_marl.errors import InfeasibleQPError, InvalidArgumentError, UnknownNameError

FALLBACKS: tuple[str, ...] = ("relax", "brake", "nominal", "raise")
"""What a robot whose QP has no solution gets (``on_infeasible``)."""

RELAX_WEIGHT = 1e6
"""Penalty weight on squared (unit-scaled) row violations of the ``"relax"`` fallback."""

_CHUNK = 4096  # robots per chunk in the O(M^2) and O(M^3) stages, bounding memory


class Status(enum.IntEnum):
    """Per-robot solver status."""

    OPTIMAL = 0  #: the QP had a solution, and ``u`` is it
    INFEASIBLE = 1  #: no solution: ``u`` comes from ``on_infeasible``
    SOLVER_ERROR = 2  #: a qpsolvers back end raised; ``u`` comes from ``on_infeasible``
    NOT_FOUND = 3  #: a qpsolvers back end returned no solution; ``u`` from ``on_infeasible``


@dataclass(frozen=True)
class QPResult:
    """Solutions of every robot's QP.

    Attributes:
        u: ``(..., N, 2)`` the inputs: the QP solution where ``feasible``, else the fallback's.
        feasible: ``(..., N)`` bool, False for no-solution (and for back-end failures).
        max_violation: ``(..., N)`` ``max(0, min_u max_k (a_k . u - b_k) / |a_k|)``, the least
            achievable worst violation of the unit-scaled rows; ``<= tol`` means feasible.
        n_rows: ``(..., N)`` number of rows of each robot.
        n_active: ``(..., N)`` rows active (within 1e-9, scaled) at the returned ``u``.
        status: ``(..., N)`` int8 codes of :class:`Status`.
        fallback: name of the ``on_infeasible`` fallback used, or None if no robot needed it.
        n_fallback: how many robots got the fallback's input.
    """

    u: np.ndarray
    feasible: np.ndarray
    max_violation: np.ndarray
    n_rows: np.ndarray
    n_active: np.ndarray
    status: np.ndarray
    fallback: str | None
    n_fallback: int


# ----------------------------------------------------------------------------- geometry


def _unit_rows(cons: Constraints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows scaled to unit ``|a|``; raises on an applying row with ``a = 0``."""
    if cons.row_norm is not None:  # every applying row has this norm; the others are zero
        return cons.a / cons.row_norm, cons.b / cons.row_norm, cons.mask
    norm = np.linalg.norm(cons.a, axis=-1)
    zero = cons.mask & ~(norm > 0)
    if np.any(zero):
        where = tuple(int(i) for i in np.argwhere(zero)[0])
        raise InvalidArgumentError(f"constraints.a: an applying row has a = 0 (at index {where})")
    safe = np.where(cons.mask, norm, 1.0)
    a_hat = np.where(cons.mask[..., None], cons.a / safe[..., None], 0.0)
    b_hat = np.where(cons.mask, cons.b / safe, 0.0)
    return a_hat, b_hat, cons.mask


class _UnitRows:
    """Flat rows ``(R, M, ...)`` scaled to unit ``|a|`` on demand: ``a / scale``, ``b / scale``.

    With a known common norm (CBF rows) the division waits until a subset of robots needs it
    (the compiled solve divides as it reads); otherwise the rows are normalised at once.
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, mask: np.ndarray, row_norm: float | None):
        self.scale = 1.0
        if row_norm is None:
            a, b, mask = _unit_rows(Constraints(a, b, mask))
        else:
            self.scale = float(row_norm)
        self.a, self.b, self.mask = a, b, mask
        self._full: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def take(self, idx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(a_hat, b_hat, mask)`` of the robots ``idx``."""
        if self.scale == 1.0:
            return self.a[idx], self.b[idx], self.mask[idx]
        return self.a[idx] / self.scale, self.b[idx] / self.scale, self.mask[idx]

    def full(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._full is None:
            self._full = self.take(slice(None))
        return self._full


def _violation(u: np.ndarray, a_hat: np.ndarray, b_hat: np.ndarray, mask: np.ndarray) -> np.ndarray:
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


def _slack(u0, b_hat, mask):
    return round_off(u0[:, 0], u0[:, 1], np.where(mask, np.abs(b_hat), 0.0).max(axis=-1, initial=0.0))


def _foot(a_hat, b_hat, u0):
    """Feet ``(..., 2)`` of ``u0 (R, 2)`` on the lines of rows ``(R, ..., 2)`` and their tangents."""
    shape = (u0.shape[0],) + (1,) * (b_hat.ndim - 1)
    fx, fy = foot(a_hat[..., 0], a_hat[..., 1], b_hat, u0[:, 0].reshape(shape), u0[:, 1].reshape(shape))
    return np.stack([fx, fy], axis=-1), np.stack([-a_hat[..., 1], a_hat[..., 0]], axis=-1)


def _project_enumerate(u0, a_hat, b_hat, mask):
    """Reference exact projection of ``u0 (R, 2)`` onto each polygon ``{a_hat . u <= b_hat}``.

    For every row that ``u0`` violates, project ``u0`` onto its line and clip to the interval
    all rows leave there; the nearest such point is the projection (O(M^2) per robot).
    Returns ``(u (R, 2), found (R,))``; ``found`` is False where the polygon is empty.
    """
    slack = _slack(u0, b_hat, mask)
    lines = _violation(u0, a_hat, b_hat, mask) > 0  # only violated rows' lines can hold the solution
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


def _project_incremental(u0, a_hat, b_hat, mask):
    """Exact projection as :func:`_project_enumerate`, usually in a few O(M) passes per robot.

    Seidel's incremental method with a greedy order: keep the projection ``u`` of ``u0`` onto
    the polygon of the rows taken so far; while some row is violated at ``u``, take the most
    violated one. The new projection lies on that row's line (``u`` was optimal for the rows
    taken, and violates the new one), so it is ``u0`` projected onto the line and clipped to
    the interval the rows taken leave there; an empty interval means an empty polygon. When
    no row is violated, ``u`` is feasible and optimal for a superset of the polygon, hence
    optimal. Each pass takes a new row, so at most M passes; robots that are done drop out.
    """
    slack = _slack(u0, b_hat, mask)
    u = u0.copy()
    alive = np.ones(u0.shape[0], dtype=bool)
    taken = np.zeros(mask.shape, dtype=bool)
    todo = np.arange(u0.shape[0])
    for _ in range(mask.shape[1]):
        if todo.size == u0.shape[0]:  # first pass: no gathering
            viol = _violation(u, a_hat, b_hat, mask)
        else:
            viol = _violation(u[todo], a_hat[todo], b_hat[todo], mask[todo])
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
_ENUMERATE_MAX_ROWS = 40  # above this many rows the least violation comes from HiGHS instead


_LP_FLOOR = -1e12  # t >= this in the block LP, so a robot whose worst violation is unbounded below cannot
# make the whole LP unbounded; such a robot's value is -inf
_LP_START_ROWS = 12  # rows per robot in the first working set of the least-violation LP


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


def _least_violation_lp(a_hat, b_hat, mask):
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
    keyed = np.where(mask, b_hat, np.inf)
    rank = np.argsort(np.argsort(keyed, axis=-1, kind="stable"), axis=-1, kind="stable")
    working = mask & (rank < _LP_START_ROWS)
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


def _least_violation(a_hat, b_hat, mask, compute: str = "numpy"):
    """Exact least worst violation per robot (``compute``: ``"numpy"`` or ``"numba"``)."""
    if compute == "numpy" or a_hat.shape[0] == 0:
        return _least_violation_numpy(a_hat, b_hat, mask)
    out = np.full(a_hat.shape[0], -np.inf)
    many = mask.sum(axis=-1) > _ENUMERATE_MAX_ROWS
    if many.any():
        out[many] = _least_violation_lp(a_hat[many], b_hat[many], mask[many])
    few = ~many
    if few.any():
        result = np.empty(int(few.sum()))
        work = int(few.sum()) * mask.shape[1] ** 3 // 6
        _compiled.pick("least_violation", work)(
            np.ascontiguousarray(a_hat[few]), np.ascontiguousarray(b_hat[few]), np.ascontiguousarray(mask[few]), result
        )
        out[few] = result
    return out


def _solve_compiled(u0, a, b, mask, scale: float = 1.0):
    """:func:`_project_incremental` by the compiled loop (same formulas, robot by robot) on rows
    of norm ``scale``, with the rows active at the result: ``(u, found, n_active)``."""
    u = np.empty_like(u0)
    found = np.empty(u0.shape[0], dtype=bool)
    n_active = np.empty(u0.shape[0], dtype=np.int64)
    _compiled.pick("solve_rows", u0.shape[0] * mask.shape[1])(
        np.ascontiguousarray(a), np.ascontiguousarray(b), np.ascontiguousarray(mask), scale,
        np.ascontiguousarray(u0), u, found, n_active,
    )  # fmt: skip
    return u, found, n_active


def _count_active(u, a_hat, b_hat, mask):
    """``(R,)`` rows active at ``u (R, 2)``."""
    active = is_active(a_hat[..., 0], a_hat[..., 1], b_hat, u[:, None, 0], u[:, None, 1])
    return (mask & active).sum(axis=-1)


def _least_violation_numpy(a_hat, b_hat, mask):
    """:func:`_least_violation_chunk` for ``(R, M)`` rows, in chunks of robots with similar row
    counts, each trimmed to its own rows, so memory stays bounded for up to hundreds of rows."""
    n_robots = a_hat.shape[0]
    out = np.full(n_robots, -np.inf)
    if n_robots == 0:
        return out
    order = np.argsort(~mask, axis=-1, kind="stable")  # each robot's applying rows first
    a_hat = np.take_along_axis(a_hat, order[..., None], axis=1)
    b_hat = np.take_along_axis(b_hat, order, axis=1)
    mask = np.take_along_axis(mask, order, axis=1)
    counts = mask.sum(axis=-1)
    many = np.flatnonzero(counts > _ENUMERATE_MAX_ROWS)
    if many.size:
        out[many] = _least_violation_lp(a_hat[many], b_hat[many], mask[many])
    by_count = np.argsort(-counts, kind="stable")  # most rows first: a chunk's first is its largest
    by_count = by_count[counts[by_count] <= _ENUMERATE_MAX_ROWS]
    start = 0
    while start < by_count.size:
        m = int(counts[by_count[start]])
        per_robot = max(1, m * (m - 1) * (m - 2) // 6 + m * (m - 1) // 2)
        stop = start + max(1, _TRIPLE_BUDGET // per_robot)
        idx = by_count[start:stop]
        out[idx] = _least_violation_chunk(a_hat[idx, :m], b_hat[idx, :m], mask[idx, :m])
        start = stop
    return out


_STEP_SIZES = 0.5 ** np.arange(30)


def _relax_objective(u, u0, a_hat, b_hat, mask, weight):
    """``|u - u0|^2 + weight * sum max(0, a.u - b)^2`` for ``u (R, S, 2)`` candidates."""
    viol = violation(a_hat[:, None, :, 0], a_hat[:, None, :, 1], b_hat[:, None, :], u[..., 0, None], u[..., 1, None])
    viol = np.where(mask[:, None, :] & (viol > 0), viol, 0.0)
    step = u - u0[:, None, :]
    return np.einsum("rsk,rsk->rs", step, step) + weight * np.einsum("rsm,rsm->rs", viol, viol)


def _relax_chunk(u0, a_hat, b_hat, mask, weight: float):
    """Minimise ``F(u) = |u - u0|^2 + weight * sum_k max(0, a_k . u - b_k)^2`` (scaled rows).

    ``F`` is strictly convex and piecewise quadratic. Damped Newton: the Newton step of the
    currently violated rows, halved until ``F`` decreases (Armijo); a robot is done when a
    full step keeps its set of violated rows, which makes the step exact. Deterministic.
    """
    u = u0.copy()
    todo = np.arange(u0.shape[0])
    eye = np.eye(2)
    for _ in range(100):
        a_t, b_t, m_t, u0_t, u_t = a_hat[todo], b_hat[todo], mask[todo], u0[todo], u[todo]
        viol = np.where(m_t, _violation(u_t, a_t, b_t, m_t), 0.0)
        w = weight * (viol > 0)
        grad = 2.0 * (u_t - u0_t) + 2.0 * np.einsum("rm,rm,rmi->ri", w, viol, a_t)
        hess = 2.0 * (eye + np.einsum("rm,rmi,rmj->rij", w, a_t, a_t))
        direction = -np.linalg.solve(hess, grad[..., None])[..., 0]
        f_now = _relax_objective(u_t[:, None, :], u0_t, a_t, b_t, m_t, weight)[:, 0]
        slope = np.einsum("rk,rk->r", grad, direction)
        # the full step first (almost always taken); the shorter ones only where it is not
        full = u_t + _STEP_SIZES[0] * direction
        first = np.zeros(todo.size, dtype=np.intp)
        short = np.flatnonzero(
            _relax_objective(full[:, None, :], u0_t, a_t, b_t, m_t, weight)[:, 0]
            > f_now + 1e-4 * _STEP_SIZES[0] * slope
        )
        if short.size:
            trial = u_t[short, None, :] + _STEP_SIZES[None, :, None] * direction[short, None, :]
            f_trial = _relax_objective(trial, u0_t[short], a_t[short], b_t[short], m_t[short], weight)
            accept = f_trial <= f_now[short, None] + 1e-4 * _STEP_SIZES[None, :] * slope[short, None]
            first[short] = np.where(accept.any(axis=-1), accept.argmax(axis=-1), len(_STEP_SIZES) - 1)
        u[todo] = u_t + _STEP_SIZES[first][:, None] * direction
        new_viol = np.where(m_t, _violation(u[todo], a_t, b_t, m_t), 0.0)
        same = ((new_viol > 0) == (viol > 0)).all(axis=-1) & (first == 0)
        tiny = np.abs(direction).max(axis=-1) <= 1e-15 * (1.0 + np.abs(u_t).max(axis=-1))
        todo = todo[~(same | tiny)]
        if todo.size == 0:
            break
    return u


def _chunks(n: int):
    for start in range(0, n, _CHUNK):
        yield slice(start, min(n, start + _CHUNK))


def _solve_exact(u0, rows: _UnitRows, tol, compute: str = "numpy", project=None):
    """Flat ``(R, ...)`` exact solve: ``u, feasible, max_violation, n_active`` (``n_active`` None
    when not counted yet). ``project`` overrides the projection (tests compare the reference)."""
    n_robots = u0.shape[0]
    feasible = np.ones(n_robots, dtype=bool)
    least = np.zeros(n_robots)
    if compute == "numba" and project is None:  # one compiled pass over every robot
        u, found, n_active = _solve_compiled(u0, rows.a, rows.b, rows.mask, rows.scale)
        empty_idx = np.flatnonzero(~found)
    else:
        project = project or _project_incremental
        a_hat, b_hat, mask = rows.full()
        u, n_active = u0.copy(), None
        outside = np.flatnonzero((_violation(u0, a_hat, b_hat, mask) > 0).any(axis=-1))
        empty = [np.zeros(0, dtype=np.intp)]
        for part in _chunks(outside.size):
            idx = outside[part]
            u_part, found = project(u0[idx], a_hat[idx], b_hat[idx], mask[idx])
            u[idx] = u_part
            empty.append(idx[~found])
        empty_idx = np.concatenate(empty)
    if empty_idx.size == 0:
        return u, feasible, least, n_active
    a_hat, b_hat, mask = rows.take(empty_idx)
    least[empty_idx] = np.maximum(_least_violation(a_hat, b_hat, mask, compute), 0.0)
    near = least[empty_idx] <= tol
    within = empty_idx[near]
    if within.size:  # empty by at most tol: feasible, projected onto the tol-relaxed polygon
        a_w, b_w, mask_w = a_hat[near], b_hat[near], mask[near]
        if project is None:
            u[within] = _solve_compiled(u0[within], a_w, b_w + tol, mask_w)[0]
        else:
            u[within] = project(u0[within], a_w, b_w + tol, mask_w)[0]
        if n_active is not None:
            n_active[within] = _count_active(u[within], a_w, b_w, mask_w)
    feasible[empty_idx] = least[empty_idx] <= tol
    return u, feasible, least, n_active


# ----------------------------------------------------------------------------- qpsolvers


@cache
def _qpsolvers_names() -> tuple[str, ...]:
    import qpsolvers

    return tuple(sorted(qpsolvers.available_solvers))


def solver_names() -> tuple[str, ...]:
    """Every solver name :func:`solve` accepts here: ``"exact"`` and the installed qpsolvers back ends."""
    return ("exact", *_qpsolvers_names())


def _solve_qpsolvers(u0, a, b, mask, solver: str, options: dict):
    """Robot by robot through qpsolvers. Returns ``u, found, status``."""
    import warnings

    import qpsolvers

    n_robots = u0.shape[0]
    u = u0.copy()
    status = np.full(n_robots, Status.OPTIMAL, dtype=np.int8)
    eye = np.eye(2)
    for r in range(n_robots):  # a reference path for cross-checks: one robot at a time by design
        rows_r = mask[r]
        if not rows_r.any():
            continue
        try:
            with warnings.catch_warnings():  # back ends warn on every infeasible problem
                warnings.simplefilter("ignore")
                x = qpsolvers.solve_qp(eye, -u0[r], a[r][rows_r], b[r][rows_r], solver=solver, **options)
        except Exception:  # a failing back end is a status, never a crash or a silent None
            status[r] = Status.SOLVER_ERROR
            continue
        if x is None or not np.all(np.isfinite(x)):
            status[r] = Status.NOT_FOUND
        else:
            u[r] = x
    return u, status == Status.OPTIMAL, status


# ----------------------------------------------------------------------------- public


def solve(
    u_nominal: np.ndarray,
    constraints: Constraints,
    *,
    solver: str = "exact",
    tol: float = 1e-6,
    on_infeasible: str = "relax",
    relax_weight: float = RELAX_WEIGHT,
    solver_options: dict | None = None,
    compute: str = "auto",
) -> QPResult:
    """Solve every robot's CBF QP ``min 1/2 |u - u_nom|^2 s.t. a . u <= b``.

    Args:
        u_nominal: ``(..., N, 2)`` nominal inputs (the policy's actions).
        constraints: rows with ``a (..., N, M, 2)``, ``b (..., N, M)``, ``mask (..., N, M)``.
        solver: ``"exact"`` (batched, exact; default) or a qpsolvers back end such as
            ``"clarabel"``, ``"daqp"``, ``"quadprog"``, ``"osqp"`` (robot by robot).
        tol: no-solution threshold on the least worst violation of the unit-scaled rows.
        on_infeasible: input of a robot without a solution: ``"relax"`` (least violation:
            ``|u - u_nom|^2`` plus ``relax_weight`` times the squared scaled violations),
            ``"brake"`` (Theorem 2's ``-m (gamma + 1/T_c) v_i``, needs ``constraints.brake``),
            ``"nominal"`` (``u_nom`` unchanged) or ``"raise"`` (:class:`InfeasibleQPError`).
        relax_weight: penalty weight of ``"relax"``.
        solver_options: keyword arguments for a qpsolvers back end (e.g. tolerances).
        compute: ``"auto"`` (compiled when numba is installed), ``"numpy"`` (no compiled code)
            or ``"numba"``: how the ``"exact"`` solver and the least violation run.

    Returns:
        :class:`QPResult`.
    """
    if not isinstance(constraints, Constraints):
        raise InvalidArgumentError(f"constraints must be a cbf_marl.cbf.Constraints, got {type(constraints).__name__}")
    u_nominal = as_float_array("u_nominal", u_nominal, last_dims=(2,), min_ndim=2)
    batch_shape = constraints.b.shape[:-1]
    if u_nominal.shape[:-1] != batch_shape:
        raise InvalidArgumentError(
            f"u_nominal must have shape {(*batch_shape, 2)} to match the constraints, got {u_nominal.shape}"
        )
    names = solver_names()
    if solver not in names:
        raise UnknownNameError(f"solver must be one of {', '.join(map(repr, names))}; got {solver!r}")
    check_choice("on_infeasible", on_infeasible, FALLBACKS)
    compute = _compiled.resolve(compute)
    if not (np.isfinite(tol) and tol >= 0):
        raise InvalidArgumentError(f"tol must be finite and >= 0, got {tol!r}")
    if on_infeasible == "brake" and constraints.brake is None:
        raise InvalidArgumentError("on_infeasible='brake' needs constraints.brake (rows built from velocities)")

    n_rows_total = constraints.b.shape[-1]
    u0 = u_nominal.reshape(-1, 2)
    a = np.asarray(constraints.a, dtype=np.float64).reshape(-1, n_rows_total, 2)
    b = np.asarray(constraints.b, dtype=np.float64).reshape(-1, n_rows_total)
    mask = np.asarray(constraints.mask, dtype=bool).reshape(-1, n_rows_total)
    rows = _UnitRows(a, b, mask, constraints.row_norm)

    if solver == "exact":
        u, feasible, least, n_active = _solve_exact(u0, rows, tol, compute)
        status = np.where(feasible, Status.OPTIMAL, Status.INFEASIBLE).astype(np.int8)
    else:
        u, feasible, status = _solve_qpsolvers(u0, a, b, mask, solver, dict(solver_options or {}))
        n_active = None
        a_hat, b_hat, mask = rows.full()
        least = np.maximum(_violation(u, a_hat, b_hat, mask).max(axis=-1, initial=-np.inf), 0.0)
        missing = np.flatnonzero(~feasible)
        least[missing] = np.maximum(_least_violation(a_hat[missing], b_hat[missing], mask[missing], compute), 0.0)
        least = np.where(np.isfinite(least), least, 0.0)

    failed = np.flatnonzero(~feasible)
    fallback = None
    if failed.size:
        fallback = on_infeasible
        if on_infeasible == "raise":
            robots = [tuple(int(i) for i in np.unravel_index(r, batch_shape)) for r in failed]
            raise InfeasibleQPError(
                f"no input satisfies the CBF rows of {len(robots)} robot(s) (index (..., robot)): "
                f"{robots[:10]}{' ...' if len(robots) > 10 else ''}; least worst violation "
                f"{least[failed].max():.3g} > tol {tol:g}",
                robots,
            )
        if on_infeasible == "relax":
            for part in _chunks(failed.size):
                idx = failed[part]
                u[idx] = _relax_chunk(u0[idx], *rows.take(idx), relax_weight)
        elif on_infeasible == "brake":
            assert constraints.brake is not None
            u[failed] = np.broadcast_to(constraints.brake, u_nominal.shape).reshape(-1, 2)[failed]
        else:
            u[failed] = u0[failed]

    if n_active is None:
        n_active = _count_active(u, *rows.full())
    elif failed.size:
        n_active[failed] = _count_active(u[failed], *rows.take(failed))
    return QPResult(
        u=u.reshape(u_nominal.shape),
        feasible=feasible.reshape(batch_shape),
        max_violation=least.reshape(batch_shape),
        n_rows=mask.sum(axis=-1).reshape(batch_shape),
        n_active=n_active.reshape(batch_shape),
        status=status.reshape(batch_shape),
        fallback=fallback,
        n_fallback=int(failed.size),
    )
