"""The centralized CBF-QP: one QP over every robot's input, the reference of decentralization.

Per env, ``minimize sum_i 1/2 |u_i - u_nom_i|^2`` over all ``2N`` inputs subject to the pair
condition (10) of every pair ``i < j`` (with a sensing radius, of every pair closer than it),
written as ``Lg_h . (u_i - u_j) <= Lf_h + gamma h`` with ``Lg_h = (T_c / m) n`` (12), plus the
input-limit rows of each robot when given. It needs every robot's state and input in one place,
so it is **not decentralized**: it is what the decentralized schemes are measured against
(their rows, added in pairs, imply (10); this QP asks for (10) and nothing more).

Solved by ``solver="exact"`` (the default): Goldfarb and Idnani's dual active-set method, one
env per iteration of a compiled loop over envs (numba back end), the pair rows built in the
loop from :mod:`cbf_marl._formulas` and the answer certified by the KKT conditions to
round-off; an env it does not certify (among them every env without a solution) goes to
clarabel. Or through qpsolvers with a sparse back end by name (``"clarabel"``, interior point,
then polished onto its active set by one dense KKT solve, exact to round-off), one env at a
time: the envs are a loop, the robots never are. The two agree to round-off
(``tests/test_centralized.py``); the qpsolvers path is the reference and the cross-check.
Theorem 2's brake input ``-m (gamma + 1/T_c) v_i`` satisfies every asymmetric row and so (10)
for every pair at distance >= r_s: without input limits the QP is feasible wherever every
pair is at least r_s apart.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import cache

import numpy as np

from cbf_marl._formulas import ACTIVE, COINCIDENT, distance, frame, input_gain, pair_condition, unit
from cbf_marl.backends.base import Backend, OwnRows, WarmStart
from cbf_marl.cbf import brake_input, centralized_margin
from cbf_marl.errors import InfeasibleQPError, InvalidArgumentError, UnknownNameError
from cbf_marl.params import CBFParams
from cbf_marl.qp import RELAX_WEIGHT, Status, check_fallback

__all__ = ["CentralizedResult", "PairRows", "pair_rows", "solve", "solver_names"]

EXACT = "exact"
"""The project's own solver: a dual active-set method compiled over envs
(:func:`cbf_marl._kernel_source.qp_project`, numba back end), certified by the KKT conditions;
an env it does not certify, and every env on the numpy back end, goes to :data:`BACKUP_SOLVER`."""
BACKUP_SOLVER = "clarabel"
DEFAULT_SOLVER = EXACT
SOLVER_OPTIONS: dict[str, dict] = {}
"""Back-end options used when none are given (none: the back end's defaults; the solution is
polished onto its active set, :func:`_polish`)."""


@cache
def check_solver(solver: object) -> str:
    """``solver`` if it is ``"exact"`` or a sparse qpsolvers back end (:func:`solver_names`),
    else :class:`UnknownNameError`."""
    names = (EXACT, *solver_names())
    if not isinstance(solver, str) or solver not in names:
        raise UnknownNameError(
            f"solver: the centralized QP takes 'exact' (the compiled dual active-set method) or a sparse "
            f"qpsolvers back end, one of {', '.join(map(repr, names))}; got {solver!r}"
        )
    return solver


def solver_names() -> tuple[str, ...]:
    """The sparse qpsolvers back ends installed here (clarabel always; osqp, piqp, proxqp, ...)."""
    import qpsolvers

    return tuple(sorted(set(qpsolvers.sparse_solvers) & set(qpsolvers.available_solvers)))


@dataclass(frozen=True)
class PairRows:
    """The pair condition (10) of the pairs of one env as rows ``gain . (u_i - u_j) <= bound``.

    Attributes:
        first, second: ``(P,)`` robot indices ``i < j`` of each pair.
        gain: ``(P, 2)`` ``Lg_h = (T_c / m) n`` with ``n`` from i to j (12).
        bound: ``(P,)`` (10) at zero inputs, ``Lf_h + gamma h``.
    """

    first: np.ndarray
    second: np.ndarray
    gain: np.ndarray
    bound: np.ndarray

    def value(self, u: np.ndarray) -> np.ndarray:
        """``(P,)`` the left side of (10) with inputs ``u (N, 2)``: ``bound - gain . (u_i - u_j)``."""
        du = u[self.first] - u[self.second]
        return self.bound - (self.gain[:, 0] * du[:, 0] + self.gain[:, 1] * du[:, 1])


def pair_rows(
    positions: np.ndarray, velocities: np.ndarray, params: CBFParams, radius: float | None = None
) -> PairRows:
    """(10) of every pair ``i < j`` of one env (``(N, 2)`` true state), or of the pairs closer
    than ``radius``. Coincident robots (closer than 1e-12 m) get ``n = (1, 0)``, as the
    decentralized rows' ``on_coincident="fixed"``."""
    first, second = np.triu_indices(positions.shape[0], 1)
    p = positions[second] - positions[first]
    v = velocities[second] - velocities[first]
    d = distance(p[:, 0], p[:, 1])
    if radius is not None:
        keep = d <= radius
        first, second, p, v, d = first[keep], second[keep], p[keep], v[keep], d[keep]
    coincident = d < COINCIDENT
    d = np.where(coincident, COINCIDENT, d)
    nx, ny = unit(p[:, 0], p[:, 1], d)
    nx, ny = np.where(coincident, 1.0, nx), np.where(coincident, 0.0, ny)
    t_c, t_gain, sampled, gamma, r_s, mass = params.terms()
    vx, vy = v[:, 0], v[:, 1]
    d, nx, ny, bend = frame(p[:, 0], p[:, 1], vx, vy, d, nx, ny, t_c, sampled)
    bound = pair_condition(d, nx, ny, vx, vy, 0.0, 0.0, bend, t_c, t_gain, gamma, r_s, mass)
    gx, gy = input_gain(nx, ny, t_gain, mass)
    return PairRows(first, second, np.stack([gx, gy], axis=-1), bound)


