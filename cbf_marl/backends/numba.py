"""The numba back end: the kernels of :mod:`cbf_marl._kernel_source`, compiled from the formulas.

:mod:`cbf_marl._compiled` writes and loads the compiled module; this class is the one place
that calls its kernels, each through :meth:`NumbaBackend._kernel` (serial, or parallel from
:data:`~cbf_marl._compiled.PARALLEL_MIN_WORK` pair evaluations). Results agree with
:class:`~cbf_marl.backends.numpy.NumpyBackend` bit for bit where the tests say so
(``tests/test_compiled.py``), to round-off elsewhere.
"""

from __future__ import annotations

import numpy as np

from cbf_marl import _compiled
from cbf_marl._compiled import GRID_MIN_AGENTS, grid
from cbf_marl._compiled import extent as extent_of
from cbf_marl._formulas import ENUMERATE_MAX_ROWS, held_stray
from cbf_marl.backends.base import Advanced, CentralizedStep, FallbackPolicy, FusedStep, OwnRows, WarmStart
from cbf_marl.backends.numpy import least_violation_lp
from cbf_marl.params import CBFParams
from cbf_marl.schemes import Scheme

_NO_NOISE = np.zeros((0, 0, 0, 2))
_NO_GRID = (np.zeros((0, 0), dtype=np.int64), np.zeros((0, 0), dtype=np.int64), np.zeros((0, 0, 2), dtype=np.int64), 1)
_NO_LIMITS = (np.zeros((0, 2)), np.zeros(0))
_NO_OWN = (np.zeros((0, 0, 0, 2)), np.zeros((0, 0, 0)), np.zeros((0, 0, 0), dtype=np.bool_))
_NO_WARM, _NO_COUNT = np.zeros((0, 0), dtype=np.int64), np.zeros(0, dtype=np.int64)
_NO_NEAR = (np.zeros((0, 0, 4)), np.zeros((0, 0), dtype=np.int64), np.zeros(0, dtype=np.int64))
NEAR_SLOTS = 16
"""Pairs ``j > i`` within the radius whose terms each robot keeps for the env margin on the grid
(about half its neighbours); a robot with more is done from scratch in the margin pass."""
QP_MAX_STEPS_PER_INPUT = 10
"""The centralized kernel gives up (leaving the env to the qpsolvers path) after this many
active-set steps per input dimension, plus 100."""


def _flat(*arrays: np.ndarray) -> list[np.ndarray]:
    """C-contiguous float64 ``(B, N, 2)`` copies (views where they already are)."""
    return [np.ascontiguousarray(x, dtype=np.float64).reshape(-1, *x.shape[-2:]) for x in arrays]


def _fused_margin(n_envs: int, n_agents: int, radius: float) -> bool:
    """Whether the shield kernel gives each env's lowest (10) in its own pass: up to
    :data:`~cbf_marl._compiled.BLOCK` robots (blocks of whole envs), and up to
    :data:`~cbf_marl._compiled.FUSED_MARGIN_MAX` with more than one env and no sensing radius
    (an env a block, (10) from the rows' pair terms). One env alone stays in blocks of ``BLOCK``
    robots, parallel. On the grid (a radius, :data:`~cbf_marl._compiled.GRID_MIN_AGENTS` robots
    and more, no noise) the kernel always gives it, from the pair terms each robot kept."""
    return n_agents <= _compiled.BLOCK or (
        n_agents <= _compiled.FUSED_MARGIN_MAX and n_envs > 1 and not np.isfinite(radius)
    )  # fmt: skip


