"""Pairwise ECBF terms and each robot's decentralized constraint rows.

Everything here is a pure function on arrays with any leading batch axes. Conventions:

* ``positions``, ``velocities``: ``(..., N, 2)`` float arrays, m and m/s.
* Relative quantities of robot ``i`` with respect to neighbour ``j`` are ``p_ij = p_j - p_i``
  and ``v_ij = v_j - v_i``; pairwise arrays are ``(..., N, M, 2)`` with row ``i`` for robot ``i``
  and column for its ``M`` candidate neighbours (``M = N`` when every robot is a candidate).
* Robot ``i``'s row from neighbour ``j`` is ``a_ij . u_i <= b_ij`` with ``a_ij = 2 (T_c/m) n``,
  the decentralized form (17)/(37) of the pair condition (10).

Equation numbers are those of Etchu, Origane and Kurabayashi, "Asymmetric Design of Control
Barrier Function for Multiagent Autonomous Robotic Systems".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbf_marl import backends, schemes
from cbf_marl._formulas import COINCIDENT, curvature, distance, unit, witness
from cbf_marl._validation import as_float_array, check_choice
from cbf_marl.backends import Backend
from cbf_marl.backends.numpy import centralized_condition as centralized_condition  # the array helpers, re-exported
from cbf_marl.backends.numpy import norm as norm
from cbf_marl.backends.numpy import pairwise_distance as pairwise_distance
from cbf_marl.backends.numpy import relative_states as relative_states
from cbf_marl.errors import InvalidArgumentError, UnsafeStateError
from cbf_marl.params import CBFParams

SCHEMES: tuple[str, ...] = schemes.names()
"""The built-in decentralization schemes: (17), (44)-(45) and the paper's (42). Every registered
scheme (:func:`cbf_marl.schemes.names`) is accepted wherever a scheme is."""


@dataclass(frozen=True)
class Constraints:
    """Every robot's CBF rows ``a[..., i, k, :] . u_i <= b[..., i, k]`` where ``mask`` is True.

    Attributes:
        a: ``(..., N, M, 2)`` row normals, ``2 (T_c / m) n_ij``; zero where ``mask`` is False.
        b: ``(..., N, M)`` right-hand sides; zero where ``mask`` is False.
        mask: ``(..., N, M)`` bool, True for a row that applies.
        brake: ``(..., N, 2)`` Theorem 2's input ``-m (gamma + 1/T_c) v_i``, or None when the
            rows were not built from velocities.
        row_norm: ``|a|`` of every applying row when they all share it (CBF rows:
            ``2 T_c / m``), which spares the solver a normalisation; None if unknown.
    """

    a: np.ndarray
    b: np.ndarray
    mask: np.ndarray
    brake: np.ndarray | None = None
    row_norm: float | None = None

    def append(self, a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> Constraints:
        """Return these constraints with extra rows ``a (..., N, K, 2)``, ``b (..., N, K)`` (each
        broadcast to every robot: ``a (K, 2)`` and ``b (K,)`` apply to all, as input limits do)
        where ``mask (..., N, K)`` (None: every extra row applies)."""
        shape = self.b.shape[:-1]
        a = np.broadcast_to(a, (*shape, a.shape[-2], 2))
        b = np.broadcast_to(b, (*shape, b.shape[-1]))
        mask = np.ones(b.shape, dtype=bool) if mask is None else np.broadcast_to(mask, b.shape)
        return Constraints(
            a=np.concatenate([self.a, a], axis=-2),
            b=np.concatenate([self.b, b], axis=-1),
            mask=np.concatenate([self.mask, mask], axis=-1),
            brake=self.brake,
        )


# ----------------------------------------------------------------------------- pair terms


def nearest_distance(positions: np.ndarray, *, compute: str | Backend = "auto") -> np.ndarray:
    """``(..., N)`` distance from each robot of ``positions (..., N, 2)`` to its nearest other robot.

    ``compute``: ``"auto"``, ``"numpy"``, ``"numba"`` or a back end (see :data:`cbf_marl.COMPUTES`).
    """
    positions = np.asarray(positions, dtype=np.float64)
    flat = positions.reshape(-1, *positions.shape[-2:])
    return backends.resolve(compute).nearest_distance(flat).reshape(positions.shape[:-1])


def lowest_h(positions: np.ndarray, velocities: np.ndarray, params: CBFParams, *, block: int = 64) -> np.ndarray:
    """``(N,)`` each robot's smallest ECBF value (8) over its pairs (``inf`` alone), from
    ``(N, 2)`` states, in blocks of robots: memory O(block N), not O(N^2)."""
    n_agents = positions.shape[0]
    out = np.full(n_agents, np.inf)
    for start in range(0, n_agents, block):
        rows = np.arange(start, min(n_agents, start + block))
        p_rel = positions[None, :, :] - positions[rows, None, :]
        v_rel = velocities[None, :, :] - velocities[rows, None, :]
        p_rel[np.arange(rows.size), rows] = 1.0  # self-pairs: any direction, masked below
        values = h(p_rel, v_rel, params)
        values[np.arange(rows.size), rows] = np.inf
        out[rows] = values.min(axis=-1)
    return out


def h0(p_rel: np.ndarray, r_s: float) -> np.ndarray:
    """Distance barrier (7): ``h0 = |p_ij| - r_s``. ``p_rel``: ``(..., 2)``; returns ``(...)``."""
    return norm(p_rel) - r_s


def h(p_rel: np.ndarray, v_rel: np.ndarray, params: CBFParams) -> np.ndarray:
    """ECBF (8): ``h = d + T_c (v_ij . n) - r_s``. Inputs ``(..., 2)``, ``d > 0``; returns ``(...)``."""
    d = norm(p_rel)
    return d + params.t_c * np.einsum("...k,...k->...", v_rel, p_rel) / d - params.r_s


def h_sampled(p_rel: np.ndarray, v_rel: np.ndarray, params: CBFParams) -> np.ndarray:
    """The sampled-data barrier ``|q| - r_s``, with ``q`` the point of the segment
    ``[p_ij, p_ij + T_c v_ij]`` nearest the origin (:func:`cbf_marl._formulas.witness`): ``>= 0``
    exactly when some unit ``e`` has ``e . p_ij >= r_s`` and ``e . (p_ij + T_c v_ij) >= r_s``, the
    set the sampled-data rows (10-D) keep invariant (docs/guarantees.md). At least :func:`h`
    wherever ``d >= r_s``. Inputs ``(..., 2)``; returns ``(...)``."""
    qx, qy = witness(p_rel[..., 0], p_rel[..., 1], v_rel[..., 0], v_rel[..., 1], params.t_c, 1.0)
    return distance(qx, qy) - params.r_s


def lf_h(p_rel: np.ndarray, v_rel: np.ndarray, params: CBFParams) -> np.ndarray:
    """Drift term (13): ``Lf_h = v_ij . n + T_c cross^2 / d^3``. Inputs ``(..., 2)``; returns ``(...)``."""
    d = norm(p_rel)
    nx, ny = unit(p_rel[..., 0], p_rel[..., 1], d)
    return nx * v_rel[..., 0] + ny * v_rel[..., 1] + curvature(nx, ny, v_rel[..., 0], v_rel[..., 1], d, params.t_c)


def lg_h(p_rel: np.ndarray, params: CBFParams) -> np.ndarray:
    """Input term (12): ``Lg_h = (T_c / m) n``. ``p_rel``: ``(..., 2)``; returns ``(..., 2)``."""
    return (params.t_c / params.mass) * p_rel / norm(p_rel)[..., None]


def brake_input(velocities: np.ndarray, params: CBFParams) -> np.ndarray:
    """Theorem 2's input ``u_i = -m (gamma + 1/T_c) v_i``, which satisfies every asymmetric row
    (42) whenever all distances are at least ``r_s``. ``velocities``: ``(..., N, 2)``."""
    return -params.brake_gain * np.asarray(velocities, dtype=np.float64)


def centralized_margin(
    positions: np.ndarray,
    velocities: np.ndarray,
    inputs: np.ndarray,
    params: CBFParams,
    *,
    compute: str | Backend = "auto",
    radius: float | None = None,
) -> np.ndarray:
    """Minimum over pairs ``i != j`` of (10) with the applied inputs: what Figs. 5-7 plot.

    Arguments are ``(..., N, 2)``; returns ``(...)`` (``+inf`` where no pair counts).
    ``compute``: ``"auto"``, ``"numpy"`` or ``"numba"``. ``radius``: None (every pair, as the
    paper), or a sensing radius: only pairs closer than it count, the pairs that have rows
    (O(N k) through a grid instead of O(N^2)).
    """
    shape = positions.shape[:-2]
    p, v, u = (
        np.asarray(x, dtype=np.float64).reshape(-1, *positions.shape[-2:]) for x in (positions, velocities, inputs)
    )
    margin = backends.resolve(compute).centralized_margin(p, v, u, params, None if radius is None else float(radius))
    return margin.reshape(shape)


# ----------------------------------------------------------------------------- rows


def rows(
    p_rel: np.ndarray,
    v_rel: np.ndarray,
    v_self: np.ndarray,
    mask: np.ndarray,
    *,
    scheme: str,
    params: CBFParams,
    on_coincident: str = "raise",
    self_index: np.ndarray | None = None,
    compute: str | Backend = "auto",
) -> Constraints:
    """Each robot's rows from what it senses: the core of every scheme.

    Args:
        p_rel: ``(..., N, M, 2)`` relative positions ``p_j - p_i`` of robot i's candidates, m.
        v_rel: ``(..., N, M, 2)`` relative velocities ``v_j - v_i``, m/s.
        v_self: ``(..., N, 2)`` each robot's own velocity ``v_i``, m/s.
        mask: ``(..., N, M)`` bool, True where the row applies.
        scheme: a registered scheme (:mod:`cbf_marl.schemes`): ``"symmetric"`` (17),
            ``"speed_ratio"`` (44)-(45) or ``"asymmetric"`` (42).
        params: the CBF parameters.
        on_coincident: what to do where two robots coincide (distance < 1e-12 m), so that n is
            undefined: ``"raise"`` (:class:`UnsafeStateError`), or ``"fixed"``, used inside
            simulations after a collision: ``n = (+1, 0)`` toward a higher-index robot and
            ``(-1, 0)`` toward a lower one, keeping the pair's rows opposite.
        self_index: ``(N,)`` index of each row's robot among the ``M`` candidates, for
            ``"fixed"`` (default: the dense layout, robot i is candidate i).
        compute: ``"auto"``, ``"numpy"``, ``"numba"`` or a back end: where the rows are computed
            (the scheme's one definition either way; the two agree to round-off).

    Returns:
        :class:`Constraints` with ``a = 2 (T_c/m) n`` and

        * symmetric (17): ``b = Lf_h + gamma h``;
        * speed_ratio (44)-(45): ``b = Lf_h + w2 gamma h`` with ``w2 = |v_j| / (|v_i| + |v_j|)``,
          exactly as printed, so ``w2_ij + w2_ji = 1`` (not the 2 that (41) needs), and
          ``w2 = 1/2`` when both robots are at rest;
        * asymmetric (42): ``b = -2 v_i.n + T_c cross^2/d^3 + gamma (d - 2 T_c v_i.n - r_s)``,
          computed directly, never through the weights (38)-(39), which divide by ``Lf_h`` and ``h``.

    Raises:
        UnsafeStateError: two robots coincide where a row applies (no direction exists).
    """
    spec = schemes.get(scheme)
    check_choice("on_coincident", on_coincident, ("raise", "fixed"))
    d = norm(p_rel)
    coincident = mask & (d < COINCIDENT)
    if np.any(coincident) and on_coincident == "fixed":
        n_rows, n_cols = mask.shape[-2:]
        own = np.arange(n_rows) if self_index is None else np.asarray(self_index)
        sign = np.where(np.arange(n_cols)[None, :] > own[:, None], 1.0, -1.0)
        fixed = np.stack([sign, np.zeros_like(sign)], axis=-1) * COINCIDENT
        p_rel = np.where(coincident[..., None], fixed, p_rel)
        d = np.where(coincident, COINCIDENT, d)
    elif np.any(coincident):
        where = tuple(int(i) for i in np.argwhere(coincident)[0])
        raise UnsafeStateError(
            f"positions: robots coincide (distance {d[where]:.3g} m < {COINCIDENT} m) at pair "
            f"index {where}; the CBF direction n is undefined"
        )
    a, b = backends.resolve(compute).sensed_rows(p_rel, v_rel, v_self, mask, spec, params)
    return Constraints(
        a=a, b=b, mask=mask, brake=brake_input(v_self, params), row_norm=2.0 * params.t_gain / params.mass
    )


def neighbor_mask(positions: np.ndarray, neighbors: float | np.ndarray | None) -> np.ndarray:
    """``(..., N, N)`` bool: which robots each robot builds rows for (never itself).

    Args:
        positions: ``(..., N, 2)``.
        neighbors: None (every other robot, as in the paper), a sensing radius in m (robots
            within it, inclusive), or a bool array broadcastable to ``(..., N, N)``.
    """
    n_agents = positions.shape[-2]
    eye = np.eye(n_agents, dtype=bool)
    shape = (*positions.shape[:-2], n_agents, n_agents)
    if neighbors is None:
        return np.broadcast_to(~eye, shape)
    if isinstance(neighbors, np.ndarray) and neighbors.dtype == bool:
        try:
            given = np.broadcast_to(neighbors, shape)
        except ValueError:
            raise InvalidArgumentError(
                f"neighbors: a bool mask must broadcast to {shape}, got shape {neighbors.shape}"
            ) from None
        return given & ~eye
    if isinstance(neighbors, (int, float, np.floating, np.integer)) and not isinstance(neighbors, bool):
        radius = float(neighbors)
        if not np.isfinite(radius) or radius <= 0:
            raise InvalidArgumentError(f"neighbors: a sensing radius must be finite and > 0, got {neighbors!r}")
        return pairwise_distance(positions) <= radius
    raise InvalidArgumentError(
        f"neighbors must be None, a sensing radius (float) or a bool mask array, got {type(neighbors).__name__}"
    )


def constraints(
    positions: np.ndarray,
    velocities: np.ndarray,
    *,
    scheme: str,
    params: CBFParams,
    neighbors: float | np.ndarray | None = None,
    compute: str | Backend = "auto",
) -> Constraints:
    """Every robot's decentralized CBF rows from the true state (dense layout, ``M = N``).

    Args:
        positions: ``(..., N, 2)`` positions, m; at least 2 robots.
        velocities: ``(..., N, 2)`` velocities, m/s.
        scheme: one of :data:`SCHEMES`.
        params: CBF parameters.
        neighbors: see :func:`neighbor_mask`.
        compute: ``"auto"`` (compiled when numba is installed), ``"numpy"`` or ``"numba"``;
            both run the scheme's one definition and agree to round-off.

    Returns:
        :class:`Constraints` with ``a (..., N, N, 2)``, ``b (..., N, N)``, ``mask (..., N, N)``;
        row ``(i, j)`` is robot i's constraint from robot j, and the diagonal is masked out.
    """
    positions = as_float_array("positions", positions, last_dims=(2,), min_ndim=2)
    velocities = as_float_array("velocities", velocities, last_dims=(2,), min_ndim=2)
    if positions.shape != velocities.shape:
        raise InvalidArgumentError(
            f"velocities must have the shape of positions {positions.shape}, got {velocities.shape}"
        )
    if positions.shape[-2] < 2:
        raise InvalidArgumentError(f"positions: need at least 2 robots, got {positions.shape[-2]}")
    if not isinstance(params, CBFParams):
        raise InvalidArgumentError(f"params must be a CBFParams, got {type(params).__name__}")
    spec = schemes.get(scheme)
    mask = neighbor_mask(positions, neighbors)
    n_agents = positions.shape[-2]
    full = (*positions.shape[:-2], n_agents, n_agents)
    flat_mask = np.ascontiguousarray(np.broadcast_to(mask, full)).reshape(-1, n_agents, n_agents)
    flat_p, flat_v = (x.reshape(-1, n_agents, 2) for x in (positions, velocities))
    a, b, coincident = backends.resolve(compute).dense_rows(flat_p, flat_v, flat_mask, spec, params)
    if coincident.any():
        where = tuple(int(i) for i in np.unravel_index(int(np.argmax(coincident)), full))
        raise UnsafeStateError(
            f"positions: robots coincide (distance < {COINCIDENT} m) at pair index {where}; "
            "the CBF direction n is undefined"
        )
    return Constraints(
        a=a.reshape(*full, 2),
        b=b.reshape(full),
        mask=flat_mask.reshape(full),
        brake=brake_input(velocities, params),
        row_norm=2.0 * params.t_gain / params.mass,
    )


def input_bounds_1d(cons: Constraints, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds on ``u[axis]`` implied by rows whose normals lie along ``axis``.

    For robots on a line (``paper_1d``, ``robot_experiment``) every row reads
    ``a_x u_x <= b``, an upper bound ``b / a_x`` when ``a_x > 0`` and a lower bound when
    ``a_x < 0``: the red and blue curves of Figs. 2, 3, 10 and 11.

    Returns:
        ``(lower, upper)``, each ``(..., N)``; ``-inf`` / ``+inf`` where no row bounds that side.
    """
    a_axis = cons.a[..., axis]
    ratio = np.divide(cons.b, a_axis, out=np.zeros_like(cons.b), where=a_axis != 0)
    upper = np.where(cons.mask & (a_axis > 0), ratio, np.inf).min(axis=-1)
    lower = np.where(cons.mask & (a_axis < 0), ratio, -np.inf).max(axis=-1)
    return lower, upper