@dataclass(frozen=True)
class CentralizedResult:
    """The centralized QP of every env.

    Attributes:
        u: ``(B, N, 2)`` the solution where ``feasible``, else the fallback's input.
        feasible: ``(B,)`` the back end found a solution within ``tol`` of every row.
        status: ``(B,)`` int8 :class:`cbf_marl.qp.Status` codes (``INFEASIBLE``: the back end
            certified the rows empty; ``NOT_FOUND``: it stopped without a solution or a
            certificate; ``SOLVER_ERROR``: it raised).
        solver_status: ``(B,)`` the back end's own status words (clarabel: ``"Solved"``, ...).
        max_violation: ``(B,)`` largest unit-scaled row violation at ``u`` (0 if none).
        correction: ``(B,)`` ``sum_i |u_i - u_nom_i|^2`` at ``u``.
        margin: ``(B, N)`` each robot's lowest (10) over its pairs at ``u`` (``+inf`` with none).
        n_rows: ``(B, N)`` pairs (rows) each robot is in.
        n_active: ``(B, N)`` of those, the ones active at ``u`` (to ``ACTIVE (1 + |bound|)``).
        fallback: name of the fallback used, or None. n_fallback: envs that needed it.
        n_backup: envs ``solver="exact"`` left to :data:`BACKUP_SOLVER` (not certified by the
            compiled method; every env without a solution is among them).
        env_margin: ``(B,)`` each env's lowest (10) at ``u`` over its pairs (within the radius;
            ``-inf`` for coincident robots), :func:`cbf_marl.cbf.centralized_margin`'s value;
            only with ``solve(env_margin=True)``, else None.
    """

    u: np.ndarray
    feasible: np.ndarray
    status: np.ndarray
    solver_status: tuple[str, ...]
    max_violation: np.ndarray
    correction: np.ndarray
    margin: np.ndarray
    n_rows: np.ndarray
    n_active: np.ndarray
    fallback: str | None
    n_fallback: int
    n_backup: int = 0
    env_margin: np.ndarray | None = None


