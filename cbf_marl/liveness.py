"""Liveness methods: what each robot asks its CBF QP for, so that robots behind a filter get somewhere.

A safety filter that freezes the swarm is safe the way a switched-off robot is safe. Behind the
asymmetric filter, robots that meet head-on stop: each robot's QP projects its nominal input
onto its rows, and when a neighbour sits straight ahead the projection of an input pointing at
it is zero (a *deadlock*: Grover, Liu, Sycara, "Deadlock analysis and resolution for
multi-robot systems", 2016/2020, show that such equilibria of CBF-QP controllers are the
states where the nominal input is balanced by the active constraints, and that they are
escaped by perturbing the reference). A liveness method maps the policy's actions to the
*reference input* each robot's QP is asked for; the rows are not touched.

**Safety is kept by construction.** A method returns only the reference ``u_ref``; the shield
then solves the same QP ``min |u - u_ref|^2 s.t. a_ij . u <= b_ij`` over the same rows, built
from the same sensed state. So (i) every property of the rows that does not depend on the
reference holds as without the method: with the asymmetric rows (42) (or any brake-certified
split, :func:`cbf_marl.schemes.need_share`), Theorem 2's brake input satisfies every row of
every robot whenever every distance is at least ``r_s``, so every QP has a solution; (ii) the
filtered input satisfies each robot's rows, and the two rows of a pair add up to twice the pair
condition (10), so (10) holds for every pair with rows. Nothing is dropped and nothing is
relaxed; the fallbacks, counts and reports are those of the scheme (tested on random states in
``tests/test_liveness.py``; the argument is in docs/liveness.md).

Methods are a registry, like the schemes: :func:`names`, :func:`get`, :func:`register`. A method
is a callable ``(sensed, u_nominal, params, radius) -> u_ref`` on ``(B, N, 2)`` arrays that
uses only what each robot senses: its neighbours' sensed positions (within the sensing radius
``radius``, None: every robot), its own velocity and its own nominal input (which points to its
goal); no global coordinator.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cbf_marl import backends
from cbf_marl._formulas import blocking, distance, segment_nearest, squared_distance, turn_gain, turn_weight
from cbf_marl._validation import check_choice, check_number, check_positive
from cbf_marl.cbf import norm
from cbf_marl.engine import Sensed
from cbf_marl.errors import UnknownNameError
from cbf_marl.params import CBFParams

_PAIRS_PER_BLOCK = 1 << 20  # robot pairs per block of the right-hand rule (16 MiB of directions)
DENSE_MAX = 256
"""Up to this many robots the right-hand rule looks at every robot of the env; above it (without
sensing noise) only at the robots of the 3 x 3 cells of a grid about each slow one
(:func:`near_candidates`): the neighbours beyond ``reach r_s`` (and the sensing radius) weigh 0."""


def on_grid(sensed: Sensed) -> bool:
    """The right-hand rule looks only at the grid's candidates (:func:`near_candidates`): above
    :data:`DENSE_MAX` robots and without sensing noise."""
    return sensed.positions.shape[1] > DENSE_MAX and sensed.p_noise is None


def near_candidates(positions: np.ndarray, env: np.ndarray, robot: np.ndarray, cutoff: float):
    """``(cand (R, K), valid (R, K))``: for each robot ``(env[r], robot[r])`` the other robots of
    its env within ``cutoff`` of it (``valid``; padded to the most any robot has), found through a
    uniform grid of side ``cutoff`` over every env's positions ``(B, N, 2)``: the 3 x 3 cells about
    its own. Whole arrays: one sort, searchsorted over the nine cells of every robot."""
    n_envs, n_agents = positions.shape[:2]
    low = positions.reshape(-1, 2).min(axis=0)
    cell = np.floor((positions - low) / cutoff).astype(np.int64)  # (B, N, 2), >= 0
    n_y = int(cell[..., 1].max()) + 3  # room for the neighbour cells on both sides
    keys = (np.arange(n_envs)[:, None] * (int(cell[..., 0].max()) + 3) + cell[..., 0] + 1) * n_y + cell[..., 1] + 1
    order = np.argsort(keys.reshape(-1), kind="stable")
    sorted_keys = keys.reshape(-1)[order]
    own = keys[env, robot]  # (R,)
    offsets = (np.arange(-1, 2)[:, None] * n_y + np.arange(-1, 2)[None, :]).reshape(-1)
    wanted = own[:, None] + offsets  # (R, 9) the nine cells' keys
    start = np.searchsorted(sorted_keys, wanted, side="left").reshape(-1)
    count = np.searchsorted(sorted_keys, wanted, side="right").reshape(-1) - start
    # every robot of the nine cells once, row by row: the cells' ranges laid end to end
    cell_first = np.cumsum(count) - count  # where each (robot, cell) range starts in the flat list
    found = order[np.repeat(start, count) + np.arange(int(count.sum())) - np.repeat(cell_first, count)]
    row = np.repeat(np.arange(env.size), count.reshape(-1, 9).sum(axis=1))
    # keep those within the cutoff (and not the robot itself): what the rule can weigh
    offset = positions.reshape(-1, 2)[found] - positions[env, robot][row]
    keep = (squared_distance(offset[:, 0], offset[:, 1]) <= cutoff * cutoff * (1.0 + 1e-9)) & (
        found != env[row] * n_agents + robot[row]
    )
    found, row = found[keep], row[keep]
    per_row = np.bincount(row, minlength=env.size)
    column = np.arange(found.size) - np.repeat(np.cumsum(per_row) - per_row, per_row)
    cand = np.zeros((env.size, int(per_row.max(initial=0))), dtype=np.int64)
    valid = np.zeros(cand.shape, dtype=bool)
    cand[row, column] = found % n_agents
    valid[row, column] = True
    return cand, valid


Reference = Callable[[Sensed, np.ndarray, CBFParams, "float | None"], np.ndarray]


@dataclass(frozen=True)
class Liveness:
    """One liveness method.

    Attributes:
        name: what users pass (``liveness="right_hand"``).
        reference: ``(sensed, u_nominal, params, radius) -> u_ref``, ``(B, N, 2)``.
        summary: one line for listings and ``--help``.
        source: where the idea comes from.
    """

    name: str
    reference: Reference
    summary: str
    source: str


_REGISTRY: dict[str, Liveness] = {}


def register(name: str, reference: Reference, *, summary: str, source: str) -> Reference:
    """Register ``reference`` as the liveness method ``name``; returns it."""
    if not isinstance(name, str) or name in _REGISTRY:
        raise UnknownNameError(f"liveness {name!r} is already registered")
    if not callable(reference):
        raise UnknownNameError(f"liveness {name!r}: reference must be callable, got {type(reference).__name__}")
    _REGISTRY[name] = Liveness(name, reference, summary, source)
    return reference


def names() -> tuple[str, ...]:
    """Every registered method, ``"none"`` first."""
    return tuple(_REGISTRY)


def get(name: str) -> Liveness:
    """The method ``name``; :class:`~cbf_marl.errors.UnknownNameError` naming ``liveness`` otherwise."""
    return _REGISTRY[check_choice("liveness", name, names())]


def _nominal(sensed: Sensed, u_nominal: np.ndarray, params: CBFParams, radius: float | None) -> np.ndarray:
    return u_nominal


register("none", _nominal, summary="the paper's filter: the QP is asked for the policy's action", source="(5)")


def right_of(vectors: np.ndarray) -> np.ndarray:
    """``(..., 2)`` each vector turned by -90 degrees (clockwise): the direction that keeps it on the left."""
    return np.stack([vectors[..., 1], -vectors[..., 0]], axis=-1)


@dataclass(frozen=True)
class RightHandRule:
    """Deadlock resolution by a right-hand rule on the reference input.

    Robot i, when it is slow, turns its reference to the right of each neighbour that stands in
    the way of its nominal input::

        u_ref_i = u_i + gain |u_i| stuck_i sum_j w(d_ij) max(0, n_ij . u_i / |u_i|) R n_ij

    with ``u_i`` the nominal input, ``n_ij`` the sensed direction to neighbour j (within the
    sensing radius), ``R n`` that direction turned by -90 degrees (pass it on the right),
    ``w(d) = clip((reach r_s - d) / ((reach - 1) r_s), 0, 1)`` (1 at ``r_s``, 0 from ``reach r_s``)
    and ``stuck_i = clip(1 - |v_i| / slow_speed, 0, 1) clip((|g_i - p_i| - reach r_s) / r_s, 0, 1)``
    (1 at rest and farther than ``(reach + 1) r_s`` from its goal ``g_i``; 0 from ``slow_speed``
    or within ``reach r_s`` of the goal), so a robot that moves is left alone, one that is
    stopped by a neighbour ahead slides past it, and robots that gather at their goals (a
    rendezvous) settle instead of circling.
    Every robot turns the same way, so two robots that meet head-on pass each other and a crowd
    forms a roundabout. This is the consistent perturbation of Wang, Ames and Egerstedt ("Safety
    barrier certificates for collisions-free multirobot systems", IEEE T-RO 2017, Section VI),
    applied where Grover et al.'s deadlock condition (slow, nominal input against an active
    neighbour) holds; the same symmetry breaking as the right-hand passing of social navigation
    and ORCA's preference for one side.

    Attributes:
        gain: size of the turn relative to ``|u_i|``, per neighbour in the way.
        reach: neighbours closer than ``reach r_s`` count (> 1).
        slow_speed: robots slower than this (m/s) count as stopped, fully at rest.
    """

    gain: float = 2.0
    reach: float = 5.0
    slow_speed: float = 0.1

    def __post_init__(self) -> None:
        check_number("RightHandRule.gain", self.gain, minimum=0.0)
        check_number("RightHandRule.reach", self.reach, minimum=1.0, strict=True)
        check_positive("RightHandRule.slow_speed", self.slow_speed)

    def __call__(
        self, sensed: Sensed, u_nominal: np.ndarray, params: CBFParams, radius: float | None, compute="auto"
    ) -> np.ndarray:
        size = norm(u_nominal)
        heading = u_nominal / np.maximum(size, 1e-12)[..., None]
        reach = self.reach * params.r_s
        away = np.clip((norm(sensed.goal_offset) - reach) / params.r_s, 0.0, 1.0)
        slow = np.clip(1.0 - self._speed(sensed, heading) / self.slow_speed, 0.0, 1.0) * away
        active = np.flatnonzero((slow * size).reshape(-1) > 0.0)  # only slow robots away from their goal
        turn = np.zeros(u_nominal.shape)
        flat = turn.reshape(-1, 2)
        compiled = self._grid_turn(sensed, heading, params.r_s, radius, active, compute) if on_grid(sensed) else None
        if compiled is not None:
            flat[active] = compiled
        else:  # (robots, N) pairs at a time, or (robots, about 100 candidates) on the grid: bounded memory
            block = max(1, _PAIRS_PER_BLOCK // (128 if on_grid(sensed) else u_nominal.shape[1]))
            for start in range(0, active.size, block):
                rows = active[start : start + block]
                flat[rows] = self._turn(sensed, heading, params.r_s, radius, rows)
        return u_nominal + (self.gain * size * slow)[..., None] * turn

    def _cutoff(self, r_s: float, radius: float | None) -> float:
        """How far the rule looks on the grid: ``reach r_s``, or the sensing radius if smaller."""
        return self.reach * r_s if radius is None else min(radius, self.reach * r_s)

    def _grid_turn(self, sensed: Sensed, heading, r_s: float, radius: float | None, active: np.ndarray, compute):
        """:meth:`_turn` of every robot ``active`` at once on the back end's compiled kernel
        (:meth:`~cbf_marl.backends.base.Backend.liveness_turn`: the same formulas in one pass
        over the grid, no candidate lists); None where the back end has none."""
        if sensed.v_noise is not None:
            return None  # (the kernel reads the true velocities)
        if not active.size:
            return np.zeros((0, 2))
        env, robot = np.divmod(active, sensed.positions.shape[1])
        return backends.resolve(compute).liveness_turn(
            sensed.positions, sensed.velocities, heading.reshape(-1, 2)[active], env, robot,
            cutoff=self._cutoff(r_s, radius), radius=np.inf if radius is None else float(radius), reach=self.reach,
            r_s=r_s, move_speed=self._move_speed(),
        )  # fmt: skip

    def _speed(self, sensed: Sensed, heading: np.ndarray) -> np.ndarray:
        """``(B, N)`` the speed that counts as moving: ``|v_i|``."""
        return norm(sensed.v_self)

    def _blocks(self, sensed: Sensed, env: np.ndarray, robot: np.ndarray, cand, n: np.ndarray) -> np.ndarray | float:
        """``(R, K)`` how much each neighbour ``cand`` (``(R, K)`` indices, or None: every robot) in
        the way of robot ``(env, robot)`` counts, ``n`` the sensed directions to them: 1 for every
        one, or with a :meth:`_move_speed` :func:`~cbf_marl._formulas.blocking` of its sensed velocity."""
        move_speed = self._move_speed()
        if move_speed <= 0.0:
            return 1.0
        # (R, N, 2) the neighbours' velocities as robot i senses them, or (R, K, 2) the grid's candidates'
        v_nb = sensed.velocities[env] if cand is None else sensed.velocities[env[:, None], cand]
        if sensed.v_noise is not None:  # (the grid only without noise)
            v_nb = v_nb + sensed.v_noise[env, robot]
        return blocking(v_nb[..., 0], v_nb[..., 1], n[..., 0], n[..., 1], move_speed)

    def _turn(self, sensed: Sensed, heading, r_s: float, radius: float | None, active: np.ndarray) -> np.ndarray:
        """``(R, 2)`` ``sum_j w(d_ij) max(0, n_ij . heading_i) blocks_ij R n_ij`` of the robots
        ``active`` (flat indices ``e N + i``), from what each senses, in numpy: O(R N) memory, or
        above :data:`DENSE_MAX` robots without noise O(R K) over the grid's candidates."""
        n_agents = sensed.positions.shape[1]
        env, robot = np.divmod(active, n_agents)
        cand = valid = None
        if on_grid(sensed):
            cand, valid = near_candidates(sensed.positions, env, robot, self._cutoff(r_s, radius))
            p_rel = sensed.positions[env[:, None], cand] - sensed.positions[env, robot][:, None, :]  # (R, K, 2)
        else:
            p_rel = sensed.positions[env] - sensed.positions[env, robot][:, None, :]  # (R, N, 2)
            if sensed.p_noise is not None:
                p_rel = p_rel + sensed.p_noise[env, robot]
        d = norm(p_rel)
        if cand is None:
            d[np.arange(active.size), robot] = np.inf  # not itself
        else:  # (near_candidates leaves the robot itself out)
            d = np.where(valid, d, np.inf)
        if radius is not None:
            d = np.where(d <= radius, d, np.inf)
        n = p_rel / np.where(np.isfinite(d) & (d > 0.0), d, 1.0)[..., None]
        h = heading.reshape(-1, 2)[active][:, None, :]
        blocks = self._blocks(sensed, env, robot, cand, n)
        push = turn_gain(n[..., 0], n[..., 1], h[..., 0], h[..., 1], turn_weight(d, self.reach, r_s), blocks)
        return np.einsum("rj,rjk->rk", push, right_of(n))

    def _move_speed(self) -> float:
        """The speed below which a neighbour blocks fully (:func:`~cbf_marl._formulas.blocking`);
        0: every neighbour in the way counts fully (the plain rule)."""
        return 0.0


