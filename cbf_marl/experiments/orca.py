"""ORCA, the method users of crowd and swarm simulators pick instead of a CBF filter, on the
benchmark's episodes: ``cbf-marl benchmark --schemes ... orca`` (the ``orca`` extra).

ORCA (optimal reciprocal collision avoidance; van den Berg et al. 2011, the RVO2 library) is a
*velocity* method: every step each agent picks the velocity nearest its preferred one that keeps
it out of every neighbour's velocity obstacle for ``time_horizon`` seconds, each pair sharing
the avoidance half and half, then moves at it for the step. So the comparison is of two
different problems, and what is compared is:

- the same scenario, starts, goals (the same seeds) and episode length as every filter's row;
- ORCA's agents are **first-order**: each moves at its chosen velocity for the step (as RVO2
  does), on the engine, so the distances between the samples are measured exactly (the motion
  is a straight line per step) with the same code as the filters' rows;
- agent radius ``r_s / 2`` (two agents' discs touch at ``r_s``), the scenario's obstacles with
  ORCA's own obstacle handling (a circle as its circumscribed polygon, so ORCA sees a bigger
  obstacle, never a smaller one; the box's walls as the boundary), the robots' top speed when
  they travel alone under the PD input as ORCA's maximum speed, the preferred velocity toward
  the goal at that speed (arriving in one step when within reach);
- "no solution": the robot-steps where ORCA's linear program had no velocity inside every
  half-plane and its fallback (the least-penetrating velocity) was applied, checked on the
  half-planes RVO2 reports.

Not compared: ORCA bounds the speed but not the acceleration (its velocity may change by up to
twice the top speed in one step), and the scenario's sensing noise, delay and input limits are
not applied to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbf_marl._validation import check_count, check_positive
from cbf_marl.cbf import norm
from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import MissingDependencyError
from cbf_marl.experiments.runner import EpisodeBatch, _Record, lone_robot
from cbf_marl.scenarios import Scenario

ORCA = "orca"
"""The benchmark's name for the ORCA row."""
LP_TOL = 1e-4
"""A velocity outside one of ORCA's half-planes by more than this (m/s) came from the fallback
(RVO2 computes in float32)."""


@dataclass(frozen=True)
class OrcaOptions:
    """ORCA's parameters (RVO2's names).

    Attributes:
        neighbor_distance: agents farther than this many ``r_s`` are ignored.
        max_neighbors: at most this many nearest agents are considered.
        time_horizon: seconds ahead the agents' velocities are kept collision-free.
        time_horizon_obst: the same for obstacles.
        circle_sides: sides of the polygon a circular obstacle is given to ORCA as.
    """

    neighbor_distance: float = 5.0
    max_neighbors: int = 10
    time_horizon: float = 2.0
    time_horizon_obst: float = 2.0
    circle_sides: int = 16

    def __post_init__(self):
        for name in ("neighbor_distance", "time_horizon", "time_horizon_obst"):
            check_positive(name, getattr(self, name))
        check_count("max_neighbors", self.max_neighbors)
        check_count("circle_sides", self.circle_sides, 3)


def available() -> bool:
    """True when the RVO2 library is installed."""
    try:
        import rvo2  # noqa: F401
    except ImportError:
        return False
    return True


def require():
    """The RVO2 module, or a :class:`MissingDependencyError` that says how to install it."""
    try:
        import rvo2
    except ImportError as err:
        raise MissingDependencyError("the ORCA comparison needs the RVO2 library", extra="orca") from err
    return rvo2


def obstacle_polygons(scenario: Scenario, circle_sides: int) -> list[list[tuple[float, float]]]:
    """The scenario's obstacles as RVO2 obstacles: each circle as its circumscribed polygon
    (counterclockwise, so ORCA's obstacle contains the disc), each segment as a two-vertex
    obstacle, the box as its boundary (clockwise: RVO2 keeps agents inside it)."""
    obstacles = scenario.obstacles
    if obstacles is None:
        return []
    out = []
    scale = 1.0 / math.cos(math.pi / circle_sides)
    angles = 2.0 * math.pi * np.arange(circle_sides) / circle_sides
    for x, y, r in obstacles.circles:
        out.append([(x + r * scale * math.cos(a), y + r * scale * math.sin(a)) for a in angles])
    for x0, y0, x1, y1 in obstacles.segments:
        out.append([(x0, y0), (x1, y1)])
    if obstacles.box is not None:
        x0, y0, x1, y1 = obstacles.box
        out.append([(x0, y0), (x0, y1), (x1, y1), (x1, y0)])
    return [[(float(x), float(y)) for x, y in polygon] for polygon in out]


def preferred_velocities(positions: np.ndarray, goals: np.ndarray, top_speed: float, dt: float) -> np.ndarray:
    """Toward the goal at ``top_speed``, or the velocity that arrives in one step if slower."""
    offset = goals - positions
    distance = norm(offset)
    speed = np.minimum(top_speed, distance / dt)
    return offset * (speed / np.maximum(distance, 1e-300))[..., None]


