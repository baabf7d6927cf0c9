"""The batched rendezvous engine: B copies of the N-robot task stepped at once in numpy.

Every array has the leading axis B (envs). The PettingZoo environment is the batch-of-one
view of this engine, so dynamics, observations, rewards and infos have one implementation.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cbf_marl import backends, unicycle
from cbf_marl._formulas import double_integrator
from cbf_marl._validation import as_float_array, check_count
from cbf_marl.cbf import norm
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.params import collision_limit
from cbf_marl.scenarios import RewardWeights, Scenario, Transition


class Sensed:
    """What each robot senses at the current step (with the scenario's noise).

    Attributes:
        positions, velocities: ``(B, N, 2)`` the true state the measurement was taken from.
        p_noise, v_noise: ``(B, N, N, 2)`` sensing noise on robot i's measurement of robot j,
            or None without noise.
        v_self: ``(B, N, 2)`` each robot's own velocity (from its encoders, exact).
        goals: ``(B, N, 2)`` each robot's goal.
        goal_offset: ``(B, N, 2)`` ``goal - p_i``, computed on first use.
        p_rel: ``(B, N, N, 2)`` ``p_j - p_i`` as robot i measures it (exact 0 on the diagonal),
            computed on first use.
        v_rel: ``(B, N, N, 2)`` ``v_j - v_i`` as robot i measures it, computed on first use.
        obstacles: the scenario's static obstacles (:class:`~cbf_marl.sources.Obstacles`, the
            map every robot has), or None.
    """

    def __init__(self, positions, velocities, p_noise, v_noise, goals, obstacles=None):
        self.positions = positions
        self.velocities = velocities
        self.p_noise = p_noise
        self.v_noise = v_noise
        self.v_self = velocities
        self.goals = goals
        self.obstacles = obstacles
        self._goal_offset = None
        self._p_rel = None
        self._v_rel = None

    @property
    def goal_offset(self) -> np.ndarray:
        if self._goal_offset is None:
            self._goal_offset = self.goals - self.positions
        return self._goal_offset

    @property
    def p_rel(self) -> np.ndarray:
        if self._p_rel is None:
            p_rel = self.positions[:, None, :, :] - self.positions[:, :, None, :]
            self._p_rel = p_rel if self.p_noise is None else p_rel + self.p_noise
        return self._p_rel

    @property
    def v_rel(self) -> np.ndarray:
        if self._v_rel is None:
            v_rel = self.velocities[:, None, :, :] - self.velocities[:, :, None, :]
            self._v_rel = v_rel if self.v_noise is None else v_rel + self.v_noise
        return self._v_rel


def gaussian_noise(rng: np.random.Generator, std: float, shape: tuple[int, ...]) -> np.ndarray:
    """Independent Gaussian noise of ``std`` on every coordinate."""
    return rng.normal(0.0, std, size=shape)


def bounded_noise(rng: np.random.Generator, bound: float, shape: tuple[int, ...]) -> np.ndarray:
    """Noise uniform in the ball of radius ``bound`` (the last axis: 1 or 2 coordinates): never
    longer than ``bound``."""
    if shape[-1] == 1:
        return rng.uniform(-bound, bound, size=shape)
    angle = rng.uniform(0.0, 2.0 * np.pi, size=shape[:-1])
    radius = bound * np.sqrt(rng.uniform(0.0, 1.0, size=shape[:-1]))
    return radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)


class StepResult(NamedTuple):
    """Per-step outputs, ``(B, N)`` unless noted."""

    rewards: np.ndarray
    goal_distance: np.ndarray
    nearest_distance: np.ndarray
    collision: np.ndarray
    success: np.ndarray  #: (B,) every robot within the success radius of the goal and slow
    truncated: np.ndarray  #: (B,) the episode reached max_cycles
    applied: np.ndarray  #: (B, N, 2) the inputs the robots received (after delay, lag, saturation)
    obstacle_distance: np.ndarray | None = None  #: (B, N) closest approach to any obstacle over the step (None: none)
    obstacle_collision: np.ndarray | None = None  #: (B, N) ... closer than the obstacles' clearance


class RendezvousEngine:
    """B rendezvous episodes of one scenario.

    Args:
        scenario: the scenario (robots, dynamics, initial states, noise).
        n_envs: batch size B.
        k_neighbors: neighbours K in each observation.
        reward_weights: weights of the dense reward.
        compute: ``"auto"``, ``"numpy"`` or ``"numba"`` for the per-step distances (see
            :data:`cbf_marl.COMPUTES`).

    Observation of robot i (float32, ``4 + 5 K`` values): ``goal - p_i`` (2), ``v_i`` (2), then
    for each of its K nearest sensed neighbours ``p_j - p_i`` (2), ``v_j - v_i`` (2) and a presence
    flag (1); rows past the ``N - 1`` neighbours that exist are zeros.
    """

    def __init__(
        self,
        scenario: Scenario,
        n_envs: int = 1,
        *,
        k_neighbors: int = 6,
        reward_weights: RewardWeights | None = None,
        compute: str = "auto",
    ):
        if not isinstance(scenario, Scenario):
            raise InvalidArgumentError(f"scenario must be a Scenario, got {type(scenario).__name__}")
        check_count("n_envs", n_envs)
        check_count("k_neighbors", k_neighbors, 0)
        self.scenario = scenario
        self.n_envs = int(n_envs)
        self.n_agents = scenario.n_agents
        self.k_neighbors = int(k_neighbors)
        if reward_weights is not None and not isinstance(reward_weights, RewardWeights):
            raise InvalidArgumentError(
                f"reward_weights must be a RewardWeights or None, got {type(reward_weights).__name__}"
            )
        self.reward_weights = reward_weights or RewardWeights()
        self.backend = backends.resolve(compute)
        self.compute = self.backend.name
        self.max_cycles = scenario.max_cycles
        shape = (self.n_envs, self.n_agents, 2)
        self.goals = np.broadcast_to(scenario.nominal_goals(), shape).copy()
        self.positions = np.zeros(shape)
        self.velocities = np.zeros(shape)
        self.steps = np.zeros(self.n_envs, dtype=np.int64)
        self._rngs = [np.random.default_rng() for _ in range(self.n_envs)]
        # the actuators (scenario.control_delay, actuator_lag): commands in flight, lagged output
        self._commands = np.zeros((self.n_envs, scenario.control_delay, self.n_agents, 2))
        self._actuator = np.zeros(shape)
        self._sensed: Sensed | None = None
        self.headings = np.zeros(shape[:2])
        """``(B, N)`` each robot's heading, rad (``look_ahead > 0``: differential-drive robots; else 0)."""

    # ------------------------------------------------------------------ sizes

    OBSTACLE_POINTS = 3
    """Obstacles in each robot's observation (where the scenario has them): the nearest ones' points."""

    @property
    def obstacle_points(self) -> int:
        """How many obstacles each observation shows (0 without obstacles)."""
        obstacles = self.scenario.obstacles
        return 0 if obstacles is None else min(self.OBSTACLE_POINTS, obstacles.n_rows)

    @property
    def obs_dim(self) -> int:
        """Length of one robot's observation: the scenario's, then 3 per obstacle shown."""
        return self.scenario.observation_dim(self.k_neighbors) + 3 * self.obstacle_points

    @property
    def obstacle_limit(self) -> float:
        """A robot collides with an obstacle when its closest approach over a step is below this:
        the obstacles' clearance ``r_o (1 - COLLISION_TOL)`` (``inf`` without obstacles)."""
        obstacles = self.scenario.obstacles
        return np.inf if obstacles is None else collision_limit(obstacles.clearance(self.scenario.cbf))

    @property
    def collision_limit(self) -> float:
        """Robots closer than this (m) at any time of a step collide: ``r_s (1 - COLLISION_TOL)``,
        the one definition (:func:`cbf_marl.params.collision_limit`)."""
        return collision_limit(self.scenario.cbf.r_s)

    @property
    def state_dim(self) -> int:
        """Length of :meth:`state`: positions (N x 2), velocities (N x 2), the goals (N x 2, only
        where the scenario has per-robot goals), the headings (N, differential-drive robots only),
        then the step count, then the obstacles."""
        obstacles = self.scenario.obstacles
        extra = 0 if obstacles is None else obstacles.state().size
        headings = self.n_agents if self.scenario.look_ahead else 0
        return (6 if self.scenario.per_robot_goals else 4) * self.n_agents + headings + 1 + extra

    # ------------------------------------------------------------------ reset

    def reset(
        self,
        seeds: list[int | None] | None = None,
        env_ids: np.ndarray | list[int] | None = None,
        *,
        positions: np.ndarray | None = None,
        velocities: np.ndarray | None = None,
        goals: np.ndarray | None = None,
    ) -> None:
        """Reset some envs (all by default) to seeded initial states or to a given state.

        Args:
            seeds: one seed per reset env (None keeps that env's generator going).
            env_ids: which envs to reset.
            positions, velocities: explicit initial state, ``(N, 2)`` for every reset env or
                ``(len(env_ids), N, 2)`` one per env (validated: finite, every distance >= r_s,
                else :class:`UnsafeStateError`).
            goals: explicit per-robot goals, ``(N, 2)`` or ``(len(env_ids), N, 2)`` (default: the
                scenario's, drawn after the state from the env's generator).
        """
        ids = np.arange(self.n_envs) if env_ids is None else np.asarray(env_ids, dtype=np.intp)
        # copy on write: the state arrays are never changed in place but here, so what sense()
        # handed out (and a ShieldOutput's lazy rows) keeps the state it was taken from
        self.positions, self.velocities, self.goals = self.positions.copy(), self.velocities.copy(), self.goals.copy()
        if seeds is not None and len(seeds) != len(ids):
            raise InvalidArgumentError(f"seeds must have one entry per reset env ({len(ids)}), got {len(seeds)}")
        explicit = None
        if positions is not None or velocities is not None:
            if positions is None:
                raise InvalidArgumentError("positions must be given with velocities")
            positions = np.asarray(positions, dtype=float)
            if velocities is None:
                velocities = np.zeros_like(positions)
            velocities = np.asarray(velocities, dtype=float)
            if positions.ndim == 3:  # one state per reset env
                if positions.shape[0] != len(ids) or velocities.shape != positions.shape:
                    raise InvalidArgumentError(
                        f"positions and velocities must have shape ({len(ids)}, {self.n_agents}, 2) for "
                        f"{len(ids)} reset envs, got {positions.shape} and {velocities.shape}"
                    )
                pairs = zip(positions, velocities, strict=True)
                explicit = [self.scenario.check_state(p, v, self.backend) for p, v in pairs]
            else:
                explicit = [self.scenario.check_state(positions, velocities, self.backend)] * len(ids)
        if goals is not None:
            goals = as_float_array("goals", goals, last_dims=(2,), min_ndim=2)
            if goals.shape not in ((self.n_agents, 2), (len(ids), self.n_agents, 2)):
                raise InvalidArgumentError(
                    f"goals must have shape ({self.n_agents}, 2) or ({len(ids)}, {self.n_agents}, 2), got {goals.shape}"
                )
            goals = np.broadcast_to(goals, (len(ids), self.n_agents, 2))
        for slot, env in enumerate(ids):  # resets are rare; each env keeps its own generator
            if seeds is not None and seeds[slot] is not None:
                self._rngs[env] = np.random.default_rng(seeds[slot])
            if explicit is None:
                self.positions[env], self.velocities[env] = self.scenario.initial_state(self._rngs[env], self.backend)
            else:
                self.positions[env], self.velocities[env] = explicit[slot]
            self.goals[env] = self.scenario.draw_goals(self._rngs[env]) if goals is None else goals[slot]
        if self.scenario.obstacles is not None:  # no start, and no goal, within an obstacle's clearance
            self.scenario.obstacles.check_start(self.positions[ids], self.scenario.cbf)
            self.scenario.obstacles.check_start(self.goals[ids], self.scenario.cbf, what="goals")
        if self.scenario.look_ahead:  # differential drive: along the start's velocity, else toward the goal
            self.headings = self.headings.copy()
            self.headings[ids] = unicycle.initial_headings(self.velocities[ids], self.goals[ids] - self.positions[ids])
        self.steps[ids] = 0
        self._commands[ids] = 0.0
        self._actuator[ids] = 0.0
        self._sensed = None
        self._goal_distance = norm(self.goals - self.positions)

    # ------------------------------------------------------------------ sensing

    def sense(self) -> Sensed:
        """What every robot senses now (one noise draw per step, shared by the observation and
        the safety filter)."""
        if self._sensed is None:
            sc = self.scenario
            p_noise = v_noise = None
            if sc.position_noise or sc.velocity_noise:
                p_noise, v_noise = self._noise(sc.position_noise), self._noise(sc.velocity_noise)
            self._sensed = Sensed(self.positions, self.velocities, p_noise, v_noise, self.goals, sc.obstacles)
        return self._sensed

    def ahead(self) -> tuple[np.ndarray, np.ndarray]:
        """``(positions, velocities)``, each ``(B, N, 2)``: the state the next command will meet,
        the present state advanced by the ``control_delay`` commands already in flight (through
        the same saturation and rail as when they are applied); the present state without a
        delay. Exact where the actuator has no lag (``actuator_lag`` 0): what
        ``CBFShield(predict_delay=True)`` puts its rows on (Theorem 2-K, docs/guarantees.md)."""
        sc = self.scenario
        positions, velocities = self.positions, self.velocities
        for step in range(sc.control_delay):  # k steps, each one array operation over envs and robots
            inputs = self._physical(self._commands[:, step])
            positions, velocities = double_integrator(positions, velocities, inputs, sc.cbf.mass, sc.dt)
        return positions, velocities

    def sense_ahead(self) -> Sensed:
        """:meth:`sense` on the state of :meth:`ahead` (this step's noise draw, on the predicted
        relative states), or :meth:`sense` itself without a delay."""
        sensed = self.sense()
        if not self.scenario.control_delay:
            return sensed
        positions, velocities = self.ahead()
        return Sensed(positions, velocities, sensed.p_noise, sensed.v_noise, self.goals, self.scenario.obstacles)

    def _noise(self, size: float) -> np.ndarray:
        """``(B, N, N, 2)`` one draw of the scenario's noise of ``size`` (its std, or its bound)
        on every robot's measurement of every other robot."""
        n = self.n_agents
        dims = 1 if self.scenario.rail else 2
        noise = np.zeros((self.n_envs, n, n, 2))
        if size:
            # one generator per env keeps a batched run equal to B separate envs
            draw = bounded_noise if self.scenario.noise == "bounded" else gaussian_noise
            noise[..., :dims] = np.stack([draw(rng, size, (n, n, dims)) for rng in self._rngs])
            noise[:, np.arange(n), np.arange(n)] = 0.0
        return noise

    def observations(self) -> np.ndarray:
        """``(B, N, obs_dim)`` float32 observations: the scenario's
        :meth:`~cbf_marl.scenarios.Scenario.observation` of what each robot senses, with its
        ``K`` nearest sensed neighbours found here."""
        sensed = self.sense()
        k = self.k_neighbors
        present = min(k, self.n_agents - 1)
        order = self.backend.k_nearest(self.positions, present) if k and sensed.p_noise is None else None
        if order is not None:  # O(N k) memory: no (B, N, N) arrays
            rows = np.arange(self.n_envs)[:, None, None]
            near_p = self.positions[rows, order] - self.positions[:, :, None, :]
            near_v = self.velocities[rows, order] - self.velocities[:, :, None, :]
        elif k:
            n = self.n_agents
            p_rel = sensed.p_rel
            dist = p_rel[..., 0] * p_rel[..., 0] + p_rel[..., 1] * p_rel[..., 1]
            dist[:, np.arange(n), np.arange(n)] = np.inf
            order = np.argsort(dist, axis=-1, kind="stable")[..., :present]
            rows, robots = np.arange(self.n_envs)[:, None, None], np.arange(n)[None, :, None]
            near_p = p_rel[rows, robots, order]
            near_v = sensed.v_rel[rows, robots, order]
        else:
            near_p = near_v = np.zeros((self.n_envs, self.n_agents, 0, 2))
        observed = self.scenario.observation(sensed.goal_offset, sensed.v_self, near_p, near_v, k)
        if not self.obstacle_points:
            return observed
        # the nearest obstacles' points relative to the robot, nearest first, each with a 1
        points = self.scenario.obstacles.nearest_points(self.positions)
        order = np.argsort(np.sum(points * points, axis=-1), axis=-1, kind="stable")[..., : self.obstacle_points]
        rows, robots = np.arange(self.n_envs)[:, None, None], np.arange(self.n_agents)[None, :, None]
        nearest = points[rows, robots, order]
        block = np.concatenate([nearest, np.ones((*nearest.shape[:-1], 1))], axis=-1)
        return np.concatenate([observed, block.reshape(self.n_envs, self.n_agents, -1).astype(np.float32)], axis=-1)

    def state(self) -> np.ndarray:
        """``(B, state_dim)`` float64 global state (for centralized critics): positions (N x 2,
        row-major: ``x_0, y_0, x_1, ...``), velocities (N x 2), every robot's goal (N x 2) where
        the scenario has per-robot goals (:attr:`~cbf_marl.scenarios.Scenario.per_robot_goals`;
        the rendezvous point is the same in every episode, so the rendezvous scenarios leave it
        out), the headings (N) of differential-drive robots (``look_ahead > 0``), then the step
        count, then, in a scenario with obstacles, the obstacles
        (:meth:`~cbf_marl.sources.Obstacles.state`: every disc ``x, y, r``, every segment
        ``x0, y0, x1, y1``, the box ``x_min, y_min, x_max, y_max``)."""
        parts = [self.positions.reshape(self.n_envs, -1), self.velocities.reshape(self.n_envs, -1)]
        if self.scenario.per_robot_goals:
            parts.append(self.goals.reshape(self.n_envs, -1))
        if self.scenario.look_ahead:
            parts.append(self.headings)
        parts.append(self.steps[:, None].astype(np.float64))
        if self.scenario.obstacles is not None:  # the obstacles, the same in every env (Obstacles.state)
            layout = self.scenario.obstacles.state()
            parts.append(np.broadcast_to(layout, (self.n_envs, layout.size)))
        return np.concatenate(parts, axis=-1)

    # ------------------------------------------------------------------ stepping

    def check_inputs(self, inputs: np.ndarray) -> np.ndarray:
        """Validate ``(B, N, 2)`` finite inputs; returns a float64 array."""
        inputs = as_float_array("actions", inputs, last_dims=(2,), min_ndim=3)
        if inputs.shape != self.positions.shape:
            raise InvalidArgumentError(f"actions must have shape {self.positions.shape}, got {inputs.shape}")
        return inputs

    def step(self, inputs: np.ndarray) -> StepResult:
        """Apply ``inputs (B, N, 2)`` for one step ``dt`` (exactly as given, no clipping)."""
        return self.apply(self.check_inputs(inputs))

    def apply(self, inputs: np.ndarray) -> StepResult:
        """:meth:`step` with inputs already checked (float64, ``(B, N, 2)``, finite): the shield's.

        The engine steps the physics (the back end's :meth:`~cbf_marl.backends.base.Backend.advance`)
        and measures distances and collisions; the scenario (the task) computes the rewards and
        success (:meth:`~cbf_marl.scenarios.Scenario.reward`, :meth:`~cbf_marl.scenarios.Scenario.success`).
        """
        sc = self.scenario
        inputs = self._actuate(inputs)
        after = self.backend.advance(
            self.positions, self.velocities, inputs, self.goals,
            mass=sc.cbf.mass, dt=sc.dt, goal_radius=sc.goal_radius, success_speed=sc.success_speed,
        )  # fmt: skip
        if not after.finite.all():
            envs = np.flatnonzero(~after.finite).tolist()
            raise InvalidArgumentError(
                f"actions: the inputs (largest |u| = {float(np.abs(inputs).max()):.3g}) drove the state of "
                f"env(s) {envs[:10]} to infinity at step {int(self.steps.max()) + 1}; the step was not taken"
            )
        before = self.positions, self.velocities, self._goal_distance
        if sc.look_ahead:  # the heading follows the point's velocity through the step
            self.headings = unicycle.heading_after(self.headings, before[1], inputs / sc.cbf.mass, sc.look_ahead, sc.dt)
        self.positions, self.velocities = after.positions, after.velocities
        self.steps += 1
        self._sensed = None
        nearest = after.nearest  # the closest approach between the samples, not only at them
        if nearest is None:
            nearest = self.backend.nearest_held(
                before[0], before[1], inputs, after.positions, mass=sc.cbf.mass, dt=sc.dt
            )
        collision = nearest < self.collision_limit
        obstacle_distance = obstacle_collision = None
        if sc.obstacles is not None:  # the exact closest approach to each obstacle between the samples
            obstacle_distance = sc.obstacles.held_nearest(
                before[0], before[1], inputs, after.positions, sc.cbf.mass, sc.dt, self.backend
            )
            obstacle_collision = obstacle_distance < self.obstacle_limit
            collision = collision | obstacle_collision
        transition = Transition(
            before[0], before[1], after.positions, after.velocities, inputs, self.goals,
            before[2], after.goal_distance, collision, sc.dt,
        )  # fmt: skip
        success = after.success if self._default_success else sc.success(after.goal_distance, after.velocities)
        self._goal_distance = after.goal_distance
        return StepResult(
            rewards=sc.reward(transition, self.reward_weights),
            goal_distance=after.goal_distance,
            nearest_distance=nearest,
            collision=collision,
            success=success,
            truncated=self.steps >= self.max_cycles,
            applied=inputs,
            obstacle_distance=obstacle_distance,
            obstacle_collision=obstacle_collision,
        )

    @property
    def _default_success(self) -> bool:
        """The scenario keeps :meth:`Scenario.success`, which the back end computes with the step."""
        return type(self.scenario).success is Scenario.success

    def _actuate(self, commands: np.ndarray) -> np.ndarray:
        """What the robots receive for ``commands``: delayed by ``control_delay`` steps, through
        a first-order lag of time constant ``actuator_lag``, saturated at ``input_limit``."""
        sc = self.scenario
        inputs = commands
        if sc.control_delay:
            inputs = self._commands[:, 0].copy()
            self._commands[:, :-1] = self._commands[:, 1:]
            self._commands[:, -1] = commands
        if sc.actuator_lag:
            self._actuator += (1.0 - np.exp(-sc.dt / sc.actuator_lag)) * (inputs - self._actuator)
            inputs = self._actuator.copy()
        return self._physical(inputs)

    def axles(self) -> np.ndarray:
        """``(B, N, 2)`` the robots' bodies: the axles ``look_ahead`` behind the points (the
        positions themselves for point robots)."""
        if not self.scenario.look_ahead:
            return self.positions
        return unicycle.axle_of(self.positions, self.headings, self.scenario.look_ahead)

    def drive_inputs(self, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(a, alpha)``, each ``(B, N)``: the differential drive's ``(v', omega')`` that give the
        points the inputs ``inputs (B, N, 2)`` now (:func:`cbf_marl.unicycle.unicycle_input`)."""
        if not self.scenario.look_ahead:
            raise InvalidArgumentError("drive_inputs: the scenario's robots are points (look_ahead 0)")
        w = inputs / self.scenario.cbf.mass
        return unicycle.unicycle_input(w, self.velocities, self.headings, self.scenario.look_ahead)

    def _physical(self, inputs: np.ndarray) -> np.ndarray:
        """What the hardware makes of the actuator's output: saturated at ``input_limit``, and
        along the rail only (``rail``: no y input)."""
        sc = self.scenario
        if sc.input_limit is not None:
            size = norm(inputs)
            inputs = inputs * np.minimum(1.0, sc.input_limit / np.maximum(size, 1e-300))[..., None]
        if sc.rail:
            inputs = inputs.copy()
            inputs[..., 1] = 0.0
        return inputs

    def success(self, goal_distance: np.ndarray | None = None) -> np.ndarray:
        """``(B,)`` the scenario's success on the current state (every robot at its goal and slow)."""
        if goal_distance is None:
            goal_distance = norm(self.goals - self.positions)
        return self.scenario.success(goal_distance, self.velocities)
