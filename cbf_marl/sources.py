"""Constraint sources: where each robot's rows come from.

Every robot's QP (5)/(18) is ``minimize 1/2 |u - u_ref|^2`` subject to the rows of a list of
sources, in this order:

1. The pair rows: the split of the pair condition (10) by the filter's ``scheme``, one row per neighbour
   within the sensing radius. The back end gathers the neighbours and builds them (fused into
   the compiled shield kernel; :func:`cbf_marl.cbf.rows` on the numpy path).
2. :class:`StateSource` subclasses: rows from each robot's own state (position, velocity) and
   the world, ``K`` per robot (the obstacles and walls to come, speed rows, a half-plane every
   robot must keep). A source evaluates its formula (in :mod:`cbf_marl._formulas`) on whole
   ``(B, N, 2)`` arrays once per step; the rows are checked and scaled to unit normals here
   (:func:`own_rows`) and handed to the back end as :class:`~cbf_marl.backends.base.OwnRows`,
   which both back ends append to the pair rows.
3. :class:`SharedSource` subclasses: rows that are the same for every robot at every step
   (:class:`InputLimit`, the 16-gon of ``|u| <= u_max``), made once (:func:`shared_rows`).

A new kind of row is one subclass here (or in user code), its formula in
:mod:`cbf_marl._formulas` and its test; :class:`~cbf_marl.shield.CBFShield` takes it in
``sources=`` (docs/architecture.md, "A new constraint source").
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from cbf_marl import backends
from cbf_marl._formulas import (
    distance,
    scale_into,
    segment_nearest,
    speed_row_bound,
)
from cbf_marl._validation import check_positive
from cbf_marl.backends.base import OwnRows
from cbf_marl.errors import InvalidArgumentError, UnsafeStateError
from cbf_marl.params import CBFParams

__all__ = [
    "InputLimit", "Obstacles", "RobotInputLimits", "SharedSource", "Source", "SpeedLimit", "StateSource", "own_rows",
    "shared_rows",
]  # fmt: skip


class Source:
    """A source of each robot's rows ``a . u_i <= b``. Subclass :class:`StateSource` or
    :class:`SharedSource`; ``name`` is what errors and reports call it."""

    name: str = "source"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


class StateSource(Source):
    """Rows from each robot's own state and the world: ``n_rows`` per robot, the same count for
    every robot (a row that does not apply is masked).

    Subclasses set ``name`` and ``n_rows`` and implement :meth:`rows` with a formula of
    :mod:`cbf_marl._formulas` on whole arrays (no loop per robot).
    """

    n_rows: int = 0
    trusted: bool = False
    """Rows unit and finite by construction (the library's own sources): not checked every step."""

    def rows_on(self, backend, positions: np.ndarray, velocities: np.ndarray, params: CBFParams):
        """:meth:`rows` computed on the compute back end ``backend`` (default: :meth:`rows`, numpy)."""
        return self.rows(positions, velocities, params)

    def rows(
        self, positions: np.ndarray, velocities: np.ndarray, params: CBFParams
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``a (B, N, K, 2)``, ``b (B, N, K)`` and ``mask (B, N, K)`` bool (None: every row
        applies) of every robot from the true state ``(B, N, 2)`` (a robot knows its own
        state); the normals need not be unit. Build them with the constants as the rows take
        them (``params.t_gain``, ``params.gamma_rows``, or ``params.terms()``): then they are right
        on every integrator (docs/guarantees.md, "Damped robots")."""
        raise NotImplementedError(f"{type(self).__name__}.rows")

    def check_start(self, positions: np.ndarray, params: CBFParams, velocities: np.ndarray | None = None) -> None:
        """Raise :class:`~cbf_marl.errors.UnsafeStateError` if a start ``(B, N, 2)`` (positions,
        and velocities where the set bounds them) is outside this source's safe set (default:
        every start is allowed)."""


class SharedSource(Source):
    """Rows that are the same for every robot at every step (input limits)."""

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """``a (K, 2)`` unit normals and ``b (K,)``."""
        raise NotImplementedError(f"{type(self).__name__}.rows")


class _LimitPolygon:
    """What every input limit does with its rows ``offsets(N) = (a (K, 2), c)``: tell how far an
    input is outside (:meth:`worst`) and scale one that is onto it (:meth:`clip`)."""

    def worst(self, u: np.ndarray) -> np.ndarray:
        """``(...)`` ``max_k n_k . u / c_k``: at most 1 inside the polygon."""
        a, c = self.offsets(u.shape[-2] if u.ndim >= 2 else None)
        return (u @ a.T / c).max(axis=-1)

    def clip(self, u: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``u (B, N, 2)`` with the robots ``which (B, N)`` that leave the polygon scaled onto it
        (toward 0), and which were: ``(u, clipped)``."""
        worst = self.worst(u)
        clipped = which & (worst > 1.0 + 1e-12)
        if not clipped.any():
            return u, clipped
        ux, uy = scale_into(u[..., 0], u[..., 1], np.where(clipped, worst, 1.0))
        return np.stack([ux, uy], axis=-1), clipped


class InputLimit(_LimitPolygon, SharedSource):
    """An input limit as rows every robot keeps: ``|u_i| <= u_max`` as the regular ``sides``-gon
    inscribed in the disc, or, with ``box=(ax, ay)``, the box ``|u_x| <= ax``, ``|u_y| <= ay``.

    The 16-gon's vertices lie on the circle, so every input it admits has ``|u| <= u_max``, and it
    admits every input with ``|u| <= u_max cos(pi / sides)``. Both are centrally symmetric, which
    is what Theorem 2-U needs (:class:`SpeedLimit`); without the speed rows no scheme is
    guaranteed feasible (Theorem 2's brake input grows with speed).
    """

    name = "input_limit"

    def __init__(self, u_max: float | None = None, sides: int = 16, *, box=None):
        if (u_max is None) == (box is None):
            raise InvalidArgumentError("InputLimit takes u_max (a disc) or box=(ax, ay), exactly one of them")
        if isinstance(sides, bool) or not isinstance(sides, (int, np.integer)) or sides < 3:
            raise InvalidArgumentError(f"sides must be an integer >= 3, got {sides!r}")
        self.sides = int(sides)
        self.box = None
        self.u_max = None
        if box is None:
            self.u_max = check_positive("u_max", u_max)
            self.label = f"u_max = {self.u_max:g}"
        else:
            values = np.asarray(box, dtype=float)
            if values.shape != (2,):
                raise InvalidArgumentError(f"box must be (ax, ay), two bounds, got {box!r}")
            self.box = (check_positive("box[0] (ax)", values[0]), check_positive("box[1] (ay)", values[1]))
            self.sides = 4
            self.label = f"the box |u_x| <= {self.box[0]:g}, |u_y| <= {self.box[1]:g}"

    @property
    def largest(self) -> float:
        """The largest ``|u|`` the limit admits (a vertex of the polygon), m/s^2."""
        return float(self.u_max) if self.box is None else float(np.hypot(*self.box))

    def __eq__(self, other) -> bool:
        if not isinstance(other, InputLimit):
            return NotImplemented
        return (self.u_max, self.box, self.sides) == (other.u_max, other.box, other.sides)

    def __hash__(self) -> int:
        return hash((self.u_max, self.box, self.sides))

    def __repr__(self) -> str:
        return f"InputLimit({self.label})"

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        if self.box is not None:
            ax, ay = self.box
            return np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]), np.array([ax, ay, ax, ay])
        angle = 2.0 * np.pi * np.arange(self.sides) / self.sides
        a = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        return a, np.full(self.sides, self.u_max * np.cos(np.pi / self.sides))

    def offsets(self, n_agents: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(a (K, 2), c (K,))``: the rows, the same for every robot (``n_agents`` unused)."""
        return self.rows()


class RobotInputLimits(_LimitPolygon, StateSource):
    """Each robot's own input limit, ``|u_i| <= u_max[i]`` (a team of different robots):
    :class:`InputLimit`'s 16-gon scaled for each robot, as rows of that robot only; with
    ``box=True`` the box ``|u_x|, |u_y| <= u_max[i]`` (an env's per-axis action bounds).

    ``CBFShield(u_max=[...])`` (one value per robot) makes one; :class:`SpeedLimit` takes it as
    it takes an ``InputLimit`` (Theorem 2-U holds robot by robot), and so do the fallbacks' scaling.
    """

    name = "robot_input_limits"
    trusted = True
    box = False  # a limit pickled before boxes existed is a disc

    def __init__(self, u_max, sides: int = 16, *, box: bool = False):
        values = np.asarray(u_max, dtype=np.float64)
        if values.ndim != 1 or values.size < 1:
            raise InvalidArgumentError(f"u_max must be a number or one value per robot (N,), got shape {values.shape}")
        bad = ~(np.isfinite(values) & (values > 0))
        if bad.any():
            k = int(np.argmax(bad))
            raise InvalidArgumentError(f"u_max[{k}] must be a finite number > 0, got {float(values[k])!r}")
        if not isinstance(box, (bool, np.bool_)):
            raise InvalidArgumentError(f"box must be True or False, got {box!r}")
        self.u_max = values
        self.box = bool(box)
        self.unit = InputLimit(box=(1.0, 1.0)) if self.box else InputLimit(1.0, sides)
        self.sides = self.n_rows = self.unit.sides
        shape = "|u_x|, |u_y|" if self.box else "u_max"
        self.label = f"{shape} <= {values.min():g}-{values.max():g} (one per robot)"

    @property
    def largest(self) -> float:
        """The largest ``|u|`` any robot's limit admits, m/s^2."""
        return float(self.u_max.max() * self.unit.largest)

    def largest_each(self) -> np.ndarray:
        """``(N,)`` the largest ``|u|`` each robot's limit admits, m/s^2."""
        return self.u_max * self.unit.largest

    def offsets(self, n_agents: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(a (K, 2), c (N, K))``: the rows' normals and each robot's offsets."""
        if n_agents is not None and n_agents != self.u_max.size:
            raise InvalidArgumentError(
                f"u_max: one value per robot must have {n_agents} entries for {n_agents} robots, got {self.u_max.size}"
            )
        a, c = self.unit.rows()
        return a, self.u_max[:, None] * c

    def rows(self, positions, velocities, params):
        a, c = self.offsets(positions.shape[-2])
        b = np.broadcast_to(c, (*positions.shape[:-1], self.sides))
        return np.broadcast_to(a, (*b.shape, 2)), b, None

    def __eq__(self, other) -> bool:
        if not isinstance(other, RobotInputLimits):
            return NotImplemented
        return (self.sides, self.box) == (other.sides, other.box) and np.array_equal(self.u_max, other.u_max)

    def __hash__(self) -> int:
        return hash((self.sides, self.box, self.u_max.tobytes()))


class SpeedLimit(StateSource):
    """The speeds from which Theorem 2's brake input stays inside an input limit (Theorem 2-U).

    With the input limit's rows ``n_k . u <= c_k`` (a centrally symmetric polygon, such as
    :class:`InputLimit`'s 16-gon), the brake input ``-K v`` (``K`` = :attr:`CBFParams.brake_gain`)
    is inside it exactly when ``n_k . v <= c_k / K`` for every k. These rows keep that speed set
    invariant, ``n_k . u <= g (c_k / K - n_k . v)`` (:func:`~cbf_marl._formulas.speed_row_bound`;
    ``g = K`` in continuous time, ``m / dt`` under a hold of ``dt``, where they are exact at the
    next sample; with damping the velocity is the damped ``(1 - damping) v``), and the brake input
    satisfies them in the set (with damping too: ``|1 - damping - K dt / m| <= 1`` follows from
    ``dt <= T_c`` and ``gamma dt <= 1``, docs/guarantees.md). So in the set of Theorem 2 with
    this speed set, the brake input satisfies every pair row (of a brake-certified split),
    every obstacle row, these rows and the limit: every QP has a solution inside the limit
    (docs/guarantees.md, "Bounded acceleration"). The price is the top speed ``c / K``.
    """

    name = "speed_limit"
    trusted = True

    def __init__(self, limit: InputLimit | RobotInputLimits):
        if not isinstance(limit, (InputLimit, RobotInputLimits)):
            raise InvalidArgumentError(f"limit must be an InputLimit or RobotInputLimits, got {type(limit).__name__}")
        self.limit = limit
        self.n_rows = limit.sides

    def top_speed(self, params: CBFParams) -> float:
        """The speed every direction allows every robot, ``min_k c_k / K``, m/s."""
        return float(np.min(self.limit.offsets()[1]) / params.brake_gain)

    def sensing_radius(self, params: CBFParams) -> float:
        """The least sensing radius of Theorem 2-R, m: ``r_s + 2 v_max (T_c + dt) + u_max dt^2 / m``
        with ``v_max`` the fastest speed of the speed set and ``u_max`` the largest input of the
        limit (``dt`` 0 in continuous time). A pair farther apart than it at one sample is in the
        pair's safe set at the first sample it is sensed, and cannot come within ``r_s`` before."""
        largest = self.limit.largest
        v_max = largest / params.brake_gain
        dt = 0.0 if params.dt is None else params.dt
        return params.r_s + 2.0 * v_max * (params.t_c + dt) + largest * dt * dt / params.mass

    def rows(self, positions, velocities, params):
        a, c = self.limit.offsets(positions.shape[-2])  # c: (K,) or each robot's (N, K)
        keep = params.keep  # the step's damping acts before the input: v+ = keep v + (dt / m) u
        b = speed_row_bound(a[:, 0], a[:, 1], c, keep * velocities[..., 0, None], keep * velocities[..., 1, None],
                            params.brake_gain, params.speed_gain)  # fmt: skip
        return np.broadcast_to(a, (*b.shape, 2)), b, None

    def check_start(self, positions, params, velocities=None) -> None:
        if velocities is None:
            return
        a, c = self.limit.offsets(velocities.shape[-2])
        excess = (velocities @ a.T - c / params.brake_gain).max(axis=-1)
        bad = excess > 1e-12 * (1.0 + c.max())
        if bad.any():
            env, robot = (int(i) for i in np.argwhere(bad)[0])
            speed = float(np.hypot(*velocities[env, robot]))
            raise UnsafeStateError(
                f"velocities: robot {robot} (env {env}) starts at {speed:.4g} m/s, outside the speeds "
                f"from which its brake input stays within {self.limit.label} (in every direction up to "
                f"{self.top_speed(params):.4g} m/s: the limit's rows over the brake gain "
                f"{params.brake_gain:.4g}); start slower, or pass speed_limit=False (then no feasibility guarantee)"
            )


def _array(name: str, value, columns: int, what: str) -> np.ndarray:
    """``value`` as a finite ``(K, columns)`` float array (``()`` or None: none)."""
    if value is None:
        return np.zeros((0, columns))
    array = np.asarray(value, dtype=np.float64)
    if array.size == 0:
        return np.zeros((0, columns))
    if array.ndim == 1 and array.shape[0] == columns:
        array = array[None]
    if array.ndim != 2 or array.shape[1] != columns:
        raise InvalidArgumentError(f"{name} must be (K, {columns}) rows of {what}, got shape {array.shape}")
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise InvalidArgumentError(f"{name}[{k}] must be finite, got {array[k].tolist()}")
    return array


class Obstacles(StateSource):
    """Static obstacles every robot keeps a clearance ``r_o`` from: discs, line segments (walls;
    a convex polygon is its edges) and an axis-aligned arena box the robots stay inside.

    Each obstacle gives every robot one row: (10) with the obstacle as a neighbour at rest that
    takes no share (:func:`cbf_marl._formulas.obstacle_row`), on the frame of
    :func:`~cbf_marl._formulas.circle_frame` or :func:`~cbf_marl._formulas.segment_frame` (the
    box's walls: their inward normals), in continuous time or, with the filter's ``dt``, for the
    hold. Theorem 2's brake input satisfies every one of them (with the pair rows of the
    asymmetric scheme and need_share) whenever the state is in the safe set, so those schemes
    keep a solution with any number of obstacles (docs/guarantees.md, "Obstacles").

    Args:
        circles: ``(K, 3)`` rows ``(x, y, radius)``, radius > 0, m.
        segments: ``(L, 4)`` rows ``(x0, y0, x1, y1)`` of nonzero length, m.
        box: ``(x_min, y_min, x_max, y_max)``: the robots stay inside it; or None.
        r_o: the clearance, m (None: half the filter's ``r_s``, so robots of one size keep the
            same distance from a wall as from each other's edge).

    Rows per robot: ``K + L`` (+ 4 with a box), in that order.
    """

    name = "obstacles"
    trusted = True

    def __init__(self, circles=None, segments=None, box=None, r_o: float | None = None):
        self.circles = _array("circles", circles, 3, "(x, y, radius)")
        bad = ~(self.circles[:, 2] > 0)
        if bad.any():
            k = int(np.argmax(bad))
            raise InvalidArgumentError(f"circles[{k}]: the radius must be > 0, got {float(self.circles[k, 2])!r}")
        self.segments = _array("segments", segments, 4, "(x0, y0, x1, y1)")
        length = distance(self.segments[:, 2] - self.segments[:, 0], self.segments[:, 3] - self.segments[:, 1])
        bad = ~(length > 0)
        if bad.any():
            k = int(np.argmax(bad))
            raise InvalidArgumentError(f"segments[{k}] must have a nonzero length, got {self.segments[k].tolist()}")
        self.box = None if box is None else _array("box", box, 4, "(x_min, y_min, x_max, y_max)")[0]
        if self.box is not None and not (self.box[0] < self.box[2] and self.box[1] < self.box[3]):
            raise InvalidArgumentError(
                f"box must be (x_min, y_min, x_max, y_max) with min < max, got {self.box.tolist()}"
            )
        self.r_o = None if r_o is None else check_positive("r_o", r_o)
        self.n_rows = len(self.circles) + len(self.segments) + (0 if self.box is None else 4)
        if self.n_rows == 0:
            raise InvalidArgumentError("Obstacles needs at least one circle, segment or a box")

    def shifted(self, offset) -> Obstacles:
        """These obstacles moved by ``offset`` (2,), m."""
        dx, dy = np.asarray(offset, dtype=np.float64)
        circles = self.circles + [dx, dy, 0.0]
        segments = self.segments + [dx, dy, dx, dy]
        box = None if self.box is None else self.box + [dx, dy, dx, dy]
        return Obstacles(circles=circles, segments=segments, box=box, r_o=self.r_o)

    def clearance(self, params: CBFParams) -> float:
        """``r_o``, or half of ``params.r_s`` by default."""
        return 0.5 * params.r_s if self.r_o is None else self.r_o

    def names(self) -> list[str]:
        """Each row's obstacle, as errors and reports call it."""
        out = [f"circle {k} (centre ({x:g}, {y:g}), radius {r:g})" for k, (x, y, r) in enumerate(self.circles)]
        out += [
            f"segment {k} (({x0:g}, {y0:g}) to ({x1:g}, {y1:g}))" for k, (x0, y0, x1, y1) in enumerate(self.segments)
        ]  # noqa: E501
        if self.box is not None:
            out += [f"the box's {side} wall" for side in ("left", "bottom", "right", "top")]
        return out

    def nearest_points(self, positions: np.ndarray) -> np.ndarray:
        """``(..., N, rows, 2)`` each robot's offset to the nearest point of each obstacle (a disc's
        surface, a segment's nearest point, a wall's foot), m."""
        px, py = positions[..., 0, None], positions[..., 1, None]
        parts = []
        if len(self.circles):
            c = self.circles
            cx, cy = c[:, 0] - px, c[:, 1] - py
            d = distance(cx, cy)
            scale = (d - c[:, 2]) / np.maximum(d, 1e-300)
            parts.append(np.stack([cx * scale, cy * scale], axis=-1))
        if len(self.segments):
            sg = self.segments
            parts.append(np.stack(segment_nearest(sg[:, 0] - px, sg[:, 1] - py, sg[:, 2] - px, sg[:, 3] - py), axis=-1))
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            zero = 0.0 * px
            walls = [(x0 - px, zero), (zero, y0 - py), (x1 - px, zero), (zero, y1 - py)]
            parts.append(
                np.stack([np.concatenate([w[0] for w in walls], -1), np.concatenate([w[1] for w in walls], -1)], -1)
            )
        shape = (*positions.shape[:-1], self.n_rows, 2)
        return np.concatenate([np.broadcast_to(part, (*shape[:-2], part.shape[-2], 2)) for part in parts], axis=-2)

    def state(self) -> np.ndarray:
        """The obstacles as one flat float64 vector: every disc ``(x, y, r)``, every segment
        ``(x0, y0, x1, y1)``, then the box ``(x_min, y_min, x_max, y_max)`` if any."""
        box = np.zeros(0) if self.box is None else self.box
        return np.concatenate([self.circles.ravel(), self.segments.ravel(), box])

    def distances(self, positions: np.ndarray) -> np.ndarray:
        """``(..., N, rows)`` each robot's distance to each obstacle (negative inside a disc or
        outside the box), m."""
        px, py = positions[..., 0, None], positions[..., 1, None]
        parts = []
        if len(self.circles):
            c = self.circles
            parts.append(distance(c[:, 0] - px, c[:, 1] - py) - c[:, 2])
        if len(self.segments):
            s = self.segments
            parts.append(distance(*segment_nearest(s[:, 0] - px, s[:, 1] - py, s[:, 2] - px, s[:, 3] - py)))
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            parts.append(np.concatenate([px - x0, py - y0, x1 - px, y1 - py], axis=-1))
        return np.concatenate(parts, axis=-1)

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.circles, self.segments, np.zeros(0) if self.box is None else self.box

    def held_distances(
        self, positions: np.ndarray, velocities: np.ndarray, inputs: np.ndarray, mass: float, dt: float, backend=None
    ) -> np.ndarray:
        """``(B, N, rows)`` each robot's closest approach to each obstacle over a step ``dt``
        from ``(positions, velocities)`` with ``inputs`` held: the exact minimum between the
        samples (a disc: the quartic of :func:`~cbf_marl._formulas.held_squared_minimum` to its
        centre; a wall: a quadratic; a segment: :func:`~cbf_marl._formulas.held_segment_minimum`),
        m (negative inside a disc), on the compute back end ``backend`` (None: numpy)."""
        backend = backends.resolve("numpy" if backend is None else backend)
        return backend.obstacle_held(positions, velocities, inputs, mass, dt, *self._arrays())

    def held_nearest(
        self, positions, velocities, inputs, new_positions, mass: float, dt: float, backend=None
    ) -> np.ndarray:
        """``(B, N)`` each robot's closest approach to the nearest obstacle over the step (the
        minimum of :meth:`held_distances` over the obstacles, exact), ending at ``new_positions``."""
        backend = backends.resolve("numpy" if backend is None else backend)
        return backend.obstacle_held_nearest(positions, velocities, inputs, new_positions, mass, dt, *self._arrays())

    def rows_on(self, backend, positions, velocities, params):
        a, b = backend.obstacle_rows(positions, velocities, *self._arrays(), params, self.clearance(params))
        return a, b, None

    def rows(self, positions, velocities, params):
        return self.rows_on(backends.resolve("numpy"), positions, velocities, params)

    def check_start(
        self, positions: np.ndarray, params: CBFParams, velocities: np.ndarray | None = None, what: str = "positions"
    ) -> None:
        """Raise :class:`~cbf_marl.errors.UnsafeStateError` naming the robot and the obstacle
        where a robot of ``positions (B, N, 2)`` is closer than the clearance to an obstacle
        (``what``: the argument's name, e.g. ``"goals"``)."""
        r_o = self.clearance(params)
        gap = self.distances(positions) - r_o
        bad = gap < 0.0
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            verb = "starts" if what == "positions" else "has its goal"
            raise UnsafeStateError(
                f"{what}: robot {where[-2]} (env {where[0]}) {verb} {gap[where] + r_o:.4g} m from "
                f"{self.names()[where[-1]]}, closer than its clearance r_o = {r_o:g} m"
            )


def check_sources(sources: Iterable[object] | None) -> tuple[StateSource | SharedSource, ...]:
    """``sources`` as a tuple of :class:`StateSource` and :class:`SharedSource` objects, or
    :class:`~cbf_marl.errors.InvalidArgumentError` naming the first that is neither."""
    if sources is None:
        return ()
    if isinstance(sources, (Source, str)):
        sources = (sources,)
    out = []
    for k, source in enumerate(sources):
        if not isinstance(source, (StateSource, SharedSource)):
            raise InvalidArgumentError(
                f"sources[{k}] must be a cbf_marl.sources.StateSource or SharedSource, got {source!r}"
            )
        if isinstance(source, StateSource) and (
            isinstance(source.n_rows, bool) or not isinstance(source.n_rows, (int, np.integer)) or source.n_rows < 1
        ):
            raise InvalidArgumentError(f"source {source.name!r}: n_rows must be an integer >= 1, got {source.n_rows!r}")
        out.append(source)
    return tuple(out)


def _unit(name: str, a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows scaled to unit normals where ``mask`` (zero elsewhere; a normal already unit to
    round-off is kept as it is); an applying row with a zero,
    NaN or infinite normal, or a NaN / infinite ``b``, is an error naming the source and the row."""
    norm = np.sqrt(a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1])
    bad = mask & ~(np.isfinite(norm) & (norm > 0.0) & np.isfinite(b))
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidArgumentError(
            f"source {name!r}: row {where} (env, robot, row) has a = {a[where].tolist()}, b = {float(b[where])!r}; "
            "expected a finite nonzero normal and a finite b"
        )
    # normals already unit to round-off are kept as given (a division would only add round-off)
    safe = np.where(mask & (np.abs(norm - 1.0) > 4.0 * np.finfo(np.float64).eps), norm, 1.0)
    unit_a = np.where(mask[..., None], a / safe[..., None], 0.0)
    return unit_a, np.where(mask, b / safe, 0.0)


def own_rows(
    sources: tuple[StateSource | SharedSource, ...],
    positions: np.ndarray,
    velocities: np.ndarray,
    params: CBFParams,
    backend=None,
) -> OwnRows | None:
    """Every state source's rows of every robot from the true state ``(B, N, 2)``, checked and
    scaled to unit normals (a :attr:`~StateSource.trusted` source's as they come), concatenated
    in the sources' order, computed on ``backend`` where a source can (None: numpy); None
    without state sources."""
    parts = []
    shape = positions.shape[:-1]
    for source in sources:
        if not isinstance(source, StateSource):
            continue
        a, b, mask = (
            source.rows(positions, velocities, params)
            if backend is None
            else source.rows_on(backend, positions, velocities, params)
        )
        if source.trusted:
            parts.append((a, b, np.ones(b.shape, dtype=bool) if mask is None else mask))
            continue
        k = source.n_rows
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        mask = np.ones((*shape, k), dtype=bool) if mask is None else np.asarray(mask)
        for label, value, want in (("a", a, (*shape, k, 2)), ("b", b, (*shape, k)), ("mask", mask, (*shape, k))):
            if value.shape != want:
                raise InvalidArgumentError(f"source {source.name!r}: {label} must have shape {want}, got {value.shape}")
        if mask.dtype != bool:
            raise InvalidArgumentError(f"source {source.name!r}: mask must be bool, got dtype {mask.dtype}")
        parts.append((*_unit(source.name, a, b, mask), mask))
    if not parts:
        return None
    if len(parts) == 1:
        return OwnRows(*parts[0])
    return OwnRows(*(np.concatenate([part[k] for part in parts], axis=-2 if k == 0 else -1) for k in range(3)))


def shared_rows(sources: tuple[StateSource | SharedSource, ...]) -> tuple[np.ndarray, np.ndarray] | None:
    """The shared sources' rows ``(a (K, 2), b (K,))``, unit normals, in order; None without any."""
    parts = []
    for source in sources:
        if isinstance(source, SharedSource):
            a, b = (np.asarray(x, dtype=np.float64) for x in source.rows())
            if a.ndim != 2 or a.shape[1] != 2 or b.shape != a.shape[:1]:
                raise InvalidArgumentError(
                    f"source {source.name!r}: rows must be a (K, 2) and b (K,), got shapes {a.shape}, {b.shape}"
                )
            mask = np.ones(b.shape, dtype=bool)
            parts.append(_unit(source.name, a, b, mask))
    if not parts:
        return None
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