@dataclass(frozen=True)
class Roundabout(RightHandRule):
    """The right-hand rule, kept on while a robot slides round a crowd, and turned only by
    neighbours that block.

    Two changes to :class:`RightHandRule` (same turn, same safety argument):

    - *slow* is measured as progress toward the goal, ``v_i . u_i / |u_i|``, not as speed: a robot
      that slides sideways round a crowd (fast, but not toward its goal) keeps turning right, so
      the roundabout the rule starts keeps turning instead of stalling each time a robot picks up
      speed; a robot moving toward its goal is left alone, as before.
    - a neighbour in the way counts only as much as it *blocks*: when it stands
      (``clip(1 - |v_j| / move_speed, 0, 1)``) or comes toward the robot
      (``clip(-v_j . n_ij / move_speed, 0, 1)``), the two added and capped at 1; a neighbour that
      moves across or away (a crossing flow, a leader) clears the way by itself, and turning for
      it only lengthens the path.

    It is the rotational ("gyroscopic") steering of Chang, Shadden, Marsden and Olfati-Saber
    ("Collision avoidance for multiple agent systems", CDC 2003) applied to the reference of a
    CBF-QP, gated by Grover, Liu and Sycara's deadlock condition, and the roundabout of Wang,
    Ames and Egerstedt's consistent perturbations; robots use what they sense (neighbours'
    positions and velocities within the sensing radius, their own velocity and goal direction).

    Attributes:
        gain, reach, slow_speed: as :class:`RightHandRule` (defaults 4, 5, 0.1 m/s).
        move_speed: a neighbour slower than this counts as standing, one coming toward the robot
            at this speed fully blocks (m/s).
    """

    gain: float = 4.0
    move_speed: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive("Roundabout.move_speed", self.move_speed)

    def _speed(self, sensed: Sensed, heading: np.ndarray) -> np.ndarray:
        return np.einsum("...k,...k->...", sensed.v_self, heading)

    def _move_speed(self) -> float:
        return self.move_speed