def _fallback(sim, agent: int, velocity) -> bool:
    """True if ``velocity`` is outside one of ``agent``'s ORCA half-planes by more than
    :data:`LP_TOL` (a half-plane is the left of its line: ``det(direction, point - v) <= 0``)."""
    vx, vy = velocity
    for k in range(sim.getAgentNumORCALines(agent)):
        px, py, dx, dy = sim.getAgentORCALine(agent, k)
        if dx * (py - vy) - dy * (px - vx) > LP_TOL:
            return True
    return False


class _Episode:
    """One RVO2 simulator per episode: its agents and obstacles."""

    def __init__(self, rvo2, scenario: Scenario, top_speed: float, options: OrcaOptions, positions):
        r_s = scenario.cbf.r_s
        self.sim = rvo2.PyRVOSimulator(
            scenario.dt, options.neighbor_distance * r_s, options.max_neighbors, options.time_horizon,
            options.time_horizon_obst, 0.5 * r_s, top_speed,
        )  # fmt: skip
        for p in positions:
            self.sim.addAgent((float(p[0]), float(p[1])))
        for polygon in obstacle_polygons(scenario, options.circle_sides):
            self.sim.addObstacle(polygon)
        self.sim.processObstacles()

    def step(self, positions: np.ndarray, velocities: np.ndarray, preferred: np.ndarray):
        """ORCA's new velocity of every agent from the state, and which came from the fallback."""
        sim = self.sim
        for i, (p, v, w) in enumerate(zip(positions.tolist(), velocities.tolist(), preferred.tolist(), strict=True)):
            sim.setAgentPosition(i, tuple(p))
            sim.setAgentVelocity(i, tuple(v))
            sim.setAgentPrefVelocity(i, tuple(w))
        sim.doStep()
        chosen = np.array([sim.getAgentVelocity(i) for i in range(len(positions))])
        fell_back = np.array([_fallback(sim, i, chosen[i]) for i in range(len(positions))])
        return chosen, fell_back


def run_orca(
    scenario: Scenario,
    *,
    seeds: list[int] | np.ndarray,
    steps: int | None = None,
    options: OrcaOptions | None = None,
    compute: str = "auto",
) -> EpisodeBatch:
    """``len(seeds)`` episodes of ``scenario`` with ORCA choosing every robot's velocity (the
    starts and goals of :func:`~cbf_marl.experiments.runner.run_episodes` with the same seeds).

    The robots are first-order (each moves at ORCA's velocity for the step) on the engine, whose
    exact closest approaches, collisions, obstacle distances and success are the filters'.
    ``no_solution_steps`` and ``fallback_count`` count the robot-steps ORCA's fallback chose;
    the QP margins, corrections and costs do not exist for ORCA and are NaN or zero.
    """
    rvo2 = require()
    options = OrcaOptions() if options is None else options
    seeds = np.asarray(seeds, dtype=np.int64)
    n_envs, n_agents = int(seeds.shape[0]), scenario.n_agents
    steps = scenario.max_cycles if steps is None else int(steps)
    top_speed = lone_robot(scenario).top_speed
    engine = RendezvousEngine(scenario, n_envs, compute=compute)
    engine.reset([int(s) for s in seeds])
    episodes = [_Episode(rvo2, scenario, top_speed, options, engine.positions[b]) for b in range(n_envs)]
    record = _Record(n_envs, n_agents, steps)
    record.centralized[:] = np.nan
    record.decentralized[:] = np.nan
    record.correction[:] = np.nan
    fallbacks = np.zeros((n_envs, n_agents), dtype=np.int64)
    first = np.full((n_envs, n_agents), -1, dtype=np.int64)
    still = np.zeros((n_envs, n_agents, 2))
    for t in range(steps):
        preferred = preferred_velocities(engine.positions, engine.goals, top_speed, scenario.dt)
        chosen = np.empty_like(preferred)
        fell_back = np.empty((n_envs, n_agents), dtype=bool)
        for b, episode in enumerate(episodes):  # RVO2 runs one simulator at a time
            chosen[b], fell_back[b] = episode.step(engine.positions[b], engine.velocities[b], preferred[b])
        fallbacks += fell_back
        first[(first < 0) & fell_back] = t
        record.infeasible[:, t] = fell_back.sum(axis=-1)
        # first order: the robot takes ORCA's velocity and holds it (no input) for the step
        engine.velocities = chosen
        before = engine.positions, chosen
        result = engine.apply(still)
        record.moved(t, result, engine, before, still)
    slow = norm(engine.velocities) < scenario.success_speed
    away = norm(engine.goals - engine.positions) > scenario.goal_radius
    zeros = np.zeros(n_envs, dtype=np.int64)
    return record.episodes(
        ORCA, scenario, seeds, engine.success(), (slow & away).sum(axis=-1),
        no_solution_steps=fallbacks, first_no_solution_step=first, fallback_count=fallbacks.sum(axis=-1),
        pair_violation_steps=zeros, cost_ratio=np.zeros((n_envs, 0)), cost_steps=zeros, needless_steps=zeros.copy(),
    )  # fmt: skip


__all__ = [
    "LP_TOL", "ORCA", "OrcaOptions", "available", "obstacle_polygons", "preferred_velocities", "require", "run_orca",
]  # fmt: skip