def _matrix(rows: PairRows, n_agents: int, limit_rows: tuple[np.ndarray, np.ndarray] | None, own=None):
    """``G x <= h`` in ``x = u.reshape(2N)``, rows scaled to unit norm, as a sparse matrix;
    ``own``: one env's state-source rows ``(a (N, K, 2), b (N, K), mask (N, K))`` (unit), or None."""
    import scipy.sparse as sp

    n_pairs = rows.bound.size
    scale = np.sqrt(2.0) * distance(rows.gain[:, 0], rows.gain[:, 1])
    g = rows.gain / scale[:, None]
    cols = np.stack([2 * rows.first, 2 * rows.first + 1, 2 * rows.second, 2 * rows.second + 1], axis=-1)
    vals = np.stack([g[:, 0], g[:, 1], -g[:, 0], -g[:, 1]], axis=-1)
    index = np.repeat(np.arange(n_pairs), 4)
    h = rows.bound / scale
    if limit_rows is not None:  # robot i's k-th limit row on x[2i], x[2i + 1]
        a, b = limit_rows
        robot = np.repeat(np.arange(n_agents), len(b))
        side = np.tile(np.arange(len(b)), n_agents)
        limit_index = n_pairs + np.arange(robot.size)
        index = np.concatenate([index, np.repeat(limit_index, 2)])
        cols = np.concatenate([cols.ravel(), np.stack([2 * robot, 2 * robot + 1], axis=-1).ravel()])
        vals = np.concatenate([vals.ravel(), a[side].ravel()])
        h = np.concatenate([h, b[side]])
    if own is not None:  # robot i's own rows (obstacles) on x[2i], x[2i + 1]
        a, b, mask = own
        robot, side = np.nonzero(mask)
        own_index = h.size + np.arange(robot.size)
        index = np.concatenate([np.ravel(index), np.repeat(own_index, 2)])
        cols = np.concatenate([np.ravel(cols), np.stack([2 * robot, 2 * robot + 1], axis=-1).ravel()])
        vals = np.concatenate([np.ravel(vals), a[robot, side].ravel()])
        h = np.concatenate([h, b[robot, side]])
    shape = (h.size, 2 * n_agents)
    return sp.csc_matrix((np.ravel(vals), (index, np.ravel(cols))), shape=shape), h


def inputs_exist(
    positions: np.ndarray,
    velocities: np.ndarray,
    params: CBFParams,
    fixed: dict[int, tuple[float, float]] | None = None,
) -> bool:
    """Whether some input of every robot of one env (``(N, 2)`` true state) meets every pair's
    (10) (or (10-D), as ``params`` says), with the robots of ``fixed`` held at the inputs given
    (``{robot: (ux, uy)}``): a linear program (scipy's HiGHS).

    This is the question behind every decentralized split: if no joint input exists with some
    robots coasting, no rows that let those robots coast can leave every other robot an input
    (docs/liveness.md, "One round of messages"). Without ``fixed`` it is true on the whole safe
    set (the brake, Theorem 2)."""
    from scipy.optimize import linprog

    n_agents = positions.shape[0]
    fixed = {} if fixed is None else fixed
    for robot, u in fixed.items():
        if not 0 <= robot < n_agents or len(u) != 2 or not np.all(np.isfinite(u)):
            raise InvalidArgumentError(
                f"fixed must map robots 0..{n_agents - 1} to finite (ux, uy), got {robot!r}: {u!r}"
            )
    G, h = _matrix(pair_rows(positions, velocities, params), n_agents, None)
    bounds = [(None, None)] * (2 * n_agents)
    for robot, (ux, uy) in fixed.items():
        bounds[2 * robot], bounds[2 * robot + 1] = (ux, ux), (uy, uy)
    result = linprog(np.zeros(2 * n_agents), A_ub=G, b_ub=h, bounds=bounds, method="highs")
    if result.status not in (0, 2):  # 0: a solution, 2: certified infeasible
        raise RuntimeError(f"the linear program stopped without an answer: {result.message}")
    return result.status == 0