def point_segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(...)`` the distance from the points ``q (..., 2)`` to the segments ``[a, b]``."""
    a, b = a - q, b - q
    return distance(*segment_nearest(a[..., 0], a[..., 1], b[..., 0], b[..., 1]))


def segments_distance(p: np.ndarray, g: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(...)`` the distance between the segments ``[p, g]`` and ``[a, b]`` (0 where they cross):
    the least of the four end-to-segment distances unless they cross."""
    ends = np.minimum(
        np.minimum(point_segment_distance(p, a, b), point_segment_distance(g, a, b)),
        np.minimum(point_segment_distance(a, p, g), point_segment_distance(b, p, g)),
    )
    return np.where(_crosses(p, g, a, b), 0.0, ends)


def _cross(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    return u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]


def _crosses(p, g, a, b) -> np.ndarray:
    """Whether the segments ``[p, g]`` and ``[a, b]`` cross (strictly)."""
    s1, s2 = _cross(g - p, a - p), _cross(g - p, b - p)
    s3, s4 = _cross(b - a, p - a), _cross(b - a, g - a)
    return (s1 * s2 < 0.0) & (s3 * s4 < 0.0)


def tangent_direction(offset: np.ndarray, radius: np.ndarray, side: np.ndarray) -> np.ndarray:
    """``(..., 2)`` the unit direction from a robot that passes a disc of ``radius`` whose centre
    is at ``offset`` from it: along the tangent to the disc, on the left of the centre for
    ``side = +1`` (the disc on the robot's right) and on the right for ``-1``; inside the disc,
    across the direction to the centre (sliding round it)."""
    d = np.maximum(norm(offset), 1e-12)
    angle = np.arcsin(np.minimum(1.0, radius / d)) * side
    c, s = np.cos(angle), np.sin(angle)
    ux, uy = offset[..., 0] / d, offset[..., 1] / d
    return np.stack([c * ux - s * uy, s * ux + c * uy], axis=-1)


