"""The CBF safety layer on the batched engine: sense, build rows, solve every QP, step.

:class:`CBFShield` maps what the robots sense and the policy's actions (``u_nom``) to safe
inputs for every robot of every env at once. :class:`ShieldedEngine` couples it to a
:class:`~cbf_marl.envs.RendezvousEngine` and keeps episode statistics. The PettingZoo
:class:`~cbf_marl.wrappers.SafetyFilter` and the SB3 adapter are thin views of these.
"""

from __future__ import annotations

import numpy as np

from cbf_marl import _kernels, cbf, qp
from cbf_marl._validation import check_choice
from cbf_marl.cbf import SCHEMES, Constraints
from cbf_marl.envs.engine import RendezvousEngine, Sensed, StepResult
from cbf_marl.errors import InfeasibleQPError, InvalidArgumentError, UnknownNameError
from cbf_marl.params import CBFParams, check_positive

_GRID_MIN_AGENTS = 64  # with a sensing radius, a neighbour grid pays off from about this many robots
FILTER_SCHEMES: tuple[str, ...] = ("none", *SCHEMES)
"""Schemes of the filter; ``"none"`` passes actions through but still measures."""


def input_limit_rows(u_max: float, sides: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``a_k . u <= b_k`` of the regular ``sides``-gon inscribed in ``|u| <= u_max``.

    Its vertices lie on the circle, so every input it admits has ``|u| <= u_max``, and it
    admits every input with ``|u| <= u_max cos(pi / sides)``. Returns ``a (sides, 2)``, ``b (sides,)``.
    """
    angle = 2.0 * np.pi * np.arange(sides) / sides
    a = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    return a, np.full(sides, u_max * np.cos(np.pi / sides))


class ShieldOutput:
    """One filtered step for every robot of every env.

    Attributes:
        u: ``(B, N, 2)`` inputs to apply.
        u_nominal: ``(B, N, 2)`` the policy's actions.
        result: the :class:`~cbf_marl.qp.QPResult` (feasibility, violation, status, ...).
        margin: ``(B, N)`` decentralized margin ``min_j (b_ij - a_ij . u_i)`` with the applied
            input (``+inf`` for a robot with no rows).
        correction: ``(B, N)`` ``|u - u_nom|``.
        fallback_used: ``(B, N)`` bool, robots whose input came from ``on_infeasible``.
        constraints: the rows the robots used (including input-limit rows); built on first
            use when the compiled path did not need them.
    """

    def __init__(self, u, u_nominal, result, margin, fallback_used, constraints=None, build=None):
        self.u = u
        self.u_nominal = u_nominal
        self.result = result
        self.margin = margin
        self.correction = np.linalg.norm(u - u_nominal, axis=-1)
        self.fallback_used = fallback_used
        self._constraints = constraints
        self._build = build

    @property
    def constraints(self) -> Constraints:
        if self._constraints is None:
            self._constraints = self._build()
        return self._constraints


class CBFShield:
    """Every robot's decentralized CBF QP, batched over robots and envs.

    Args:
        scheme: ``"asymmetric"`` (42, default), ``"symmetric"`` (17), ``"speed_ratio"``
            (44)-(45) or ``"none"`` (actions pass unchanged; rows of ``measure_scheme`` are
            still built, solved and reported, for baselines).
        params: CBF parameters.
        solver: ``"exact"`` or a qpsolvers back end (see :func:`cbf_marl.qp.solve`).
        tol: no-solution threshold.
        on_infeasible: ``"relax"``, ``"brake"``, ``"nominal"`` or ``"raise"``.
        neighbors: None (every robot, as the paper), a sensing radius (m, on sensed distances)
            or a bool mask ``(B, N, N)``.
        u_max: input limit ``|u_i| <= u_max`` as extra rows (a 16-gon inscribed in the disc,
            see :func:`input_limit_rows`); with it no scheme is guaranteed feasible.
        measure_scheme: the rows reported under ``scheme="none"``.
        backend: ``"auto"`` (compiled kernels when numba is installed and the configuration
            allows: solver ``"exact"``, ``neighbors`` None or a radius, scheme not ``"none"``),
            ``"numpy"`` (the reference implementation) or ``"numba"``.
    """

    def __init__(
        self,
        scheme: str = "asymmetric",
        params: CBFParams | None = None,
        *,
        solver: str = "exact",
        tol: float = 1e-6,
        on_infeasible: str = "relax",
        neighbors: float | np.ndarray | None = None,
        u_max: float | None = None,
        measure_scheme: str = "asymmetric",
        backend: str = "auto",
    ):
        self.scheme = check_choice("scheme", scheme, FILTER_SCHEMES)
        self.measure_scheme = check_choice("measure_scheme", measure_scheme, SCHEMES)
        if not isinstance(params, CBFParams):
            raise InvalidArgumentError(f"params must be a CBFParams, got {type(params).__name__}")
        self.params = params
        if solver not in qp.solver_names():
            raise UnknownNameError(f"solver must be one of {', '.join(map(repr, qp.solver_names()))}; got {solver!r}")
        self.solver = solver
        self.tol = float(tol)
        self.on_infeasible = check_choice("on_infeasible", on_infeasible, qp.FALLBACKS)
        if neighbors is not None and not isinstance(neighbors, np.ndarray):
            check_positive("neighbors (sensing radius)", neighbors)
        self.neighbors = neighbors
        self.u_max = None if u_max is None else check_positive("u_max", u_max)
        self._limit_rows = None if self.u_max is None else input_limit_rows(self.u_max)
        self.backend = check_choice("backend", backend, ("auto", "numpy", "numba"))
        compiled_ok = solver == "exact" and self.scheme != "none" and not isinstance(neighbors, np.ndarray)
        if backend == "numba" and not (_kernels.HAVE_NUMBA and compiled_ok):
            raise InvalidArgumentError(
                "backend='numba' needs numba installed (pip install cbf-marl[fast]), solver='exact', a scheme "
                f"other than 'none' and neighbors None or a radius; got numba={_kernels.HAVE_NUMBA}, "
                f"solver={solver!r}, scheme={scheme!r}, neighbors={type(neighbors).__name__}"
            )
        self.compiled = backend != "numpy" and _kernels.HAVE_NUMBA and compiled_ok

    @property
    def row_scheme(self) -> str:
        """The scheme whose rows are built (``measure_scheme`` when ``scheme="none"``)."""
        return self.measure_scheme if self.scheme == "none" else self.scheme

    def constraints(self, sensed: Sensed) -> Constraints:
        """Every robot's rows from what it senses, plus input-limit rows."""
        n_agents = sensed.v_self.shape[-2]
        eye = np.eye(n_agents, dtype=bool)
        if self.neighbors is None:
            mask = np.broadcast_to(~eye, sensed.p_rel.shape[:-1])
        elif isinstance(self.neighbors, np.ndarray):
            mask = np.broadcast_to(self.neighbors, sensed.p_rel.shape[:-1]) & ~eye
        else:
            dist2 = np.einsum("...k,...k->...", sensed.p_rel, sensed.p_rel)
            mask = (dist2 <= self.neighbors**2) & ~eye
        rows = cbf.rows(
            sensed.p_rel,
            sensed.v_rel,
            sensed.v_self,
            mask,
            scheme=self.row_scheme,
            params=self.params,
            on_coincident="fixed",
        )
        if self._limit_rows is not None:
            rows = rows.append(*self._limit_rows)
        return rows

    def __call__(self, sensed: Sensed, u_nominal: np.ndarray) -> ShieldOutput:
        """Filter ``u_nominal (B, N, 2)`` given ``sensed``."""
        if self.compiled:
            return self._call_compiled(sensed, u_nominal)
        rows = self.constraints(sensed)
        result = qp.solve(u_nominal, rows, solver=self.solver, tol=self.tol, on_infeasible=self.on_infeasible)
        u = u_nominal if self.scheme == "none" else result.u
        fallback_used = np.zeros(result.feasible.shape, dtype=bool) if self.scheme == "none" else ~result.feasible
        return ShieldOutput(u, u_nominal, result, _margin(rows, u), fallback_used, constraints=rows)

    def _call_compiled(self, sensed: Sensed, u_nominal: np.ndarray) -> ShieldOutput:
        """The fused kernel for every robot; robots with an empty polygon go through numpy."""
        n_envs, n_agents = u_nominal.shape[:2]
        p = self.params
        none = np.zeros((0, 0, 0, 2))
        lim_a, lim_b = self._limit_rows if self._limit_rows is not None else (np.zeros((0, 2)), np.zeros(0))
        u = np.empty((n_envs, n_agents, 2))
        empty = np.empty((n_envs, n_agents), dtype=np.bool_)
        n_rows = np.empty((n_envs, n_agents), dtype=np.int64)
        n_active = np.empty((n_envs, n_agents), dtype=np.int64)
        margin = np.empty((n_envs, n_agents))
        radius = np.inf if self.neighbors is None else float(self.neighbors)
        no_grid = np.zeros((0, 0), dtype=np.int64)
        order, keys, cells, n_y = no_grid, no_grid, np.zeros((0, 0, 2), dtype=np.int64), 1
        if np.isfinite(radius) and sensed.p_noise is None and n_agents >= _GRID_MIN_AGENTS:
            order, keys, cells, n_y = _kernels.grid(sensed.positions, radius)
        _kernels.shield_kernel(
            np.ascontiguousarray(sensed.positions), np.ascontiguousarray(sensed.velocities),
            none if sensed.p_noise is None else sensed.p_noise, none if sensed.v_noise is None else sensed.v_noise,
            np.ascontiguousarray(u_nominal, dtype=np.float64), _kernels.SCHEME_CODES[self.scheme], p.t_c, p.gamma,
            p.r_s, p.mass, radius, lim_a, lim_b, order, keys, cells, n_y, u, empty, n_rows, n_active, margin,
        )  # fmt: skip
        feasible = np.ones((n_envs, n_agents), dtype=bool)
        max_violation = np.zeros((n_envs, n_agents))
        status = np.zeros((n_envs, n_agents), dtype=np.int8)
        fallback, n_fallback = None, 0
        env_idx, robot_idx = np.nonzero(empty)
        if env_idx.size:  # empty polygons: exact least violation and fallback in numpy
            rows = self._subset_rows(sensed, env_idx, robot_idx)
            try:
                sub = qp.solve(
                    u_nominal[env_idx, robot_idx], rows, solver="exact", tol=self.tol, on_infeasible=self.on_infeasible
                )
            except InfeasibleQPError as error:
                robots: list[tuple[int, ...]] = [(int(env_idx[r]), int(robot_idx[r])) for (r,) in error.robots]
                raise InfeasibleQPError(
                    f"no input satisfies the CBF rows of {len(robots)} robot(s) (env, robot): {robots[:10]}", robots
                ) from error
            u[env_idx, robot_idx] = sub.u
            feasible[env_idx, robot_idx] = sub.feasible
            max_violation[env_idx, robot_idx] = sub.max_violation
            n_active[env_idx, robot_idx] = sub.n_active
            status[env_idx, robot_idx] = sub.status
            margin[env_idx, robot_idx] = _margin(rows, sub.u)
            fallback, n_fallback = sub.fallback, sub.n_fallback
        result = qp.QPResult(
            u=u,
            feasible=feasible,
            max_violation=max_violation,
            n_rows=n_rows,
            n_active=n_active,
            status=status,
            fallback=fallback,
            n_fallback=n_fallback,
        )
        return ShieldOutput(u, u_nominal, result, margin, ~feasible, build=lambda: self.constraints(sensed))

    def _subset_rows(self, sensed: Sensed, env_idx: np.ndarray, robot_idx: np.ndarray) -> Constraints:
        """Rows of the robots ``(env_idx[r], robot_idx[r])`` only, ``(R, N)`` candidates each."""
        positions, velocities = sensed.positions[env_idx], sensed.velocities[env_idx]
        p_rel = positions - positions[np.arange(env_idx.size), robot_idx][:, None]
        v_self = velocities[np.arange(env_idx.size), robot_idx]
        v_rel = velocities - v_self[:, None]
        if sensed.p_noise is not None:
            p_rel = p_rel + sensed.p_noise[env_idx, robot_idx]
            v_rel = v_rel + sensed.v_noise[env_idx, robot_idx]
        mask = np.ones(p_rel.shape[:-1], dtype=bool)
        mask[np.arange(env_idx.size), robot_idx] = False
        if self.neighbors is not None:
            mask &= np.einsum("rmk,rmk->rm", p_rel, p_rel) <= float(self.neighbors) ** 2
        rows = cbf.rows(
            p_rel,
            v_rel,
            v_self,
            mask,
            scheme=self.row_scheme,
            params=self.params,
            on_coincident="fixed",
            self_index=robot_idx,
        )
        if self._limit_rows is not None:
            rows = rows.append(*self._limit_rows)
        return rows


def _margin(rows: Constraints, u: np.ndarray) -> np.ndarray:
    """``min_j (b_j - a_j . u)`` over each robot's rows (``+inf`` with none)."""
    slack = np.where(rows.mask, rows.b - np.einsum("...mk,...k->...m", rows.a, u), np.inf)
    return slack.min(axis=-1, initial=np.inf)


def centralized_margin(positions: np.ndarray, velocities: np.ndarray, inputs: np.ndarray, params: CBFParams):
    """``(B,)`` :func:`cbf_marl.cbf.centralized_margin`, compiled when numba is installed."""
    if not _kernels.HAVE_NUMBA:
        return cbf.centralized_margin(positions, velocities, inputs, params)
    out = np.empty(positions.shape[0])
    kernel = _kernels.centralized_margin_kernel if positions.shape[0] >= 8 else _kernels.centralized_margin_by_robot
    kernel(
        np.ascontiguousarray(positions),
        np.ascontiguousarray(velocities),
        np.ascontiguousarray(inputs),
        params.t_c,
        params.gamma,
        params.r_s,
        params.mass,
        out,
    )
    return out


class ShieldStats:
    """Per-episode totals of a shielded batch, reset with the envs.

    Attributes (``B`` envs, ``N`` robots):
        no_solution_steps: ``(B, N)`` steps each robot's QP had no solution.
        first_no_solution_step: ``(B, N)`` first such step (0-based), -1 if none yet.
        fallback_count: ``(B,)`` robot-steps whose input came from ``on_infeasible``.
        min_centralized_margin: ``(B,)`` lowest (10) over pairs and steps, applied inputs.
        min_distance: ``(B,)`` closest approach of any two robots, m.
        steps: ``(B,)`` steps so far.
    """

    def __init__(self, n_envs: int, n_agents: int):
        self.no_solution_steps = np.zeros((n_envs, n_agents), dtype=np.int64)
        self.first_no_solution_step = np.full((n_envs, n_agents), -1, dtype=np.int64)
        self.fallback_count = np.zeros(n_envs, dtype=np.int64)
        self.min_centralized_margin = np.full(n_envs, np.inf)
        self.min_distance = np.full(n_envs, np.inf)
        self.steps = np.zeros(n_envs, dtype=np.int64)

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        ids = slice(None) if env_ids is None else env_ids
        self.no_solution_steps[ids] = 0
        self.first_no_solution_step[ids] = -1
        self.fallback_count[ids] = 0
        self.min_centralized_margin[ids] = np.inf
        self.min_distance[ids] = np.inf
        self.steps[ids] = 0

    def update(self, out: ShieldOutput, centralized: np.ndarray, nearest: np.ndarray) -> None:
        infeasible = ~out.result.feasible
        first = infeasible & (self.first_no_solution_step < 0)
        self.first_no_solution_step[first] = np.broadcast_to(self.steps[:, None], first.shape)[first]
        self.no_solution_steps += infeasible
        self.fallback_count += out.fallback_used.sum(axis=-1)
        self.min_centralized_margin = np.minimum(self.min_centralized_margin, centralized)
        self.min_distance = np.minimum(self.min_distance, nearest.min(axis=-1))
        self.steps += 1


class ShieldedEngine:
    """A :class:`RendezvousEngine` whose every step goes through a :class:`CBFShield`.

    ``step(u_nominal)`` senses, filters, records the centralized margin (10) of the applied
    inputs on the true state (the paper's Figs. 5-7), steps the engine and updates
    :class:`ShieldStats`.
    """

    def __init__(self, engine: RendezvousEngine, shield: CBFShield):
        self.engine = engine
        self.shield = shield
        self.stats = ShieldStats(engine.n_envs, engine.n_agents)
        self.last: ShieldOutput | None = None
        self.last_centralized: np.ndarray | None = None

    def reset(self, seeds=None, env_ids=None, **state) -> None:
        self.engine.reset(seeds, env_ids, **state)
        self.stats.reset(None if env_ids is None else np.asarray(env_ids, dtype=np.intp))

    def filter(self, u_nominal: np.ndarray) -> tuple[ShieldOutput, np.ndarray]:
        """Filter without stepping: ``(output, centralized margin (B,))``."""
        u_nominal = self.engine.check_inputs(u_nominal)
        out = self.shield(self.engine.sense(), u_nominal)
        return out, centralized_margin(self.engine.positions, self.engine.velocities, out.u, self.shield.params)

    def step(self, u_nominal: np.ndarray) -> tuple[StepResult, ShieldOutput]:
        out, centralized = self.filter(u_nominal)
        result = self.engine.step(out.u)
        self.stats.update(out, centralized, result.nearest_distance)
        self.last, self.last_centralized = out, centralized
        return result, out