def _qp(P, q, G, h, solver: str, options: dict):
    """One sparse QP through qpsolvers: ``(x or None, status word, certified infeasible)``;
    ``x`` polished onto its active set (:func:`_polish`)."""
    import qpsolvers

    with warnings.catch_warnings():  # back ends warn on every infeasible problem
        warnings.simplefilter("ignore")
        solution = qpsolvers.solve_problem(qpsolvers.Problem(P, q, G, h), solver=solver, **options)
    word = str((solution.extras or {}).get("status", "found" if solution.found else "not found"))
    x = solution.x if solution.found and solution.x is not None and np.all(np.isfinite(solution.x)) else None
    if x is not None and solution.z is not None:
        x = _polish(x, -q, G, h, np.asarray(solution.z))
    return x, word, "Infeasible" in word


POLISH_TOL = 1e-9
"""A polished solution may violate a unit-scaled row, or have a multiplier below zero, by this."""


def _polish(x: np.ndarray, x0: np.ndarray, G, h: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The exact solution on the active set of an interior-point solution ``x`` (duals ``z``).

    An interior-point method stops at a duality gap, which leaves ``x`` about the square root of
    the gap from the optimum (measured: 1e-5 at N = 40 with clarabel's defaults). With ``P = I``
    the optimum on a set ``A`` of rows held with equality is ``x0 - A^T lambda`` with
    ``(A A^T) lambda = A x0 - h_A``: one small dense solve. Starting from the rows the duals
    mark, rows with ``lambda < 0`` leave and violated rows join, one at a time, until the KKT
    conditions hold (every row satisfied and ``lambda >= 0``, to :data:`POLISH_TOL`): then that
    is the QP's solution. If they do not within ``2N`` changes, ``x`` is returned unchanged.
    """
    active = [int(i) for i in np.flatnonzero(z > 1e-3 * max(1e-12, float(z.max(initial=0.0))))]
    rows = G.toarray() if G.shape[0] <= 4 * G.shape[1] else None
    for _ in range(2 * G.shape[1]):
        if not active or len(active) > G.shape[1]:
            return x
        A = rows[active] if rows is not None else G[active].toarray()
        try:
            lam = np.linalg.solve(A @ A.T, A @ x0 - h[active])
        except np.linalg.LinAlgError:  # dependent rows: the least-squares multipliers
            lam = np.linalg.lstsq(A @ A.T, A @ x0 - h[active], rcond=None)[0]
        polished = x0 - A.T @ lam
        if lam.min() < -POLISH_TOL:
            active.pop(int(np.argmin(lam)))
            continue
        excess = G @ polished - h
        worst = int(np.argmax(excess))
        if excess[worst] <= POLISH_TOL:
            return polished
        active.append(worst)
    return x


WORKING_SET_MIN_ROWS = 200
"""Problems with more rows than this are solved by constraint generation (:func:`_working_set_qp`)."""


def _working_set_qp(P, u0: np.ndarray, G, h: np.ndarray, solver: str, options: dict, tol: float):
    """The QP ``min 1/2 |x - u0|^2 s.t. G x <= h`` by constraint generation, exactly.

    Start from the rows within ``2 max(0, max violation at u0) + 1e-3`` of binding at ``u0``,
    solve, add every row the solution violates (by more than ``tol / 10``), repeat. The final
    solution is optimal for a subset of the rows and satisfies all of them, so it is optimal for
    the full QP (whose feasible set is the smaller one); a subset that is empty certifies the
    full QP empty. Most pairs of a large swarm are far apart: N = 100 has 4,950 pair rows, of
    which a few hundred can bind. Below :data:`WORKING_SET_MIN_ROWS` rows, one solve of all.
    """
    if h.size <= WORKING_SET_MIN_ROWS:
        return _qp(P, -u0, G, h, solver, options)
    slack = h - G @ u0
    working = slack <= 2.0 * max(0.0, -float(slack.min())) + 1e-3
    while True:
        if not working.any():
            return u0.copy(), "Solved", False
        x, word, certified = _qp(P, -u0, G[working], h[working], solver, options)
        if x is None:
            return x, word, certified
        violated = (G @ x - h > 0.1 * tol) & ~working
        if not violated.any():
            return x, word, certified
        working |= violated


def _relaxed(u0: np.ndarray, G, h: np.ndarray, solver: str, options: dict, weight: float):
    """``min 1/2 |u - u0|^2 + weight/2 |s|^2  s.t.  G u - s <= h``: the least-violation input."""
    import scipy.sparse as sp

    n_rows, n_vars = G.shape
    P = sp.block_diag([sp.eye(n_vars), weight * sp.eye(n_rows)], format="csc")
    q = np.concatenate([-u0, np.zeros(n_rows)])
    A = sp.hstack([G, -sp.eye(n_rows)], format="csc")
    x, _, _ = _qp(P, q, A, h, solver, options)
    return None if x is None else x[:n_vars]


def _solve_env(eye, u0, G, h, solver, options, tol, on_infeasible, velocities, params):
    """One env's QP: ``(u (N, 2), status, the back end's word)``; without a solution ``u`` is
    ``on_infeasible``'s (relax, brake or the nominal input; ``"raise"`` is the caller's)."""
    n_agents = u0.size // 2
    try:
        x, word, certified = _working_set_qp(eye, u0, G, h, solver, options, tol)
    except Exception as error:  # a failing back end is a status, never a crash
        x, word, certified = None, f"error: {type(error).__name__}", False
    if x is not None and float(np.max(G @ x - h)) <= tol:
        return x.reshape(n_agents, 2), Status.OPTIMAL, word
    status = Status.INFEASIBLE if certified else Status.SOLVER_ERROR if word.startswith("error") else Status.NOT_FOUND
    u = u0.reshape(n_agents, 2)
    if on_infeasible == "relax":
        x = _relaxed(u0, G, h, solver, options, RELAX_WEIGHT)
        u = u if x is None else x.reshape(n_agents, 2)
    elif on_infeasible == "brake":
        u = brake_input(velocities, params)
    return u, status, word


def _pair_report(rows: PairRows, u: np.ndarray, n_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's lowest (10) over its pairs with the inputs ``u (N, 2)``, and its active pair rows."""
    margin = np.full(n_agents, np.inf)
    value = rows.value(u)
    np.minimum.at(margin, rows.first, value)
    np.minimum.at(margin, rows.second, value)
    active = np.abs(value) <= ACTIVE * (1.0 + np.abs(rows.bound))
    n_active = np.bincount(rows.first[active], minlength=n_agents) + np.bincount(
        rows.second[active], minlength=n_agents
    )
    return margin, n_active