def detour_directions(positions, goals, obstacles, clearance: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each robot heads to get round the obstacle that blocks its straight path.

    The straight segment to the goal is *blocked* by an obstacle when it comes closer to it than
    ``clearance + margin / 2``. Of the blocking obstacles the nearest to the robot counts: a disc
    is passed with the discs it forms a cluster with (:func:`disc_clusters`), along the outermost
    tangent to them grown by ``clearance + margin``, the shorter way round (left on a tie); a
    segment (a wall) round the *open* end (:func:`closed_ends`) that makes the shorter path to the
    goal, along the tangent to a disc of ``clearance + margin`` round that end, on the
    side away from the wall. A robot follows the tangent until its goal is in sight, so it never
    stops at a waypoint. The arena's box never blocks (the goals are inside it).

    Returns ``(direction (B, N, 2), blocked (B, N))``; the direction is the goal's where not blocked.
    """
    offset = goals - positions
    direction = offset / np.maximum(norm(offset), 1e-12)[..., None]
    best = np.full(positions.shape[:-1], np.inf)
    chosen = direction.copy()
    block, grown = clearance + 0.5 * margin, clearance + margin
    closed, labels = _static_map(obstacles, clearance, grown)
    if len(obstacles.circles):
        chosen, best = _round_discs(positions, goals, offset, direction, obstacles.circles, labels, block, grown)
    n_circles = len(obstacles.circles)
    gaps = obstacles.distances(positions) if len(obstacles.segments) else None
    for k, ((x0, y0, x1, y1), (shut_a, shut_b)) in enumerate(zip(obstacles.segments, closed, strict=True)):
        if shut_a and shut_b:
            continue  # no way round this wall (its other side is reached through another gap, or not)
        a, b = np.array([x0, y0]), np.array([x1, y1])
        hit = segments_distance(positions, goals, a, b) < block
        gap = gaps[..., n_circles + k]
        take = hit & (gap < best)
        via_a = norm(a - positions) + norm(goals - a) + (np.inf if shut_a else 0.0)
        via_b = norm(b - positions) + norm(goals - b) + (np.inf if shut_b else 0.0)
        end = np.where((via_a <= via_b)[..., None], a, b)
        rest = np.where((via_a <= via_b)[..., None], b, a)  # the wall goes on from the end toward it
        to_end = end - positions
        side = np.where(_cross(to_end, rest - end) <= 0.0, 1.0, -1.0)  # the wall on the robot's right: left
        chosen = np.where(take[..., None], tangent_direction(to_end, np.full(gap.shape, grown), side), chosen)
        best = np.where(take, gap, best)
    return chosen, np.isfinite(best)


def closed_ends(obstacles, clearance: float) -> np.ndarray:
    """``(L, 2)`` whether each end of each segment is closed: no robot fits between it and another
    obstacle (closer than ``2 clearance`` to the box's walls, another segment or a disc), like a
    wall built against the arena's side."""
    n_segments = len(obstacles.segments)
    if not n_segments:
        return np.zeros((0, 2), dtype=bool)
    near = obstacles.distances(obstacles.segments.reshape(-1, 2))  # (2 L, rows): each end to each obstacle
    near[np.arange(2 * n_segments), len(obstacles.circles) + np.arange(n_segments).repeat(2)] = np.inf  # not its own
    return (near.min(axis=-1) < 2.0 * clearance).reshape(n_segments, 2)


@functools.lru_cache(maxsize=32)
def _static_map(obstacles, clearance: float, grown: float) -> tuple[np.ndarray, np.ndarray]:
    """What a detour needs of the (static) obstacles, made once per map, not every step:
    :func:`closed_ends` and the discs' :func:`disc_clusters`."""
    labels = disc_clusters(obstacles.circles, grown) if len(obstacles.circles) else np.zeros(0, dtype=np.intp)
    return closed_ends(obstacles, clearance), labels


def disc_clusters(circles: np.ndarray, grown: float) -> np.ndarray:
    """``(K,)`` a label per disc: discs whose grown copies (radius ``+ grown``) overlap, directly
    or through others, share one (no robot passes between them, so a detour goes round all)."""
    centres, radii = circles[:, :2], circles[:, 2] + grown
    touch = norm(centres[:, None] - centres[None]) < radii[:, None] + radii[None]
    reach = touch | np.eye(len(circles), dtype=bool)
    for _ in range(max(1, int(np.ceil(np.log2(max(len(circles), 2)))))):  # transitive closure
        reach = (reach.astype(np.int64) @ reach.astype(np.int64)) > 0
    return np.argmax(reach, axis=1)  # the lowest-numbered disc of each cluster


def _round_discs(positions, goals, offset, direction, circles, labels, block, grown):
    """The discs' part of :func:`detour_directions`: ``(direction, gap to the nearest blocking
    disc)``. The robot goes round the cluster (:func:`disc_clusters`) of the nearest blocking
    disc the shorter way: along the outermost tangent to its discs on the side that turns the
    least from the goal's direction (left on a tie)."""
    centres = circles[:, :2]
    rel = centres - positions[..., None, :]  # (B, N, K, 2)
    gap = norm(rel) - circles[:, 2]
    hit = point_segment_distance(centres, positions[..., None, :], goals[..., None, :]) < circles[:, 2] + block
    gap_hit = np.where(hit, gap, np.inf)
    nearest = np.argmin(gap_hit, axis=-1)
    best = np.take_along_axis(gap_hit, nearest[..., None], axis=-1)[..., 0]
    member = labels == labels[nearest][..., None]  # (B, N, K): the discs of the nearest one's cluster
    radius = np.broadcast_to(circles[:, 2] + grown, gap.shape)
    ways, turns = [], []
    for side in (1.0, -1.0):  # the outermost tangent of the cluster on each side, and its turn
        tangents = tangent_direction(rel, radius, side)
        angle = side * np.arctan2(_cross(direction[..., None, :], tangents),
                                  np.einsum("...k,...jk->...j", direction, tangents))  # fmt: skip
        outer = np.argmax(np.where(member, angle, -np.inf), axis=-1)
        ways.append(np.take_along_axis(tangents, outer[..., None, None], axis=-2)[..., 0, :])
        turns.append(np.take_along_axis(angle, outer[..., None], axis=-1)[..., 0])
    way = np.where((turns[0] <= turns[1])[..., None], ways[0], ways[1])  # the shorter way round
    return np.where(np.isfinite(best)[..., None], way, direction), best


def turned_toward(u: np.ndarray, frm: np.ndarray, to: np.ndarray) -> np.ndarray:
    """``u`` rotated by the angle that takes the unit vector ``frm`` to the unit vector ``to``."""
    c = np.einsum("...k,...k->...", frm, to)
    s = _cross(frm, to)
    return np.stack([c * u[..., 0] - s * u[..., 1], s * u[..., 0] + c * u[..., 1]], axis=-1)


@dataclass(frozen=True)
class Detour(Roundabout):
    """The roundabout, with each robot's nominal input first turned round the obstacle that
    blocks its straight path to the goal.

    A robot whose segment to its goal passes an obstacle (a disc or a wall of the scenario's
    map, :attr:`Sensed.obstacles`) closer than its clearance plus ``margin r_s / 2`` asks its QP
    for its nominal input rotated from the goal's direction to :func:`detour_directions`: along
    the tangent past the nearest blocking obstacle, round a wall's nearer end (a doorway's
    edge), until the goal is in sight. Then the roundabout turns it right of the neighbours
    that block it. Only the reference changes: the rows, and with them Theorem 2-O's
    guarantee, are the scheme's. Without obstacles it is :class:`Roundabout`.

    Attributes:
        gain, reach, slow_speed, move_speed: as :class:`Roundabout`.
        margin: how far outside the clearance a detour passes, in ``r_s``.
    """

    margin: float = 0.5

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive("Detour.margin", self.margin)

    def __call__(
        self, sensed: Sensed, u_nominal: np.ndarray, params: CBFParams, radius: float | None, compute="auto"
    ) -> np.ndarray:
        obstacles = sensed.obstacles
        if obstacles is not None and (len(obstacles.circles) or len(obstacles.segments)):
            goal = sensed.goal_offset / np.maximum(norm(sensed.goal_offset), 1e-12)[..., None]
            way, blocked = detour_directions(
                sensed.positions, sensed.goals, obstacles, obstacles.clearance(params), self.margin * params.r_s
            )
            u_nominal = np.where(blocked[..., None], turned_toward(u_nominal, goal, way), u_nominal)
        return super().__call__(sensed, u_nominal, params, radius, compute)


register(
    "right_hand",
    RightHandRule(),
    summary="slow robots turn right of the neighbours in their way (a roundabout)",
    source="Wang, Ames, Egerstedt 2017 (consistent perturbation); Grover, Liu, Sycara (deadlock condition)",
)
register(
    "roundabout",
    Roundabout(),
    summary="robots that make no progress turn right of the neighbours that block them (a lasting roundabout)",
    source="Chang, Shadden, Marsden, Olfati-Saber 2003 (gyroscopic steering); Wang, Ames, Egerstedt 2017",
)
register(
    "detour",
    Detour(),
    summary="the roundabout, with the reference first turned round the obstacle (or wall end) in the way",
    source="tangent-bug navigation (Kamon, Rivlin, Rimon 1998) on the reference of a CBF-QP; the roundabout",
)


def cells(schemes, methods) -> list[tuple[str, str]]:
    """``(scheme, method)`` of every filter scheme with every liveness method; the unfiltered
    baseline ``"none"``, the centralized QP (the reference) and ORCA (not a filter) only as they are."""
    alone = ("none", "centralized", "orca")
    return [(scheme, m) for scheme in schemes for m in methods if m == "none" or scheme not in alone]


def reference(
    name: str, sensed: Sensed, u_nominal: np.ndarray, params: CBFParams, radius: float | None, compute="auto"
) -> np.ndarray:
    """The reference input of every robot under the method ``name``; ``compute`` (a
    :data:`~cbf_marl.COMPUTES` name or back end) runs the built-in rules' grid path (a method
    registered as a plain callable is called without it)."""
    method = get(name).reference
    if isinstance(method, RightHandRule):
        return method(sensed, u_nominal, params, radius, compute)
    return method(sensed, u_nominal, params, radius)


__all__ = [
    "Detour", "Liveness", "RightHandRule", "Roundabout", "cells", "detour_directions", "get", "names", "reference",
    "register", "right_of",
]  # fmt: skip
