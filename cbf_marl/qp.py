"""Each robot's CBF quadratic program (5)/(18), solved for every robot of every env at once.

Robot ``i`` solves ``minimize 1/2 |u - u_nom|^2  subject to  a_ik . u <= b_ik`` over its rows
``k``. The default solver ``"exact"`` works on the rows scaled to unit ``|a|`` and is exact:

1. if ``u_nom`` satisfies every row it is the solution;
2. otherwise the solution lies on the line of a violated row: Seidel's incremental method
   takes the most violated row, projects ``u_nom`` onto its line and clips to the interval the
   rows taken so far leave there, until no row is violated (the back end's ``project``:
   :func:`cbf_marl.backends.numpy.project_incremental`, or its compiled loop); the reference
   :func:`cbf_marl.backends.numpy.project_enumerate` tries every violated row's line instead;
3. if no line has a non-empty interval the polygon is empty, and the least achievable worst
   violation ``min_u max_k (a_k . u - b_k)`` is computed exactly from the dual LP, whose
   optimum has a support of two antiparallel rows or three rows that surround the origin
   (for robots with more than :data:`~cbf_marl._formulas.ENUMERATE_MAX_ROWS` rows, by constraint
   generation on that enumeration, and scipy's HiGHS LP for the few robots it does not settle);
4. a robot whose least violation exceeds ``tol`` has no solution and gets its fallback, as the
   one :class:`~cbf_marl.backends.base.FallbackPolicy` says (the compiled shield kernel follows
   the same policy).

The arithmetic runs on a compute back end (:mod:`cbf_marl.backends`, ``compute=``).

**No-solution** means that least worst violation exceeds ``tol``. Robots whose polygon is empty
but within ``tol`` are feasible and get the projection onto the rows relaxed by ``tol``.

Any solver name that qpsolvers knows solves robot by robot through qpsolvers instead (for
cross-checks, and for users who want a particular back end).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from functools import cache

import numpy as np

from cbf_marl import backends
from cbf_marl._formulas import FALLBACK_BRAKE, FALLBACK_NOMINAL, FALLBACK_RAISE, is_active, tol_relaxation
from cbf_marl._validation import as_float_array, check_choice, check_tolerance
from cbf_marl.backends import Backend
from cbf_marl.backends.base import FALLBACK_CODES, FallbackPolicy
from cbf_marl.backends.numpy import round_off_slack, row_violation
from cbf_marl.cbf import Constraints
from cbf_marl.errors import InfeasibleQPError, InvalidArgumentError

FALLBACKS: tuple[str, ...] = tuple(FALLBACK_CODES)
"""What a robot whose QP has no solution gets (``on_infeasible``): see :class:`FallbackPolicy`."""

RELAX_WEIGHT = 1e6
"""Penalty weight on squared (unit-scaled) row violations of the ``"relax"`` fallback."""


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

    @classmethod
    def build(cls, u, feasible, max_violation, n_rows, n_active, on_infeasible: str, status=None) -> QPResult:
        """The result with the fallback's bookkeeping derived from ``feasible``: every robot
        without a solution got ``on_infeasible``'s input (``status`` :attr:`Status.INFEASIBLE`
        where not given), ``fallback`` names it when any did. The one place a result is made."""
        failed = ~feasible
        if status is None:  # OPTIMAL 0 where feasible, INFEASIBLE 1 elsewhere
            status = failed.astype(np.int8)
        n_fallback = int(np.count_nonzero(failed))
        return cls(
            u=u, feasible=feasible, max_violation=max_violation, n_rows=n_rows, n_active=n_active, status=status,
            fallback=on_infeasible if n_fallback else None, n_fallback=n_fallback,
        )  # fmt: skip


def infeasible_error(robots: list[tuple[int, ...]], least: np.ndarray, tol: float) -> InfeasibleQPError:
    """The error of ``on_infeasible="raise"``, naming the robots without a solution (their
    least worst violations ``least``)."""
    return InfeasibleQPError(
        f"no input satisfies the CBF rows of {len(robots)} robot(s) (index (..., robot)): "
        f"{robots[:10]}{' ...' if len(robots) > 10 else ''}; least worst violation "
        f"{np.max(least):.3g} > tol {tol:g}",
        robots,
    )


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


def _count_active(u, a_hat, b_hat, mask):
    """``(R,)`` rows active at ``u (R, 2)``."""
    active = is_active(a_hat[..., 0], a_hat[..., 1], b_hat, u[:, None, 0], u[:, None, 1])
    return (mask & active).sum(axis=-1)


def _project_relaxed(u0, a_hat, b_hat, mask, least, tol, backend: Backend) -> np.ndarray:
    """``u0`` projected onto each polygon relaxed by its least violation ``least`` plus the exact
    geometry's round-off (capped at ``tol``): the input nearest ``u0`` that breaks no row by more.

    Relaxing every row by the whole ``tol`` instead (what this replaced) let an input break its
    rows by up to ``tol`` where a polygon was empty by round-off only, as happens at ``d = r_s``
    to a pair whose split leaves a robot exactly the brake's bound (need_share in a dense crowd):
    repeated every step, those ``1e-6`` (unit rows) took the pair ``7e-8`` m inside ``r_s`` in 12
    steps. Robots whose relaxed polygon the geometry still finds empty (it can shrink to a point)
    get the ``tol`` relaxation."""
    relax = tol_relaxation(least, round_off_slack(u0, b_hat, mask), tol)
    u, found = backend.project(u0, a_hat, b_hat + relax[:, None], mask, 1.0)[:2]
    if not found.all():
        missed = ~found
        u[missed] = backend.project(u0[missed], a_hat[missed], b_hat[missed] + tol, mask[missed], 1.0)[0]
    return u


def _solve_exact(u0, rows: _UnitRows, tol, backend: Backend):
    """Flat ``(R, ...)`` exact solve: ``u, feasible, max_violation, n_active`` (``n_active`` None
    when the back end did not count it)."""
    n_robots = u0.shape[0]
    feasible = np.ones(n_robots, dtype=bool)
    least = np.zeros(n_robots)
    u, found, n_active = backend.project(u0, rows.a, rows.b, rows.mask, rows.scale)
    empty_idx = np.flatnonzero(~found)
    if empty_idx.size == 0:
        return u, feasible, least, n_active
    a_hat, b_hat, mask = rows.take(empty_idx)
    least[empty_idx] = np.maximum(backend.least_violation(a_hat, b_hat, mask), 0.0)
    near = least[empty_idx] <= tol
    within = empty_idx[near]
    if within.size:  # empty by at most tol: feasible, projected onto the polygon relaxed by what it needs
        a_w, b_w, mask_w = a_hat[near], b_hat[near], mask[near]
        u[within] = _project_relaxed(u0[within], a_w, b_w, mask_w, least[within], tol, backend)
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


def _fallback_inputs(policy: FallbackPolicy, failed, u0, rows: _UnitRows, brake, least, batch_shape, backend: Backend):
    """The inputs of the robots ``failed`` (flat indices), which have no solution, as ``policy``
    says, or :class:`InfeasibleQPError` naming them for ``"raise"``."""
    code = policy.code
    if code == FALLBACK_RAISE:
        robots = [tuple(int(i) for i in np.unravel_index(r, batch_shape)) for r in failed]
        raise infeasible_error(robots, least[failed], policy.tol)
    if code == FALLBACK_BRAKE:
        return brake[failed]
    if code == FALLBACK_NOMINAL:
        return u0[failed]
    return backend.relax(u0[failed], *rows.take(failed), policy.weight)


def check_solver(solver: object) -> str:
    """``solver`` if :func:`solve` takes it (:func:`solver_names`), else :class:`UnknownNameError`."""
    return check_choice("solver", solver, solver_names())


def check_fallback(on_infeasible: object) -> str:
    """``on_infeasible`` if it is one of :data:`FALLBACKS`, else :class:`UnknownNameError`."""
    return check_choice("on_infeasible", on_infeasible, FALLBACKS)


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
    compute: str | Backend = "auto",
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
    check_solver(solver)
    check_fallback(on_infeasible)
    backend = backends.resolve(compute)
    tol = check_tolerance(tol)
    if on_infeasible == "brake" and constraints.brake is None:
        raise InvalidArgumentError("on_infeasible='brake' needs constraints.brake (rows built from velocities)")

    n_rows_total = constraints.b.shape[-1]
    u0 = u_nominal.reshape(-1, 2)
    a = np.asarray(constraints.a, dtype=np.float64).reshape(-1, n_rows_total, 2)
    b = np.asarray(constraints.b, dtype=np.float64).reshape(-1, n_rows_total)
    mask = np.asarray(constraints.mask, dtype=bool).reshape(-1, n_rows_total)
    rows = _UnitRows(a, b, mask, constraints.row_norm)

    status = None
    if solver == "exact":
        u, feasible, least, n_active = _solve_exact(u0, rows, tol, backend)
    else:
        u, feasible, status = _solve_qpsolvers(u0, a, b, mask, solver, dict(solver_options or {}))
        n_active = None
        a_hat, b_hat, mask = rows.full()
        least = np.maximum(row_violation(u, a_hat, b_hat, mask).max(axis=-1, initial=-np.inf), 0.0)
        missing = np.flatnonzero(~feasible)
        least[missing] = np.maximum(backend.least_violation(a_hat[missing], b_hat[missing], mask[missing]), 0.0)
        least = np.where(np.isfinite(least), least, 0.0)

    failed = np.flatnonzero(~feasible)
    if failed.size:
        brake = constraints.brake
        brake = None if brake is None else np.broadcast_to(brake, u_nominal.shape).reshape(-1, 2)
        policy = FallbackPolicy(on_infeasible, tol, relax_weight, np.nan)
        u[failed] = _fallback_inputs(policy, failed, u0, rows, brake, least, batch_shape, backend)

    if n_active is None:
        n_active = _count_active(u, *rows.full())
    elif failed.size:
        n_active[failed] = _count_active(u[failed], *rows.take(failed))
    return QPResult.build(
        u.reshape(u_nominal.shape),
        feasible.reshape(batch_shape),
        least.reshape(batch_shape),
        mask.sum(axis=-1).reshape(batch_shape),
        n_active.reshape(batch_shape),
        on_infeasible,
        None if status is None else status.reshape(batch_shape),
    )