def _unit_limit_rows(limit_rows: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray] | None:
    """Input-limit rows ``(a (K, 2), b (K,))`` scaled to unit normals (every row of the QP is unit)."""
    if limit_rows is None:
        return None
    a, b = (np.asarray(x, dtype=np.float64) for x in limit_rows)
    if a.ndim != 2 or a.shape[1] != 2 or b.shape != a.shape[:1]:
        raise InvalidArgumentError(f"limit_rows must be (a (K, 2), b (K,)), got shapes {a.shape}, {b.shape}")
    norm = distance(a[:, 0], a[:, 1])
    if not np.all(norm > 0) or not np.all(np.isfinite(b)):
        raise InvalidArgumentError("limit_rows: every row needs a nonzero normal a_k and a finite b_k")
    return a / norm[:, None], b / norm


@dataclass
class _Report:
    """What :func:`solve` fills in for every env: inputs, status, the solver's word, the largest
    violation, and per robot its lowest (10), pair rows and active pairs."""

    u: np.ndarray
    status: np.ndarray
    words: list[str]
    worst: np.ndarray
    margin: np.ndarray
    n_rows: np.ndarray
    n_active: np.ndarray

    @classmethod
    def empty(cls, u_nominal: np.ndarray) -> _Report:
        n_envs, n_agents = u_nominal.shape[:2]
        return cls(
            u_nominal.copy(), np.zeros(n_envs, dtype=np.int8), ["no rows"] * n_envs, np.zeros(n_envs),
            np.full((n_envs, n_agents), np.inf), np.zeros((n_envs, n_agents), dtype=np.int64),
            np.zeros((n_envs, n_agents), dtype=np.int64),
        )  # fmt: skip