class NumbaBackend:
    """Compiled kernels (the ``fast`` extra); see :class:`~cbf_marl.backends.base.Backend`."""

    name = "numba"

    @staticmethod
    def _kernel(name: str, work: int):
        return _compiled.pick(name, work)

    def dense_rows(self, positions, velocities, mask, scheme: Scheme, params: CBFParams):
        p, v = _flat(positions, velocities)
        a = np.empty((*mask.shape, 2))
        b = np.empty(mask.shape)
        coincident = np.empty(mask.shape, dtype=bool)
        self._kernel("dense_rows", mask.size)(
            p, v, np.ascontiguousarray(mask), scheme.code, *params.terms(), a, b, coincident,
        )  # fmt: skip
        return a, b, coincident

    def sensed_rows(self, p_rel, v_rel, v_self, mask, scheme: Scheme, params: CBFParams):
        n_cols = mask.shape[-1]
        shape = mask.shape
        a = np.empty((*shape, 2))
        b = np.empty(shape)
        flat_mask = np.ascontiguousarray(mask).reshape(-1, n_cols)
        self._kernel("sensed_rows", flat_mask.size)(
            np.ascontiguousarray(p_rel, dtype=np.float64).reshape(-1, n_cols, 2),
            np.ascontiguousarray(v_rel, dtype=np.float64).reshape(-1, n_cols, 2),
            np.ascontiguousarray(np.broadcast_to(v_self, (*shape[:-1], 2)), dtype=np.float64).reshape(-1, 2),
            flat_mask, scheme.code, *params.terms(), a.reshape(-1, n_cols, 2), b.reshape(-1, n_cols),
        )  # fmt: skip
        return a, b

    def project(self, u0, a, b, mask, scale):
        u = np.empty_like(u0)
        found = np.empty(u0.shape[0], dtype=bool)
        n_active = np.empty(u0.shape[0], dtype=np.int64)
        self._kernel("solve_rows", u0.shape[0] * mask.shape[1])(
            np.ascontiguousarray(a), np.ascontiguousarray(b), np.ascontiguousarray(mask), scale,
            np.ascontiguousarray(u0), u, found, n_active,
        )  # fmt: skip
        return u, found, n_active

    def least_violation(self, a_hat, b_hat, mask):
        """The ``least_violation`` kernel (enumeration, or constraint generation on it above
        :data:`~cbf_marl._formulas.ENUMERATE_MAX_ROWS` rows); the robots it leaves, HiGHS's."""
        out = np.full(a_hat.shape[0], -np.inf)
        if a_hat.shape[0] == 0:
            return out
        rows = min(mask.shape[1], ENUMERATE_MAX_ROWS)
        self._kernel("least_violation", a_hat.shape[0] * rows**3 // 6)(
            np.ascontiguousarray(a_hat), np.ascontiguousarray(b_hat), np.ascontiguousarray(mask), out
        )
        left = np.isnan(out)
        if left.any():
            out[left] = least_violation_lp(a_hat[left], b_hat[left], mask[left])
        return out

    def relax(self, u0, a_hat, b_hat, mask, weight):
        out = np.empty_like(u0)
        if u0.shape[0]:
            self._kernel("relax", u0.shape[0] * mask.shape[1] * 8)(
                np.ascontiguousarray(u0), np.ascontiguousarray(a_hat), np.ascontiguousarray(b_hat),
                np.ascontiguousarray(mask), float(weight), out,
            )  # fmt: skip
        return out

    def shield_step(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        p_noise: np.ndarray | None,
        v_noise: np.ndarray | None,
        u_nominal: np.ndarray,
        *,
        scheme: Scheme,
        params: CBFParams,
        radius: float | None,
        own_rows: OwnRows | None,
        shared_rows: tuple[np.ndarray, np.ndarray] | None,
        policy: FallbackPolicy,
    ) -> FusedStep:
        """The ``shield`` kernel. With a finite radius, no noise and at least
        :data:`~cbf_marl._compiled.GRID_MIN_AGENTS` robots, each robot looks up its candidates in
        a uniform grid of cell size ``radius``, and the env margin comes from a second pass over
        the pair terms each robot kept (:data:`NEAR_SLOTS`); without the grid it comes with the
        step where :func:`_fused_margin` says (a block holds whole envs). Robots without a solution
        are solved in the kernel as ``policy`` says, except the few whose least violation its
        constraint generation does not settle (HiGHS's), which are left ``empty``."""
        n_envs, n_agents = u_nominal.shape[:2]
        radius = np.inf if radius is None else float(radius)  # the kernel's "every robot"
        u = np.empty((n_envs, n_agents, 2))
        empty = np.empty((n_envs, n_agents), dtype=np.bool_)
        feasible = np.empty((n_envs, n_agents), dtype=np.bool_)
        least = np.empty((n_envs, n_agents))
        n_rows = np.empty((n_envs, n_agents), dtype=np.int64)
        n_active = np.empty((n_envs, n_agents), dtype=np.int64)
        margin = np.empty((n_envs, n_agents))
        brake_violation = np.empty((n_envs, n_agents))
        cells, candidates, near = _NO_GRID, n_agents, _NO_NEAR
        on_grid = np.isfinite(radius) and p_noise is None and n_agents >= GRID_MIN_AGENTS
        if on_grid:
            cells, candidates = grid(positions, radius), min(n_agents, 32)  # about the neighbours in 3 x 3 cells
            # the env margin from the pair terms the rows were built from, in a pass of its own
            n_robots = n_envs * n_agents
            near = (
                np.empty((n_robots, NEAR_SLOTS, 4)),
                np.empty((n_robots, NEAR_SLOTS), np.int64),
                np.empty(n_robots, np.int64),
            )
        env_margin = np.empty(n_envs if on_grid or _fused_margin(n_envs, n_agents, radius) else 0)
        self._kernel("shield", n_envs * n_agents * candidates)(
            np.ascontiguousarray(positions), np.ascontiguousarray(velocities),
            _NO_NOISE if p_noise is None else p_noise, _NO_NOISE if v_noise is None else v_noise,
            np.ascontiguousarray(u_nominal, dtype=np.float64), scheme.code, *params.terms(),
            float(radius), *(_NO_OWN if own_rows is None else map(np.ascontiguousarray, own_rows)),
            *(shared_rows or _NO_LIMITS), *cells,
            float(policy.tol), policy.code, float(policy.weight), float(policy.brake_gain),
            u, empty, feasible, least, n_rows, n_active, margin, env_margin, brake_violation, *near,
        )  # fmt: skip
        env_margin_out = env_margin if env_margin.size else None
        return FusedStep(u, empty, feasible, least, n_rows, n_active, margin, env_margin_out, brake_violation)

    def nearest_distance(self, positions):
        (flat,) = _flat(positions)
        n_envs, n_agents = flat.shape[:2]
        out = np.empty((n_envs, n_agents))
        if n_agents < GRID_MIN_AGENTS:
            self._kernel("nearest", n_envs * n_agents**2)(flat, out)
        else:  # a grid with about four robots per cell: exact (see the kernel), O(N) for a swarm
            extent = extent_of(flat)
            cell = 2.0 * max(float(np.sqrt(extent[0] * extent[1] / n_agents)), float(extent.max()) / n_agents, 1e-9)
            self._kernel("nearest_near", n_envs * n_agents * 40)(flat, cell, *grid(flat, cell), out)
        return out.reshape(positions.shape[:-1])

    def nearest_held(self, positions, velocities, inputs, new_positions, *, mass, dt):
        p, v, u, q = _flat(positions, velocities, inputs, new_positions)
        n_envs, n_agents = p.shape[:2]
        out = np.empty((n_envs, n_agents))
        extent = extent_of(q)
        spacing = 2.0 * max(float(np.sqrt(extent[0] * extent[1] / n_agents)), float(extent.max()) / n_agents, 1e-9)
        # how far each robot is from its end position within the step (backward from the end); the
        # few that stray more than a quarter of the spacing are checked by every robot, and check
        # every robot, so that one fast robot does not make the cells (or the scans) span the swarm
        stray = held_stray(v[..., 0], v[..., 1], u[..., 0], u[..., 1], mass, dt)
        is_fast = stray > 0.25 * spacing
        slow = float(np.max(stray, where=~is_fast, initial=0.0))
        n_fast = is_fast.sum(axis=1)
        most = int(n_fast.max(initial=0))
        # each env's fast robots first (a sort only on the steps that have any)
        fast = np.argsort(~is_fast, axis=1, kind="stable")[:, :most] if most else np.zeros((n_envs, 1), np.int64)
        cell = spacing + 2.0 * slow
        self._kernel("nearest_held_near", n_envs * n_agents * 40)(
            p, v, u, mass, dt, q, cell, np.ascontiguousarray(stray), slow, np.ascontiguousarray(fast), n_fast,
            *grid(q, cell), out,
        )  # fmt: skip
        return out.reshape(positions.shape[:-1])

    def held_closest(self, positions, velocities, inputs, env_idx, robot_idx, *, limit, mass, dt):
        p, v, u = _flat(positions, velocities, inputs)
        out = np.empty((env_idx.size, p.shape[1]))
        self._kernel("held_closest", env_idx.size * p.shape[1] * 20)(
            p, v, u, mass, dt, float(limit), env_idx.astype(np.int64), robot_idx.astype(np.int64), out
        )
        return out

    def centralized_margin(self, positions, velocities, inputs, params, radius):
        shape = positions.shape[:-2]
        flat = _flat(positions, velocities, inputs)
        n_envs, n_agents = flat[0].shape[:2]
        terms = params.terms()
        if radius is not None:
            per_robot = np.empty((n_envs, n_agents))
            kernel = self._kernel("centralized_margin_near", n_envs * n_agents * 40)
            kernel(*flat, *terms, float(radius), *grid(flat[0], float(radius)), per_robot)
            return per_robot.min(axis=-1).reshape(shape)
        out = np.empty(n_envs)
        self._kernel("centralized_margin", n_envs * n_agents**2 // 2 if n_envs > 1 else 0)(*flat, *terms, out)
        return out.reshape(shape)

    def centralized_qp(self, u_nominal, positions, velocities, params, radius, limit_rows, warm, env_margin=False):
        u0, p, v = _flat(u_nominal, positions, velocities)
        n_envs, n_agents = p.shape[:2]
        lim_a, lim_b = _NO_LIMITS if limit_rows is None else limit_rows
        u = np.empty_like(u0)
        code = np.empty(n_envs, dtype=np.int64)
        worst = np.empty(n_envs)
        margin = np.empty((n_envs, n_agents))
        n_rows = np.empty((n_envs, n_agents), dtype=np.int64)
        n_active = np.empty((n_envs, n_agents), dtype=np.int64)
        lowest = np.empty(n_envs if env_margin else 0)
        work = n_envs * n_agents * n_agents * 8 if n_envs > 1 else 0  # a dense pair set and its QP steps
        self._kernel("centralized_qp", work)(
            p, v, u0, *params.terms(), np.inf if radius is None else float(radius),
            np.ascontiguousarray(lim_a, dtype=np.float64), np.ascontiguousarray(lim_b, dtype=np.float64),
            QP_MAX_STEPS_PER_INPUT * 2 * n_agents + 100,
            *((_NO_WARM, _NO_COUNT) if warm is None else (warm.keys, warm.count)),
            u, code, worst, margin, n_rows, n_active, lowest,
        )  # fmt: skip
        return CentralizedStep(u, code == 0, worst, margin, n_rows, n_active, lowest if env_margin else None)

    def warm_start(self, n_envs, n_agents):
        return WarmStart(n_envs, n_agents)

    def obstacle_rows(self, positions, velocities, circles, segments, box, params, r_o):
        n_rows = len(circles) + len(segments) + (4 if len(box) else 0)
        shape = (*positions.shape[:-1], n_rows)
        a, b = np.empty((*shape, 2)), np.empty(shape)
        p, v = _flat(positions, velocities)
        t_c, t_gain, sampled, gamma, _, mass = params.terms()
        self._kernel("obstacle_rows", p.shape[0] * p.shape[1] * n_rows * 4)(
            p, v, circles, segments, box, t_c, t_gain, sampled, gamma, float(r_o), mass,
            a.reshape(p.shape[0], p.shape[1], n_rows, 2), b.reshape(p.shape[0], p.shape[1], n_rows),
        )  # fmt: skip
        return a, b

    def obstacle_held_nearest(self, positions, velocities, inputs, new_positions, mass, dt, circles, segments, box):
        p, v, u, q = _flat(positions, velocities, inputs, new_positions)
        out = np.empty(p.shape[:2])
        n_rows = len(circles) + len(segments) + (4 if len(box) else 0)
        self._kernel("obstacle_held_nearest", p.shape[0] * p.shape[1] * n_rows * 4)(
            p, v, u, float(mass), float(dt), q, circles, segments, box, out
        )
        return out.reshape(positions.shape[:-1])

    def obstacle_held(self, positions, velocities, inputs, mass, dt, circles, segments, box):
        n_rows = len(circles) + len(segments) + (4 if len(box) else 0)
        p, v, u = _flat(positions, velocities, inputs)
        out = np.empty((*p.shape[:2], n_rows))
        self._kernel("obstacle_held", p.shape[0] * p.shape[1] * n_rows * 20)(
            p, v, u, float(mass), float(dt), circles, segments, box, out
        )
        return out.reshape((*positions.shape[:-1], n_rows))

    def k_nearest(self, positions, k):
        n_envs, n_agents = positions.shape[:2]
        if n_agents < GRID_MIN_AGENTS:
            return None  # a sort of the (B, N, N) distances is as fast here
        extent = extent_of(positions)
        area = max(float(extent[0] * extent[1]), float(extent.max()) ** 2 / n_agents, 1e-18)
        cell = 2.0 * float(np.sqrt(area * (k + 1) / (np.pi * n_agents)))  # about 4 (k + 1) robots in reach
        out = np.empty((n_envs, n_agents, k), dtype=np.int64)
        self._kernel("k_nearest", n_envs * n_agents * 40)(positions, k, cell, *grid(positions, cell), out)
        return out

    def liveness_turn(self, positions, velocities, heading, env, robot, *, cutoff, radius, reach, r_s, move_speed):
        out = np.empty((env.size, 2))
        if env.size:
            p, v = _flat(positions, velocities)
            cells = grid(p, cutoff)
            n_envs, n_agents = p.shape[:2]
            # the robots in the grid's order (each env's, env by env): the kernel's visit
            slot = np.full(n_envs * n_agents, -1, dtype=np.int64)
            slot[env * n_agents + robot] = np.arange(env.size)
            visit = slot[(np.arange(n_envs)[:, None] * n_agents + cells[0]).reshape(-1)]
            self._kernel("liveness_turn", env.size * 32)(
                p, v, np.ascontiguousarray(heading, dtype=np.float64), np.ascontiguousarray(env, dtype=np.int64),
                np.ascontiguousarray(robot, dtype=np.int64), visit[visit >= 0], float(cutoff), float(radius),
                float(reach), float(r_s), float(move_speed), *cells, out,
            )  # fmt: skip
        return out

    def advance(self, positions, velocities, inputs, goals, *, mass, dt, goal_radius, success_speed):
        n_envs, n_agents = positions.shape[:2]
        new_p, new_v = np.empty_like(positions), np.empty_like(velocities)
        goal_distance = np.empty((n_envs, n_agents))
        success, finite = np.empty(n_envs, dtype=np.bool_), np.empty(n_envs, dtype=np.bool_)
        pairs = n_agents < GRID_MIN_AGENTS  # below it the nearest distances come with the step
        nearest = np.empty((n_envs, n_agents) if pairs else (0, 0))
        self._kernel("advance", n_envs * n_agents * (n_agents if pairs else 1))(
            *_flat(positions, velocities, inputs, goals), mass, dt, goal_radius, success_speed,
            new_p, new_v, goal_distance, nearest, success, finite,
        )  # fmt: skip
        return Advanced(new_p, new_v, goal_distance, success, finite, nearest if pairs else None)
