"""Run many seeded episodes at once on the batched engine and collect what the paper reports."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from cbf_marl.backends import Backend
from cbf_marl.cbf import norm
from cbf_marl.dynamics import step as double_integrator_step
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import Scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params


@dataclass(frozen=True)
class EpisodeBatch:
    """B episodes of one configuration (``T`` steps, ``N`` robots).

    Attributes:
        scheme, gamma: the configuration.
        seeds: ``(B,)`` seeds of the initial states.
        no_solution_steps: ``(B, N)`` steps each robot's QP had no solution.
        first_no_solution_step: ``(B, N)``, -1 if never.
        infeasible_per_step: ``(B, T)`` robots without a solution at each step.
        centralized_margin: ``(B, T)`` min over pairs of (10) with the applied inputs.
        decentralized_margin: ``(B, T)`` min over robots and rows of ``b_ij - a_ij . u_i`` with
            the applied inputs (the quantity of (42) and its counterparts; < 0 only where a
            robot's input came from ``on_infeasible``).
        min_distance_per_step: ``(B, T)`` closest pair after each step, m.
        collisions: ``(B,)`` pairs that came closer than ``r_s (1 - COLLISION_TOL)`` at any time.
        success: ``(B,)`` rendezvous reached at the end.
        time_to_rendezvous: ``(B,)`` first time (s) the success condition held, NaN if never.
        returns: ``(B, N)`` summed rewards.
        mean_correction: ``(B,)`` mean ``|u - u_nom|`` over robots and steps.
        fallback_count: ``(B,)`` robot-steps whose input came from ``on_infeasible``.
        pair_violation_steps: ``(B,)`` steps where the applied inputs broke (10) for some pair
            (lowest (10) below ``-tol``).
        cost_ratio: ``(B, S)`` the cost of decentralization on every ``cost_every``-th step
            (see :class:`~cbf_marl.stats.ShieldStats`; NaN where not comparable; ``S = 0``
            without ``cost_every``).
        cost_steps: ``(B,)`` steps measured. needless_steps: ``(B,)`` measured steps where the
            scheme corrected the input and the centralized QP did not.
        deadlocked: ``(B,)`` robots stuck at the end: slower than ``success_speed``, farther than
            the success radius from their goal, with an active row.
        dt: step length, s.
        r_s: safe distance, m.
        obstacle_collisions: ``(B,)`` robot-obstacle pairs that came closer than the obstacles'
            clearance at any time (0 without obstacles).
        min_obstacle_distance: ``(B,)`` each episode's closest approach of any robot to any
            obstacle, between the samples too (``inf`` without obstacles), m.
        mean_turn: ``(B,)`` mean ``|u_ref - u_nom|`` over robots and steps: the liveness
            method's turn of the policy's input (0 without one; None where no shield chose the
            inputs). mean_qp_correction: ``(B,)`` mean ``|u - u_ref|``: the QP's own correction
            of the reference it was asked for (``mean_correction`` without a liveness method).
    """

    scheme: str
    gamma: float
    seeds: np.ndarray
    no_solution_steps: np.ndarray
    first_no_solution_step: np.ndarray
    infeasible_per_step: np.ndarray
    centralized_margin: np.ndarray
    decentralized_margin: np.ndarray
    min_distance_per_step: np.ndarray
    collisions: np.ndarray
    success: np.ndarray
    time_to_rendezvous: np.ndarray
    returns: np.ndarray
    mean_correction: np.ndarray
    fallback_count: np.ndarray
    pair_violation_steps: np.ndarray
    cost_ratio: np.ndarray
    cost_steps: np.ndarray
    needless_steps: np.ndarray
    deadlocked: np.ndarray
    dt: float
    r_s: float
    obstacle_collisions: np.ndarray | None = None
    min_obstacle_distance: np.ndarray | None = None
    mean_turn: np.ndarray | None = None
    mean_qp_correction: np.ndarray | None = None

    @property
    def episodes(self) -> int:
        return int(self.seeds.shape[0])

    @property
    def no_solution_episodes(self) -> int:
        """Episodes with at least one no-solution robot-step (Table 3's count)."""
        return int((self.no_solution_steps.sum(axis=-1) > 0).sum())

    @property
    def infeasible_step_fraction(self) -> float:
        """Fraction of robot-steps whose QP had no solution."""
        return float(self.no_solution_steps.sum() / self.no_solution_steps.size / self.infeasible_per_step.shape[1])

    @property
    def min_distance(self) -> float:
        return float(self.min_distance_per_step.min())

    @property
    def pair_violation_fraction(self) -> float:
        """Fraction of steps where the applied inputs broke (10) for some pair."""
        return float(self.pair_violation_steps.sum() / self.infeasible_per_step.size)

    def cost_quantile(self, q: float) -> float:
        """Quantile ``q`` of the cost of decentralization over every comparable measured step of
        every episode (NaN if none)."""
        values = self.cost_ratio[np.isfinite(self.cost_ratio)]
        return float(np.quantile(values, q)) if values.size else float("nan")

    @property
    def needless_fraction(self) -> float:
        """Fraction of measured steps where the scheme corrected and the centralized QP did not
        (NaN if none measured)."""
        measured = int(self.cost_steps.sum())
        return float(self.needless_steps.sum() / measured) if measured else float("nan")


class LoneRun(NamedTuple):
    """What the robots of a scenario's unperturbed start do alone (:func:`lone_robot`)."""

    steps: int
    """Steps the slowest robot needs to reach its goal (within the success radius and slower than
    the success speed), at most 100,000."""
    top_speed: float
    """The fastest any robot goes on the way, m/s."""


def lone_robot(scenario: Scenario) -> LoneRun:
    """Every robot of ``scenario``'s unperturbed start under its nominal input, without the
    others and without a filter, until all are at their goals (at most 100,000 steps)."""
    positions, velocities = scenario.nominal_state()
    goals = scenario.nominal_goals()
    done = np.zeros(scenario.n_agents, dtype=bool)
    top = 0.0
    for t in range(100_000):
        top = max(top, float(norm(velocities).max(initial=0.0)))
        done |= (norm(goals - positions) <= scenario.goal_radius) & (norm(velocities) <= scenario.success_speed)
        if done.all():
            return LoneRun(max(t, 1), top)
        u = scenario.nominal_input(positions, velocities, goals)
        positions, velocities = double_integrator_step(positions, velocities, u, mass=scenario.cbf.mass, dt=scenario.dt)
    return LoneRun(100_000, top)


def run_episodes(
    scenario: Scenario,
    scheme: str,
    *,
    seeds: list[int] | np.ndarray,
    policy: Callable[[np.ndarray], np.ndarray] | None = None,
    initial_states: tuple[np.ndarray, np.ndarray] | None = None,
    compute: str = "auto",
    steps: int | None = None,
    progress: Callable[[int], None] | None = None,
    discrete_time: bool = True,
    **shield_options,
) -> EpisodeBatch:
    """Run ``len(seeds)`` episodes of ``scenario`` at once, every action through the shield.

    Args:
        scenario: the scenario (its ``cbf`` gives the CBF parameters).
        scheme: filter scheme (``"none"`` for unfiltered baselines).
        seeds: one seed per episode (initial-state perturbation and sensing noise).
        policy: batched policy ``(B, N, obs_dim) -> (B, N, 2)`` on the observations; None (default)
            applies the scenario's nominal PD input (1) to the true state in float64, as the paper
            does, without building observations.
        initial_states: optional ``(B, N, 2)`` positions and velocities instead of the
            scenario's (for sweeps that batch several scenarios' states).
        compute: how the arithmetic runs (:data:`cbf_marl.COMPUTES`): the engine, its per-step
            statistics and the shield.
        steps: episode length (default the scenario's ``max_cycles``).
        progress: called with 1 after every step (for progress bars).
        discrete_time: True (default): the sampled-data rows (10-D) for the scenario's ``dt``;
            False: the paper's continuous-time rows (10) (:func:`cbf_marl.shield.sampled_params`).
        shield_options: the :class:`CBFShield`'s keywords (``solver``, ``on_infeasible``,
            ``neighbors``, ``u_max``, ``tol``, ``cost_every``, ...), passed on as they are.
    """
    seeds = np.asarray(seeds, dtype=np.int64)
    n_envs = int(seeds.shape[0])
    steps = scenario.max_cycles if steps is None else int(steps)
    engine = RendezvousEngine(scenario, n_envs, compute=compute)
    params = sampled_params(scenario.cbf, scenario.dt, discrete_time)
    shield = CBFShield(scheme, params, compute=compute, **shield_options)
    shielded = ShieldedEngine(engine, shield)
    if initial_states is None:
        shielded.reset([int(s) for s in seeds])
    else:
        shielded.reset([int(s) for s in seeds], positions=initial_states[0], velocities=initial_states[1])
    record = _Record(n_envs, scenario.n_agents, steps)
    for t in range(steps):
        if policy is None:
            u_nominal = scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
        else:
            u_nominal = policy(engine.observations())
        before = engine.positions, engine.velocities  # the engine replaces these arrays, never writes into them
        result, out = shielded.step(u_nominal)
        assert out is not None  # the engine has a shield
        record.step(t, result, out, shielded, before)
        if progress is not None:
            progress(1)
    return record.batch(scheme, scenario, seeds, shielded)


class _Record:
    """What :func:`run_episodes` keeps of every step, and the :class:`EpisodeBatch` it makes."""

    def __init__(self, n_envs: int, n_agents: int, steps: int):
        self.steps = steps
        self.infeasible = np.zeros((n_envs, steps), dtype=np.int64)
        self.centralized = np.zeros((n_envs, steps))
        self.decentralized = np.zeros((n_envs, steps))
        self.closest = np.zeros((n_envs, steps))
        self.collided: set[tuple[int, int, int]] = set()  # (env, i, j), i < j: pairs closer than the limit
        self.returns = np.zeros((n_envs, n_agents))
        self.correction = np.zeros(n_envs)
        self.turn = np.zeros(n_envs)
        self.qp_correction = np.zeros(n_envs)
        self.reached = np.full(n_envs, -1, dtype=np.int64)
        self.hit_obstacles: set[tuple[int, int, int]] = set()  # (env, robot, obstacle) closer than the clearance
        self.obstacle_closest = np.full(n_envs, np.inf)

    def step(self, t: int, result, out, shielded: ShieldedEngine, before: tuple[np.ndarray, np.ndarray]) -> None:
        self.infeasible[:, t] = (~out.result.feasible).sum(axis=-1)
        self.centralized[:, t] = shielded.last_centralized
        self.decentralized[:, t] = out.margin.min(axis=-1)
        self.correction += out.correction.mean(axis=-1)
        if out.u_reference is not None:  # the liveness method turned the policy's input
            self.turn += norm(out.u_reference - out.u_nominal).mean(axis=-1)
            self.qp_correction += norm(out.u - out.u_reference).mean(axis=-1)
        else:
            self.qp_correction += out.correction.mean(axis=-1)
        self.moved(t, result, shielded.engine, before, result.applied)

    def moved(self, t: int, result, engine: RendezvousEngine, before: tuple[np.ndarray, np.ndarray], inputs) -> None:
        """What every step records of the motion: the closest approaches (exact between the
        samples, from the state ``before`` with ``inputs`` held), collisions, rewards, success."""
        sc = engine.scenario
        self.closest[:, t] = result.nearest_distance.min(axis=-1)
        if result.collision.any():
            self.collided |= _colliding_pairs(
                before, inputs, result.collision, engine.collision_limit, sc.cbf.mass, sc.dt, engine.backend
            )  # fmt: skip
        if result.obstacle_distance is not None:
            self.obstacle_closest = np.minimum(self.obstacle_closest, result.obstacle_distance.min(axis=-1))
            if result.obstacle_collision.any():
                each = sc.obstacles.held_distances(before[0], before[1], inputs, sc.cbf.mass, sc.dt, engine.backend)
                self.hit_obstacles |= set(map(tuple, np.argwhere(each < engine.obstacle_limit).tolist()))
        self.returns += result.rewards
        self.reached[(self.reached < 0) & result.success] = t + 1

    def batch(self, scheme: str, scenario: Scenario, seeds: np.ndarray, shielded: ShieldedEngine) -> EpisodeBatch:
        stats, every = shielded.stats, shielded.shield.cost_every  # type: ignore[union-attr]
        steps = self.infeasible.shape[1]
        return self.episodes(
            scheme, scenario, seeds, shielded.engine.success(), _deadlocked(shielded, scenario),
            no_solution_steps=stats.no_solution_steps.copy(),
            first_no_solution_step=stats.first_no_solution_step.copy(),
            fallback_count=stats.fallback_count.copy(),
            pair_violation_steps=stats.pair_violation_steps.copy(),
            cost_ratio=_columns(stats.cost_ratio, -(-steps // every) if every else 0),
            cost_steps=stats.cost_steps.copy(),
            needless_steps=stats.needless_steps.copy(),
            mean_turn=self.turn / steps,
            mean_qp_correction=self.qp_correction / steps,
        )  # fmt: skip

    def episodes(self, scheme, scenario, seeds, success, deadlocked, **solver_fields) -> EpisodeBatch:
        """The :class:`EpisodeBatch` of what was recorded and the fields only the method that chose
        the inputs knows (``solver_fields``: no-solution counts, fallbacks, costs)."""
        n_envs, steps = self.infeasible.shape
        collisions = np.bincount(np.array([e for e, _, _ in self.collided], dtype=np.intp), minlength=n_envs)
        return EpisodeBatch(
            scheme=scheme,
            gamma=scenario.cbf.gamma,
            seeds=seeds,
            infeasible_per_step=self.infeasible,
            centralized_margin=self.centralized,
            decentralized_margin=self.decentralized,
            min_distance_per_step=self.closest,
            collisions=collisions,
            success=success,
            time_to_rendezvous=np.where(self.reached >= 0, self.reached * scenario.dt, np.nan),
            returns=self.returns,
            mean_correction=self.correction / steps,
            deadlocked=deadlocked,
            dt=scenario.dt,
            r_s=scenario.cbf.r_s,
            obstacle_collisions=np.bincount(
                np.array([e for e, _, _ in self.hit_obstacles], dtype=np.intp), minlength=n_envs
            ),
            min_obstacle_distance=self.obstacle_closest,
            **solver_fields,
        )


def _deadlocked(shielded: ShieldedEngine, scenario: Scenario) -> np.ndarray:
    """``(B,)`` robots that are stuck now: slower than ``success_speed``, away from their goal
    (farther than the success radius) and held by an active row of their last QP."""
    engine, last = shielded.engine, shielded.last
    if last is None:
        return np.zeros(engine.n_envs, dtype=np.int64)
    slow = norm(engine.velocities) < scenario.success_speed
    away = norm(engine.goals - engine.positions) > scenario.goal_radius
    return (slow & away & (last.result.n_active > 0)).sum(axis=-1)


def _colliding_pairs(
    before: tuple[np.ndarray, np.ndarray],
    inputs: np.ndarray,
    colliding: np.ndarray,
    limit: float,
    mass: float,
    dt: float,
    backend: Backend,
) -> set[tuple[int, int, int]]:
    """``(env, i, j)`` with ``i < j`` of every pair whose closest approach over the step just taken
    (from the state ``before``, ``inputs`` held, :func:`~cbf_marl._formulas.held_squared_minimum`)
    is below ``limit``. Only the robots in ``colliding (B, N)`` (closest approach below ``limit``)
    can be in one, so only their pairs are computed: memory O(colliding robots x N), not O(B N^2)."""
    positions, velocities = before
    env_idx, robot_idx = np.nonzero(colliding)
    closest = backend.held_closest(positions, velocities, inputs, env_idx, robot_idx, limit=limit, mass=mass, dt=dt)
    hit, other = np.nonzero(closest < limit)
    first, second = np.minimum(robot_idx[hit], other), np.maximum(robot_idx[hit], other)
    return set(zip(env_idx[hit].tolist(), first.tolist(), second.tolist(), strict=True))


def _columns(samples: np.ndarray, width: int) -> np.ndarray:
    """``samples`` cut or NaN-padded to ``width`` columns (every chunk of a run alike)."""
    out = np.full((samples.shape[0], width), np.nan)
    keep = min(width, samples.shape[1])
    out[:, :keep] = samples[:, :keep]
    return out