def _solve_each(envs, u_nominal, positions, velocities, params, radius, limit_rows, solver, options, tol,
                on_infeasible, out: _Report, own_rows=None) -> list[int]:  # fmt: skip
    """The envs ``envs`` one sparse QP each through qpsolvers (inside one, every robot at once),
    into ``out``; returns the envs without a solution."""
    import scipy.sparse as sp

    n_agents = u_nominal.shape[1]
    failed: list[int] = []
    eye = sp.eye(2 * n_agents, format="csc")
    for env in envs:
        rows = pair_rows(positions[env], velocities[env], params, radius)
        out.n_rows[env] = np.bincount(rows.first, minlength=n_agents) + np.bincount(rows.second, minlength=n_agents)
        u0 = u_nominal[env].reshape(-1)
        own = None if own_rows is None else (own_rows.a[env], own_rows.b[env], own_rows.mask[env])
        G, h = _matrix(rows, n_agents, limit_rows, own)
        if h.size == 0:
            out.words[env] = "no rows"
            continue
        out.u[env], out.status[env], out.words[env] = _solve_env(
            eye, u0, G, h, solver, options, tol, on_infeasible, velocities[env], params
        )
        if out.status[env] != Status.OPTIMAL:
            failed.append(int(env))
        out.worst[env] = max(0.0, float(np.max(G @ out.u[env].reshape(-1) - h)))
        out.margin[env], out.n_active[env] = _pair_report(rows, out.u[env], n_agents)
    return failed


