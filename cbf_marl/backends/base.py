"""The compute back-end protocol: what a shielded step asks of the arithmetic, array in, array out.

A back end runs the library's formulas (:mod:`cbf_marl._formulas`, :mod:`cbf_marl.schemes`) on
plain arrays. Everything above it (:mod:`cbf_marl.cbf`, :mod:`cbf_marl.qp`, the shield, the
engine) holds a back end object and calls its methods; none compares a ``compute=`` name.
Arrays are float64 numpy arrays with a leading env axis ``B`` unless said otherwise; ``params``
is a :class:`~cbf_marl.params.CBFParams` and ``scheme`` a :class:`~cbf_marl.schemes.Scheme`.

Two back ends ship: :class:`~cbf_marl.backends.numpy.NumpyBackend` (the reference, no compiled
code) and :class:`~cbf_marl.backends.numba.NumbaBackend` (the kernels of
:mod:`cbf_marl._kernel_source`, compiled from the same formulas). A new one (torch, say) is a
module with a class implementing :class:`Backend` and one entry in
:data:`cbf_marl.backends.BACKENDS`; docs/architecture.md has the recipe.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from cbf_marl._formulas import FALLBACK_BRAKE, FALLBACK_NOMINAL, FALLBACK_RAISE, FALLBACK_RELAX, empty_action
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.params import CBFParams
from cbf_marl.schemes import Scheme

FALLBACK_CODES: dict[str, int] = {
    "relax": FALLBACK_RELAX,
    "brake": FALLBACK_BRAKE,
    "nominal": FALLBACK_NOMINAL,
    "raise": FALLBACK_RAISE,
}
"""Each ``on_infeasible`` name and the code both back ends dispatch on (:func:`cbf_marl._formulas.empty_action`)."""


class FallbackPolicy(NamedTuple):
    """What a robot whose QP has no solution gets: the one policy every back end follows.

    A robot whose polygon is empty by its least worst violation ``least`` (unit rows) has a
    solution when ``least <= tol`` (the polygon relaxed by what it needs); otherwise it gets the
    ``on_infeasible`` input: ``"relax"`` (``|u - u_ref|^2 + weight sum max(0, a.u - b)^2``),
    ``"brake"`` (Theorem 2's ``-brake_gain v_i``), ``"nominal"`` (``u_ref``) or ``"raise"``
    (:class:`~cbf_marl.errors.InfeasibleQPError`). :meth:`action` is the decision,
    :func:`cbf_marl._formulas.empty_action`, which the compiled kernel calls too.

    Attributes:
        on_infeasible: one of :data:`FALLBACK_CODES`.
        tol: the no-solution threshold (>= 0).
        weight: the relax fallback's penalty weight.
        brake_gain: ``CBFParams.brake_gain`` of the rows (the brake input is ``-brake_gain v_i``).
    """

    on_infeasible: str
    tol: float
    weight: float
    brake_gain: float

    @property
    def code(self) -> int:
        """The fallback's code (:data:`FALLBACK_CODES`)."""
        return FALLBACK_CODES[self.on_infeasible]

    def action(self, least: np.ndarray) -> np.ndarray:
        """Per robot: :data:`~cbf_marl._formulas.WITHIN_TOL` (a solution) or the fallback's code."""
        return empty_action(least, self.tol, self.code)


class OwnRows(NamedTuple):
    """Rows that depend on each robot's own state (the state sources of :mod:`cbf_marl.sources`),
    scaled to unit normals: ``a (B, N, K, 2) . u_i <= b (B, N, K)`` where ``mask (B, N, K)``."""

    a: np.ndarray
    b: np.ndarray
    mask: np.ndarray


class FusedStep(NamedTuple):
    """What :meth:`Backend.shield_step` returns for every robot of every env.

    Attributes:
        u: ``(B, N, 2)`` each robot's QP solution, or its fallback's input where it has none
            (not set where ``empty``).
        empty: ``(B, N)`` bool, the robot's polygon is empty and the back end left it to the
            caller (a least violation its constraint generation does not settle: HiGHS's).
        feasible: ``(B, N)`` bool, a solution within ``tol`` (False where ``empty``).
        least: ``(B, N)`` the least worst violation of the unit rows (0 where the polygon is
            not empty; not set where ``empty``).
        n_rows: ``(B, N)`` rows of each robot (pair rows within the radius, own rows, shared rows).
        n_active: ``(B, N)`` rows active at ``u`` (within :data:`cbf_marl._formulas.ACTIVE`).
        margin: ``(B, N)`` ``min_k (b_k - a_k . u)`` in the rows' own units (``inf`` with none).
        env_margin: ``(B,)`` each env's lowest (10) with ``u`` on the true state (pairs within
            the radius), or None when the back end did not compute it with the step.
        brake_violation: ``(B, N)`` the worst violation of each robot's unit rows by the brake
            input ``-brake_gain v_i`` (Theorem 2's certificate; ``-inf`` with no rows), or None.
    """

    u: np.ndarray
    empty: np.ndarray
    feasible: np.ndarray
    least: np.ndarray
    n_rows: np.ndarray
    n_active: np.ndarray
    margin: np.ndarray
    env_margin: np.ndarray | None
    brake_violation: np.ndarray | None = None


class Advanced(NamedTuple):
    """What :meth:`Backend.advance` returns: one step of the double integrator (1).

    Attributes:
        positions, velocities: ``(B, N, 2)`` the state after the step.
        goal_distance: ``(B, N)`` each robot's distance to its goal after the step.
        success: ``(B,)`` every robot within ``goal_radius`` of its goal and not faster than
            ``success_speed``.
        finite: ``(B,)`` the new state is finite.
        nearest: ``(B, N)`` each robot's closest approach to any other robot over the step
            (the exact minimum between the samples, :meth:`Backend.nearest_held`), or None when
            the back end left it to :meth:`Backend.nearest_held`.
    """

    positions: np.ndarray
    velocities: np.ndarray
    goal_distance: np.ndarray
    success: np.ndarray
    finite: np.ndarray
    nearest: np.ndarray | None


class CentralizedStep(NamedTuple):
    """What :meth:`Backend.centralized_qp` returns for every env.

    Attributes:
        u: ``(B, N, 2)`` the solution where ``certified``.
        certified: ``(B,)`` bool, ``u`` is the QP's solution to round-off (the KKT conditions hold
            to :data:`cbf_marl.centralized.POLISH_TOL`); the caller solves the others another way.
        max_violation: ``(B,)`` largest unit-scaled row violation at ``u`` (0 if none).
        margin: ``(B, N)`` each robot's lowest (10) over its pairs at ``u`` (``+inf`` with none).
        n_rows: ``(B, N)`` pairs each robot is in. n_active: ``(B, N)`` of those, active at ``u``.
        env_margin: ``(B,)`` each env's lowest (10) at ``u`` over the pairs within the radius
            (``-inf`` for coincident robots), or None where not asked for.
    """

    u: np.ndarray
    certified: np.ndarray
    max_violation: np.ndarray
    margin: np.ndarray
    n_rows: np.ndarray
    n_active: np.ndarray
    env_margin: np.ndarray | None = None


class WarmStart:
    """Each env's active rows of its last centralized QP, where ``solver="exact"`` starts the next.

    Speed only: from any start the compiled method ends at the QP's unique optimum, certified by
    the KKT conditions; a start from the previous step's active rows (which change little from
    step to step) saves most of its active-set steps. Kept by
    :class:`~cbf_marl.shield.ShieldedEngine` and forgotten for an env when it resets, so an
    episode does not depend on the one before (its round-off included).

    Attributes:
        keys: ``(B, 2N + 1)`` int64 row keys (pair (i, j): ``i N + j``; robot i's k-th limit row:
            ``N^2 + i K + k``). count: ``(B,)`` how many of each env's are set.
    """

    def __init__(self, n_envs: int, n_agents: int):
        self.keys = np.zeros((n_envs, 2 * n_agents + 1), dtype=np.int64)
        self.count = np.zeros(n_envs, dtype=np.int64)

    def forget(self, envs: np.ndarray | None = None) -> None:
        """Start the given envs (None: all) from no active rows."""
        self.count[slice(None) if envs is None else envs] = 0

    def take(self, envs: np.ndarray) -> WarmStart:
        """A copy for the envs ``envs`` (give it back with :meth:`put`)."""
        sub = WarmStart(0, 0)
        sub.keys, sub.count = self.keys[envs], self.count[envs]
        return sub

    def put(self, envs: np.ndarray, sub: WarmStart) -> None:
        self.keys[envs], self.count[envs] = sub.keys, sub.count

    def check(self, n_envs: int, n_agents: int) -> None:
        """Raise :class:`~cbf_marl.errors.InvalidArgumentError` unless made for ``n_envs`` envs
        of ``n_agents`` robots."""
        if self.keys.shape != (n_envs, 2 * n_agents + 1):
            raise InvalidArgumentError(
                f"warm: a warm start for {n_envs} envs of {n_agents} robots, got keys of shape {self.keys.shape}"
            )


@runtime_checkable
class Backend(Protocol):
    """The arithmetic a shielded step needs. Every method takes and returns numpy arrays.

    Attributes:
        name: the ``compute=`` name this back end answers to (``"numpy"``, ``"numba"``, ...).
    """

    name: str

    def dense_rows(
        self, positions: np.ndarray, velocities: np.ndarray, mask: np.ndarray, scheme: Scheme, params: CBFParams
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows of ``scheme`` from the true state ``(B, N, 2)`` where ``mask (B, N, N)``:
        ``a (B, N, N, 2)`` (``2 (T_c / m) n``), ``b (B, N, N)`` (zero where masked) and
        ``coincident (B, N, N)`` bool, masked pairs closer than :data:`~cbf_marl._formulas.COINCIDENT`."""
        ...

    def sensed_rows(
        self, p_rel: np.ndarray, v_rel: np.ndarray, v_self: np.ndarray, mask: np.ndarray, scheme: Scheme,
        params: CBFParams,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Rows of ``scheme`` from what each robot senses: relative states ``(..., N, M, 2)`` of
        its candidates, its own velocity ``(..., N, 2)``, ``mask (..., N, M)`` (no coincident pair
        where it holds): ``a (..., N, M, 2)``, ``b (..., N, M)``, zero where masked
        (:func:`cbf_marl.backends.numpy.scheme_rows`)."""
        ...

    def project(
        self, u0: np.ndarray, a: np.ndarray, b: np.ndarray, mask: np.ndarray, scale: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Each robot's exact projection of ``u0 (R, 2)`` onto ``{a . u <= b}`` (rows
        ``(R, M, 2)``, ``(R, M)``, ``mask (R, M)``, each applying row of norm ``scale``):
        ``(u (R, 2), found (R,), n_active (R,) or None)``; ``found`` False: the polygon is empty."""
        ...

    def least_violation(self, a_hat: np.ndarray, b_hat: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``(R,)`` exact ``min_u max_k (a_k . u - b_k)`` of unit rows (``-inf``: unbounded)."""
        ...

    def relax(
        self, u0: np.ndarray, a_hat: np.ndarray, b_hat: np.ndarray, mask: np.ndarray, weight: float
    ) -> np.ndarray:
        """``(R, 2)`` each robot's minimiser of ``|u - u0|^2 + weight sum_k max(0, a_k . u - b_k)^2``
        over unit rows ``(R, M, 2)``, ``(R, M)``, ``mask (R, M)``: the relax fallback
        (:func:`cbf_marl.backends.numpy.relax_damped_newton`)."""
        ...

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
    ) -> FusedStep | None:
        """Every robot's rows and QP in one pass: the pair rows of ``scheme`` from the state
        ``(B, N, 2)`` with sensing noise ``(B, N, N, 2)`` (or None) within a sensing ``radius``
        (None: every robot, as in every method here), then ``own_rows`` (:class:`OwnRows`, or None), then the unit rows
        every robot shares ``(a (K, 2), b (K,))`` (or None); robots without a solution as
        ``policy`` says (:class:`FallbackPolicy`; ``"raise"``: ``u`` is ``u_nominal`` and the
        caller raises) or left to the caller (``empty``). None if this back end has no fused
        step (the caller then builds the rows and calls :meth:`project`)."""
        ...

    def nearest_distance(self, positions: np.ndarray) -> np.ndarray:
        """``(B, N)`` each robot's distance to its nearest other robot, from ``(B, N, 2)``."""
        ...

    def nearest_held(
        self, positions: np.ndarray, velocities: np.ndarray, inputs: np.ndarray, new_positions: np.ndarray,
        *, mass: float, dt: float,
    ) -> np.ndarray:  # fmt: skip
        """``(B, N)`` each robot's closest approach to any other robot over a step ``dt`` from
        ``(positions, velocities)`` with ``inputs`` held (ending at ``new_positions``): the exact
        minimum between the samples (:func:`cbf_marl._formulas.held_squared_minimum`)."""
        ...

    def held_closest(
        self, positions: np.ndarray, velocities: np.ndarray, inputs: np.ndarray,
        env_idx: np.ndarray, robot_idx: np.ndarray, *, limit: float, mass: float, dt: float,
    ) -> np.ndarray:  # fmt: skip
        """``(K, N)`` the closest approach over a step ``dt`` (``inputs`` held) of robot
        ``robot_idx[k]`` of env ``env_idx[k]`` to every robot of its env, exact
        (:func:`cbf_marl._formulas.held_squared_minimum`) where the chord bound
        (:func:`~cbf_marl._formulas.held_lower_bound`) allows it below ``limit``, else ``inf``
        (and ``inf`` for the robot itself): what the collision count needs."""
        ...

    def centralized_margin(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        inputs: np.ndarray,
        params: CBFParams,
        radius: float | None,
    ) -> np.ndarray:
        """``(B,)`` each env's lowest (10) over its pairs (within ``radius``; None: every pair)
        with the applied ``inputs``; ``+inf`` where no pair counts."""
        ...

    def centralized_qp(
        self,
        u_nominal: np.ndarray,
        positions: np.ndarray,
        velocities: np.ndarray,
        params: CBFParams,
        radius: float | None,
        limit_rows: tuple[np.ndarray, np.ndarray] | None,
        warm: WarmStart | None,
        env_margin: bool = False,
    ) -> CentralizedStep | None:
        """The centralized QP (:mod:`cbf_marl.centralized`) of every env, from ``(B, N, 2)``
        inputs and true state, pair rows within ``radius`` (None: every pair) and unit
        ``limit_rows``, starting from (and updating) ``warm``, with each env's lowest (10) at its
        solution when ``env_margin``; None if this back end leaves it to the qpsolvers path."""
        ...

    def warm_start(self, n_envs: int, n_agents: int) -> WarmStart:
        """A fresh start for :meth:`centralized_qp` of ``n_envs`` envs of ``n_agents`` robots: an
        object of the back end's own (opaque above it) with ``forget(envs)``, ``take(envs)``,
        ``put(envs, sub)`` and ``check(n_envs, n_agents)``, as :class:`WarmStart`."""
        ...

    def obstacle_rows(
        self, positions: np.ndarray, velocities: np.ndarray, circles: np.ndarray, segments: np.ndarray,
        box: np.ndarray, params: CBFParams, r_o: float,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Every robot's unit row for every static obstacle (discs ``(K, 3)``, segments ``(L, 4)``,
        the walls of ``box`` ``(4,)`` or ``(0,)``) from the state ``(B, N, 2)``: ``a (B, N, R, 2)``,
        ``b (B, N, R)`` (:func:`cbf_marl.backends.numpy.obstacle_rows`)."""
        ...

    def obstacle_held(
        self, positions: np.ndarray, velocities: np.ndarray, inputs: np.ndarray, mass: float, dt: float,
        circles: np.ndarray, segments: np.ndarray, box: np.ndarray,
    ) -> np.ndarray:  # fmt: skip
        """``(B, N, R)`` each robot's exact closest approach to each obstacle over a step ``dt``
        with ``inputs`` held (:func:`cbf_marl.backends.numpy.obstacle_held`)."""
        ...

    def obstacle_held_nearest(
        self, positions: np.ndarray, velocities: np.ndarray, inputs: np.ndarray, new_positions: np.ndarray,
        mass: float, dt: float, circles: np.ndarray, segments: np.ndarray, box: np.ndarray,
    ) -> np.ndarray:  # fmt: skip
        """``(B, N)`` the minimum over the obstacles of :meth:`obstacle_held` (the step ends at
        ``new_positions``; a back end may skip obstacles that cannot hold it)."""
        ...

    def k_nearest(self, positions: np.ndarray, k: int) -> np.ndarray | None:
        """``(B, N, k)`` indices of each robot's ``k`` nearest others on the true state, nearest
        first, ties by index; None if this back end leaves it to a sort of the sensed distances."""
        ...

    def liveness_turn(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        heading: np.ndarray,
        env: np.ndarray,
        robot: np.ndarray,
        *,
        cutoff: float,
        radius: float,
        reach: float,
        r_s: float,
        move_speed: float,
    ) -> np.ndarray | None:
        """``(R, 2)`` the right-hand rule's turn of robots ``(env[r], robot[r])`` with unit
        ``heading (R, 2)``: ``sum_j turn_gain(n_ij, heading, w(d_ij), blocks_ij) R n_ij`` over the
        others within ``cutoff`` (and ``radius``) on the true state (:mod:`cbf_marl.liveness`;
        ``move_speed`` 0: every neighbour blocks fully); None if this back end leaves it to the
        numpy rule over :func:`cbf_marl.liveness.near_candidates`."""
        ...

    def advance(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        inputs: np.ndarray,
        goals: np.ndarray,
        *,
        mass: float,
        dt: float,
        goal_radius: float,
        success_speed: float,
    ) -> Advanced:
        """One step ``dt`` of every robot with ``inputs`` held (the double integrator (1))."""
        ...