def solve(
    u_nominal: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    params: CBFParams,
    *,
    radius: float | None = None,
    limit_rows: tuple[np.ndarray, np.ndarray] | None = None,
    solver: str = DEFAULT_SOLVER,
    tol: float = 1e-6,
    on_infeasible: str = "relax",
    solver_options: dict | None = None,
    compute: str | Backend = "auto",
    warm: WarmStart | None = None,
    own_rows: OwnRows | None = None,
    env_margin: bool = False,
) -> CentralizedResult:
    """Solve the centralized QP of every env. Arguments are ``(B, N, 2)`` (true state).

    Args:
        u_nominal: the nominal inputs (the policy's actions).
        positions, velocities: the true state.
        params: the CBF parameters.
        radius: None (every pair, as the paper) or a sensing radius: the pairs closer than it.
        limit_rows: per-robot input rows ``(a (K, 2), b (K,))`` (see
            :class:`cbf_marl.sources.InputLimit`; scaled to unit normals), or None.
        solver: ``"exact"`` (default: the compiled dual active-set method over every env at
            once, :func:`cbf_marl._kernel_source.qp_project`, certified by the KKT conditions to
            :data:`POLISH_TOL`; envs it does not certify, among them every env without a
            solution, and every env on the numpy back end go to :data:`BACKUP_SOLVER`, counted
            in ``n_backup``) or a sparse qpsolvers back end (:func:`solver_names`), polished.
        tol: an env is feasible when the returned input violates no unit-scaled row by more.
        on_infeasible: input of an env without a solution: ``"relax"`` (the least-violation
            QP, penalty :data:`cbf_marl.qp.RELAX_WEIGHT` on squared scaled violations, as the
            decentralized schemes' fallback), ``"brake"``
            (Theorem 2's ``-m (gamma + 1/T_c) v_i`` for every robot), ``"nominal"`` or
            ``"raise"`` (:class:`~cbf_marl.errors.InfeasibleQPError`).
        solver_options: keyword arguments for the qpsolvers back end (None: :data:`SOLVER_OPTIONS`).
        compute: the back end that runs ``"exact"`` (``"auto"``, ``"numba"``, ``"numpy"``: the
            qpsolvers path, the reference).
        warm: each env's start for ``"exact"`` (the back end's ``warm_start(B, N)``, updated in
            place), or None.
        own_rows: each robot's state-source rows (:class:`~cbf_marl.backends.base.OwnRows`,
            ``(B, N, K)``: obstacles), or None. With them every env goes to the qpsolvers path
            (the compiled method does not take them yet).
        env_margin: also each env's lowest (10) at its input (``CentralizedResult.env_margin``):
            from the compiled method's own frames where it certified the env, else computed.
    """
    from cbf_marl import backends

    check_solver(solver)
    check_fallback(on_infeasible)
    u_nominal = np.asarray(u_nominal, dtype=np.float64)
    if u_nominal.ndim != 3 or u_nominal.shape != np.shape(positions) or u_nominal.shape != np.shape(velocities):
        raise InvalidArgumentError(
            "u_nominal, positions, velocities must all have shape (B, N, 2), got "
            f"{u_nominal.shape}, {np.shape(positions)}, {np.shape(velocities)}"
        )
    limit_rows = _unit_limit_rows(limit_rows)
    n_envs, n_agents = u_nominal.shape[:2]
    if warm is not None:
        warm.check(n_envs, n_agents)
    out = _Report.empty(u_nominal)
    todo: np.ndarray | range = range(n_envs)
    step = None
    if solver == EXACT and own_rows is None:
        step = backends.resolve(compute).centralized_qp(
            u_nominal, np.asarray(positions, dtype=np.float64), np.asarray(velocities, dtype=np.float64),
            params, radius, limit_rows, warm, env_margin,
        )  # fmt: skip
    if solver == EXACT:
        solver = BACKUP_SOLVER
    if step is not None:
        out.u[step.certified] = step.u[step.certified]
        out.worst[:], out.margin[:] = step.max_violation, step.margin
        out.n_rows[:], out.n_active[:] = step.n_rows, step.n_active
        out.words[:] = [EXACT if ok else "" for ok in step.certified]
        todo = np.flatnonzero(~step.certified)
    options = dict(SOLVER_OPTIONS.get(solver, {}) if solver_options is None else solver_options)
    failed = _solve_each(todo, u_nominal, positions, velocities, params, radius, limit_rows, solver, options, tol,
                         on_infeasible, out, own_rows)  # fmt: skip
    u, status, words = out.u, out.status, out.words
    worst, margin, n_rows, n_active = out.worst, out.margin, out.n_rows, out.n_active
    if failed and on_infeasible == "raise":
        raise InfeasibleQPError(
            f"the centralized QP of {len(failed)} env(s) {failed[:10]} has no solution "
            f"(back end: {', '.join(sorted({words[e] for e in failed}))})",
            [(e,) for e in failed],
        )
    correction = np.einsum("bnk,bnk->b", u - u_nominal, u - u_nominal)
    lowest = None
    if env_margin:
        lowest = np.empty(n_envs) if step is None or step.env_margin is None else step.env_margin
        redo = np.arange(n_envs) if step is None or step.env_margin is None else np.asarray(todo)
        if redo.size:  # the envs another solver (or a fallback) gave their inputs
            p, v = np.asarray(positions, dtype=np.float64), np.asarray(velocities, dtype=np.float64)
            lowest[redo] = centralized_margin(p[redo], v[redo], u[redo], params, compute=compute, radius=radius)
    return CentralizedResult(
        u=u,
        feasible=status == Status.OPTIMAL,
        status=status,
        solver_status=tuple(words),
        max_violation=worst,
        correction=correction,
        margin=margin,
        n_rows=n_rows,
        n_active=n_active,
        fallback=on_infeasible if failed else None,
        n_fallback=len(failed),
        n_backup=0 if step is None else len(todo),
        env_margin=lowest,
    )
