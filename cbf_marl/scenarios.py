"""The paper's scenarios as dataclasses, and user-defined ones.

A scenario fixes the robots, their initial state (with seeded perturbations), the nominal
PD controller, the CBF parameters, the step length and the episode length. Fields that the
paper leaves open (circle radius, perturbation sizes, rail gap, sensing noise) have the
defaults stated in their docstrings; the reproduction sweeps the ones the result depends on.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from cbf_marl._formulas import step_reward
from cbf_marl._validation import as_float_array, check_choice, check_count, check_number, check_positive
from cbf_marl.backends import Backend
from cbf_marl.cbf import nearest_distance, norm
from cbf_marl.errors import InvalidArgumentError, UnknownNameError, UnsafeStateError
from cbf_marl.params import CBFParams
from cbf_marl.sources import Obstacles

_RESAMPLE_TRIES = 1000
PERTURBATIONS = ("gaussian", "box", "position_box")
NOISES = ("gaussian", "bounded")
"""Sensing noise distributions (:attr:`Scenario.noise`)."""
"""Distributions of the initial perturbation (:attr:`Scenario.perturbation`)."""


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the default dense reward (:meth:`Scenario.reward`) of robot i at each step:

    ``progress * (|g - p_i|_before - |g - p_i|_after) - effort * |u_i|^2 dt - collision * c_i``

    where ``c_i`` is 1 while another robot is closer than ``r_s (1 - COLLISION_TOL)`` to robot i
    during the step (:func:`cbf_marl.params.collision_limit`, the definition every count uses). Weights are finite.
    """

    progress: float = 1.0
    effort: float = 0.01
    collision: float = 1.0

    def __post_init__(self) -> None:
        for name in ("progress", "effort", "collision"):
            value = getattr(self, name)
            if isinstance(value, str):  # a weight is a number, not text that holds one
                raise InvalidArgumentError(f"RewardWeights.{name} must be a finite number, got {value!r}")
            check_number(f"RewardWeights.{name}", value)


class Transition(NamedTuple):
    """One step of every env, what a task's :meth:`Scenario.reward` is computed from.
    Arrays are ``(B, N, ...)``.

    Attributes:
        positions_before, velocities_before: ``(B, N, 2)`` the state before the step.
        positions, velocities: ``(B, N, 2)`` the state after it.
        inputs: ``(B, N, 2)`` the inputs the robots received (after delay, lag, saturation).
        goals: ``(B, N, 2)`` each robot's goal.
        goal_distance_before, goal_distance: ``(B, N)`` each robot's distance to its goal.
        collision: ``(B, N)`` bool, robots closer than ``r_s (1 - COLLISION_TOL)`` to another during the step.
        dt: the step length, s.
    """

    positions_before: np.ndarray
    velocities_before: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    inputs: np.ndarray
    goals: np.ndarray
    goal_distance_before: np.ndarray
    goal_distance: np.ndarray
    collision: np.ndarray
    dt: float


def _closest(positions: np.ndarray, compute: str | Backend) -> float:
    """The smallest pair distance; dense numpy for a few robots, the grid kernel for many."""
    return float(nearest_distance(positions, compute="numpy" if len(positions) < 64 else compute).min())


def check_initial_state(
    positions: np.ndarray,
    velocities: np.ndarray,
    r_s: float,
    n_agents: int,
    rail_y: float | None = None,
    compute: str | Backend = "auto",
) -> tuple[np.ndarray, np.ndarray]:
    """Validate an explicit initial state: shapes ``(N, 2)``, finite, every distance >= r_s, and
    for robots on a rail at ``y = rail_y``, every robot on it and moving along it."""
    positions = as_float_array("positions", positions, last_dims=(2,), min_ndim=2)
    velocities = as_float_array("velocities", velocities, last_dims=(2,), min_ndim=2)
    for name, array in (("positions", positions), ("velocities", velocities)):
        if array.shape != (n_agents, 2):
            raise InvalidArgumentError(f"{name} must have shape ({n_agents}, 2), got {array.shape}")
    if rail_y is not None:
        if np.any(positions[:, 1] != rail_y):
            raise InvalidArgumentError(
                f"positions: robots on the rail need y = {rail_y:g}, got {positions[:, 1].tolist()}"
            )
        if np.any(velocities[:, 1] != 0.0):
            raise InvalidArgumentError(
                f"velocities: robots on the rail move along x only, got {velocities[:, 1].tolist()}"
            )
    closest = _closest(positions, compute)
    if closest < r_s:
        raise UnsafeStateError(f"positions: two robots start {closest:.6g} m apart, closer than r_s = {r_s:g} m")
    return positions, velocities


@dataclass(frozen=True)
class Scenario:
    """Base of every scenario. Subclasses define :meth:`nominal_state`.

    Attributes:
        n_agents: number of robots N (>= 2).
        dt: control period, s (the zero-order hold of the inputs).
        max_cycles: steps per episode (truncation).
        cbf: CBF parameters (gamma, T_c, r_s, m) the safety filter takes by default.
        k: PD position gain of the nominal input (1).
        c: PD damping of the nominal input (1).
        push: constant nominal input toward the goal, farther than ``push_deadband``.
        push_deadband: m.
        goal: the rendezvous point, m.
        position_perturbation: std of the noise added to initial positions, m.
        velocity_perturbation: std of the noise added to initial velocities, m/s.
        perturbation: its distribution (the paper says only "microrandomness"):
            ``"gaussian"`` (default), ``"box"`` (uniform in a box of the same std, half-width
            ``sqrt(3) std``, on positions and velocities) or ``"position_box"`` (the same box on
            positions only; velocities unperturbed).
        position_noise: sensing noise on relative positions, m: the std of the Gaussian noise,
            or with ``noise="bounded"`` its bound.
        velocity_noise: ... on relative velocities, m/s.
        noise: its distribution: ``"gaussian"`` (default; independent per coordinate) or
            ``"bounded"`` (uniform in the disc of radius ``position_noise`` / ``velocity_noise``,
            an interval on the rail): the bounded noise a filter can be told of
            (``CBFShield(noise_bound=...)``).
        rail: robots move only along x (noise and inputs have no y component).
        success_radius: rendezvous success needs every robot this close to the goal, m;
            None means ``r_s (1 + sqrt(N))``, room for N discs of diameter r_s.
        success_speed: ... and every robot slower than this, m/s.
        control_delay: steps between sensing and actuation: the input applied at step t was
            computed from the state of step t - k (zero inputs for the first k steps).
        actuator_lag: time constant of a first-order actuator, s (0: none): the applied input
            moves toward the commanded one by ``1 - exp(-dt / lag)`` each step, then is held.
        input_limit: saturation of the applied input, ``|u| <= input_limit`` (None: none); the
            filter does not know it (unlike ``u_max``, which adds rows to the QP).
        look_ahead: ``l > 0`` makes the robots differential-drive (unicycles with inputs
            ``(v', omega')``, :mod:`cbf_marl.unicycle`) guarded through the point ``l`` ahead of
            each axle: every position, velocity and input of the env, the filter and ``r_s``
            are the points', which the drive's inner loop makes double integrators, and the
            engine keeps each robot's heading. The bodies' axles stay at least
            :attr:`body_distance` ``= r_s - 2 l`` apart whenever the points stay ``r_s`` apart
            (needs ``l < r_s / 2``; not on the rail). 0 (default): point robots.
        obstacles: static obstacles (:class:`~cbf_marl.sources.Obstacles`: discs, walls, an arena
            box) or None. Every filter on this scenario keeps them (their rows join every
            robot's QP), the engine counts the robots that come closer than their clearance
            (``obstacle_collision``, exact between samples), and no robot may start, nor have
            its goal, that close to one.
    """

    name = "custom"

    n_agents: int = 3
    dt: float = 0.025
    max_cycles: int = 400
    cbf: CBFParams = field(default_factory=lambda: CBFParams(gamma=1.0, t_c=0.025, r_s=0.08))
    k: float = 1.0
    c: float = 0.3
    push: float = 0.0
    push_deadband: float = 0.0
    goal: tuple[float, float] = (0.0, 0.0)
    position_perturbation: float = 0.0
    velocity_perturbation: float = 0.0
    position_noise: float = 0.0
    velocity_noise: float = 0.0
    rail: bool = False
    success_radius: float | None = None
    success_speed: float = 0.05
    perturbation: str = "gaussian"
    noise: str = "gaussian"
    control_delay: int = 0
    actuator_lag: float = 0.0
    input_limit: float | None = None
    look_ahead: float = 0.0
    obstacles: Obstacles | None = None

    def __post_init__(self) -> None:
        check_count("n_agents", self.n_agents, 2)
        check_count("max_cycles", self.max_cycles)
        if not isinstance(self.cbf, CBFParams):
            raise InvalidArgumentError(f"cbf must be a CBFParams, got {type(self.cbf).__name__}")
        check_positive("dt", self.dt)
        check_positive("success_speed", self.success_speed)
        check_choice("perturbation", self.perturbation, PERTURBATIONS)
        check_choice("noise", self.noise, NOISES)
        check_count("control_delay", self.control_delay, 0, "steps")
        if self.input_limit is not None:
            check_positive("input_limit", self.input_limit)
        if self.obstacles is not None and not isinstance(self.obstacles, Obstacles):
            raise InvalidArgumentError(
                f"obstacles must be a cbf_marl.sources.Obstacles or None, got {type(self.obstacles).__name__}"
            )
        if self.success_radius is not None:
            check_positive("success_radius", self.success_radius)
        for name in (
            "k",
            "c",
            "push",
            "push_deadband",
            "position_perturbation",
            "velocity_perturbation",
            "position_noise",
            "velocity_noise",
            "actuator_lag",
        ):
            check_number(name, getattr(self, name), minimum=0.0)
        check_number("look_ahead", self.look_ahead, minimum=0.0)
        if self.look_ahead and (self.rail or not self.look_ahead < self.cbf.r_s / 2):
            raise InvalidArgumentError(
                f"look_ahead must be below r_s / 2 = {self.cbf.r_s / 2:g} m (the bodies' distance r_s - 2 l > 0) "
                f"and off the rail, got {self.look_ahead!r}{' on the rail' if self.rail else ''}"
            )
        goal = tuple(float(x) for x in np.asarray(self.goal, dtype=float).reshape(-1))
        if len(goal) != 2 or not all(map(math.isfinite, goal)):
            raise InvalidArgumentError(f"goal must be 2 finite numbers, got {self.goal!r}")
        object.__setattr__(self, "goal", goal)

    def replace(self, **changes) -> Scenario:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @property
    def body_distance(self) -> float:
        """The least distance between two robots' axles the filter guarantees, m: ``r_s`` for
        point robots, ``r_s - 2 look_ahead`` for differential-drive ones."""
        return self.cbf.r_s - 2.0 * self.look_ahead

    @property
    def goal_radius(self) -> float:
        """The rendezvous-success radius actually used, m."""
        if self.success_radius is not None:
            return self.success_radius
        return self.cbf.r_s * (1.0 + math.sqrt(self.n_agents))

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Unperturbed initial ``(positions, velocities)``, each ``(N, 2)``."""
        raise NotImplementedError

    def nominal_goals(self) -> np.ndarray:
        """``(N, 2)`` every robot's goal at the unperturbed start: :attr:`goal` for every robot
        in the rendezvous scenarios; scenarios with per-robot goals override it."""
        return np.broadcast_to(np.asarray(self.goal, dtype=np.float64), (self.n_agents, 2)).copy()

    def draw_goals(self, rng: np.random.Generator) -> np.ndarray:
        """``(N, 2)`` the goals of an episode, drawn after :meth:`initial_state` from the same
        generator (default :meth:`nominal_goals`, which draws nothing)."""
        return self.nominal_goals()

    @property
    def per_robot_goals(self) -> bool:
        """Every robot has its own goal (the scenario overrides :meth:`nominal_goals`): then the
        global state carries the goals (:meth:`cbf_marl.engine.RendezvousEngine.state`)."""
        return type(self).nominal_goals is not Scenario.nominal_goals

    @property
    def default_action_bound(self) -> float:
        """The action space's bound when the env is given none: five times the largest nominal
        (PD) input at the unperturbed start, and at least 1 (paper_2d: 5, paper_1d and
        robot_experiment: 1). Finite, as SB3, SuperSuit, RLlib and TorchRL expect, and wide
        enough for the PD input of robots that collide and scatter (measured in paper_2d under
        the symmetric scheme: up to 2.1)."""
        positions, velocities = self.nominal_state()
        largest = float(np.abs(self.nominal_input(positions, velocities, self.nominal_goals())).max(initial=0.0))
        return max(1.0, 5.0 * largest)

    def check_state(self, positions, velocities, compute: str | Backend = "auto") -> tuple[np.ndarray, np.ndarray]:
        """:func:`check_initial_state` for this scenario (its r_s, N and rail)."""
        rail_y = self.goal[1] if self.rail else None
        return check_initial_state(positions, velocities, self.cbf.r_s, self.n_agents, rail_y, compute)

    @property
    def extent(self) -> float:
        """Half-width of the square the robots live in, for rendering, m."""
        positions, _ = self.nominal_state()
        points = np.concatenate([positions, self.nominal_goals()])
        if self.obstacles is not None and self.obstacles.box is not None:  # the arena's walls in view
            x0, y0, x1, y1 = self.obstacles.box
            points = np.concatenate([points, [[x0, y0], [x1, y1]]])
        span = np.abs(points - np.asarray(self.goal)).max()
        return float(max(span, self.cbf.r_s) * 1.25 + 3 * self.position_perturbation)

    def initial_state(self, rng: np.random.Generator, compute: str | Backend = "auto") -> tuple[np.ndarray, np.ndarray]:
        """A seeded initial state: :meth:`nominal_state` plus the perturbations.

        Perturbed states with two robots closer than r_s are resampled (up to 1000 times);
        an unperturbed one that is unsafe raises :class:`UnsafeStateError`.
        """
        positions, velocities = self.nominal_state()
        if not (self.position_perturbation or self.velocity_perturbation):
            return self.check_state(positions, velocities, compute)
        axes = 1 if self.rail else 2
        shape = (self.n_agents, axes)
        for _ in range(_RESAMPLE_TRIES):
            dp = np.zeros((self.n_agents, 2))
            dv = np.zeros((self.n_agents, 2))
            if self.perturbation == "gaussian":
                dp[:, :axes] = rng.normal(0.0, self.position_perturbation, size=shape)
                dv[:, :axes] = rng.normal(0.0, self.velocity_perturbation, size=shape)
            else:  # uniform in a box of the same std: half-width sqrt(3) std
                half = math.sqrt(3.0)
                dp[:, :axes] = rng.uniform(-half, half, size=shape) * self.position_perturbation
                if self.perturbation == "box":
                    dv[:, :axes] = rng.uniform(-half, half, size=shape) * self.velocity_perturbation
            if _closest(positions + dp, compute) >= self.cbf.r_s:
                return positions + dp, velocities + dv
        raise UnsafeStateError(
            f"could not draw an initial state with every distance >= r_s = {self.cbf.r_s} in "
            f"{_RESAMPLE_TRIES} tries; reduce position_perturbation ({self.position_perturbation})"
        )

    def nominal_input(
        self, positions: np.ndarray, velocities: np.ndarray, goals: np.ndarray | None = None
    ) -> np.ndarray:
        """The nominal (PD) input of every robot from the true state, ``(..., N, 2)``, toward
        ``goals`` (``(..., N, 2)``; default :meth:`nominal_goals`)."""
        from cbf_marl.dynamics import pd_input

        goals = self.nominal_goals() if goals is None else goals
        return pd_input(
            goals - positions,
            velocities,
            k=self.k,
            c=self.c,
            push=self.push,
            deadband=self.push_deadband,
        )

    # ------------------------------------------------------------------ the task: what robots see and are paid for

    def observation_dim(self, k_neighbors: int) -> int:
        """Length of one robot's :meth:`observation` with ``k_neighbors`` neighbours."""
        return 4 + 5 * k_neighbors

    def observation(
        self, goal_offset: np.ndarray, v_self: np.ndarray, near_p: np.ndarray, near_v: np.ndarray, k_neighbors: int
    ) -> np.ndarray:
        """``(B, N, observation_dim(K))`` float32 observations from what each robot senses.

        Default: ``goal - p_i`` (2), ``v_i`` (2), then for each of its K nearest sensed
        neighbours ``p_j - p_i`` (2), ``v_j - v_i`` (2) and a presence flag (1); rows past the
        ``N - 1`` neighbours that exist are zeros. ``near_p``, ``near_v``: ``(B, N, k, 2)`` of
        the ``k = min(K, N - 1)`` nearest, nearest first (the engine finds them).
        """
        n_envs, n_agents = goal_offset.shape[:2]
        out = np.zeros((n_envs, n_agents, self.observation_dim(k_neighbors)), dtype=np.float32)
        out[..., 0:2] = goal_offset
        out[..., 2:4] = v_self
        if k_neighbors:
            present = near_p.shape[2]
            block = out[..., 4:].reshape(n_envs, n_agents, k_neighbors, 5)
            block[:, :, :present, 0:2] = near_p
            block[:, :, :present, 2:4] = near_v
            block[:, :, :present, 4] = 1.0
        return out

    def reward(self, step: Transition, weights: RewardWeights) -> np.ndarray:
        """``(B, N)`` each robot's reward for one step (default: the dense rendezvous reward of
        :class:`RewardWeights`, :func:`cbf_marl._formulas.step_reward`). Override it for a task
        of your own; ``weights`` are the env's ``reward_weights``."""
        return step_reward(
            step.goal_distance_before, step.goal_distance, step.inputs[..., 0], step.inputs[..., 1], step.collision,
            weights.progress, weights.effort, weights.collision, step.dt,
        )  # fmt: skip

    def success(self, goal_distance: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """``(B,)`` the task is done: every robot within :attr:`goal_radius` of its goal and not
        faster than :attr:`success_speed`. The engine's back end computes this default with the
        step; a scenario that overrides it is called instead."""
        near = (goal_distance <= self.goal_radius) & (norm(velocities) <= self.success_speed)
        return np.all(near, axis=-1)


def line_state(n_agents: int, half_width: float, speed: float, goal) -> tuple[np.ndarray, np.ndarray]:
    """Robots evenly on the x axis in ``[-half_width, half_width]`` around ``goal``, each moving
    toward the centre at ``speed`` (a robot at the centre at rest)."""
    x = np.linspace(-half_width, half_width, n_agents)
    positions = np.stack([x, np.zeros_like(x)], axis=-1) + np.asarray(goal)
    vx = -np.sign(x) * speed
    return positions, np.stack([vx, np.zeros_like(vx)], axis=-1)


@dataclass(frozen=True)
class Paper1D(Scenario):
    """Section 3's 1D squeeze: robots at x = -10, 0, 10 with v = 5, 0, -5 and ``u_nom = 0``.

    The paper's Table 1 with k = c = 0 (19)-(20): r_s = 0.5, gamma = 2, T_c = 0.025, m = 1,
    dt = 0.025, 320 steps. Under the symmetric scheme the centre robot (``robot_1``) loses its
    feasible inputs between t = 1.5 and 3 s (Fig. 2); under the asymmetric one never (Fig. 3).

    Attributes:
        spacing: distance of the outer robots from the centre, m (paper: 10).
        speed: speed of the outer robots toward the centre, m/s (paper: 5).
    """

    name = "paper_1d"

    n_agents: int = 3
    dt: float = 0.025
    max_cycles: int = 320
    cbf: CBFParams = field(default_factory=lambda: CBFParams(gamma=2.0, t_c=0.025, r_s=0.5))
    k: float = 0.0
    c: float = 0.0
    rail: bool = True
    spacing: float = 10.0
    speed: float = 5.0

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        return line_state(self.n_agents, self.spacing, self.speed, self.goal)


@dataclass(frozen=True)
class Paper2D(Scenario):
    """Section 5's 2D rendezvous: N robots on a circle driven by PD to its centre.

    Table 2: k = 1, c = 0.3, r_s = 0.08, m = 1, T_c = 0.025, dt = 0.025, 400 steps; the paper
    runs gamma in {0.5, 1, 5} with 100 trials each (Table 3).

    Attributes:
        radius: circle radius, m. The paper does not give it; default 1.0.
        position_perturbation: default 0.01 m ("microrandomness"; the paper gives no size).
        velocity_perturbation: default 0.01 m/s (initial velocities are this noise about 0).
    """

    name = "paper_2d"

    n_agents: int = 20
    dt: float = 0.025
    max_cycles: int = 400
    cbf: CBFParams = field(default_factory=lambda: CBFParams(gamma=1.0, t_c=0.025, r_s=0.08))
    k: float = 1.0
    c: float = 0.3
    position_perturbation: float = 0.01
    velocity_perturbation: float = 0.01
    radius: float = 1.0

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        angle = 2.0 * np.pi * np.arange(self.n_agents) / self.n_agents
        positions = self.radius * np.stack([np.cos(angle), np.sin(angle)], axis=-1) + np.asarray(self.goal)
        return positions, np.zeros((self.n_agents, 2))


@dataclass(frozen=True)
class RobotExperiment(Scenario):
    """Section 6's rail experiment: 3 robots on a line, the outer ones driven toward the centre.

    r_s = 0.4 m, T_c = 0.1, gamma = 0.3, 10 Hz control. The outer robots start at 0.3 m/s
    toward the centre with a constant nominal 0.05 m/s^2 toward it; the centre robot starts at
    rest with nominal 0. Robots sense relative positions and velocities with Gaussian noise
    (the LiDAR's). ``push_deadband`` keeps the centre robot's nominal input 0 near its start.

    Attributes:
        gap: starting distance of the outer robots from the centre robot, m (paper: not
            given; default 1.5).
        speed: initial speed of the outer robots, m/s (paper: 0.3).
        position_noise: default 0.01 m. velocity_noise: default 0.02 m/s (the paper gives none).
    """

    name = "robot_experiment"

    n_agents: int = 3
    dt: float = 0.1
    max_cycles: int = 200
    cbf: CBFParams = field(default_factory=lambda: CBFParams(gamma=0.3, t_c=0.1, r_s=0.4))
    k: float = 0.0
    c: float = 0.0
    push: float = 0.05
    push_deadband: float = 0.2
    position_noise: float = 0.01
    velocity_noise: float = 0.02
    rail: bool = True
    gap: float = 1.5
    speed: float = 0.3

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        return line_state(self.n_agents, self.gap, self.speed, self.goal)


ROBOT_PARAMS = dict(gamma=0.3, t_c=0.1, r_s=0.4)
"""Section 6's CBF parameters (the real robots): gamma = 0.3, T_c = 0.1, r_s = 0.4 m."""


def circle_toward(n_agents: int, radius: float, speed: float, centre, first: float = 0.0):
    """``(positions, velocities)`` of robots evenly on a circle of ``radius`` about ``centre``,
    from angle ``first``, each moving at ``speed`` toward the centre."""
    angle = first + 2.0 * np.pi * np.arange(n_agents) / n_agents
    out = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    return radius * out + np.asarray(centre), -speed * out


@dataclass(frozen=True)
class SectionSixRobots:
    """What the 2D scenarios of Section 6's robots share: their CBF parameters, 10 Hz, the rail
    experiment's start speed and the LiDAR's noise, and the checks of ``gap`` and ``speed``."""

    dt: float = 0.1
    cbf: CBFParams = field(default_factory=lambda: CBFParams(**ROBOT_PARAMS))
    position_perturbation: float = 0.01
    position_noise: float = 0.01
    velocity_noise: float = 0.02
    speed: float = 0.3

    def __post_init__(self) -> None:
        # the scenario's own checks first (the class this mixes into), then the layout's
        super().__post_init__()  # type: ignore[misc]
        check_positive("gap", self.gap)  # type: ignore[attr-defined]
        check_number("speed", self.speed, minimum=0.0)


@dataclass(frozen=True)
class Robot2D(SectionSixRobots, Scenario):
    """Section 6's robots in 2D, without the guide rails (the paper's stated future work):
    omni-wheel robots at 10 Hz, r_s = 0.4 m, T_c = 0.1, gamma = 0.3, the rail experiment's
    speeds, push and LiDAR noise. Robot 0 stands at the centre; the others start evenly on a
    circle of radius ``gap``, each at ``speed`` toward it with the constant push of 50 mm/s^2
    toward it (``push_deadband`` keeps robot 0's push 0): Fig. 9's squeeze, from every side.
    Success: the rendezvous (every robot within ``r_s (1 + sqrt(N))`` of the centre, slow).

    The paper gives no acceleration limit; with its ``T_c`` the brake input of Theorem 2 is
    ``6.9 v`` (``brake_gain`` 6.87 1/s at ``dt = T_c``), so a filter with ``u_max`` needs
    ``u_max >= 2.1`` m/s^2 for the start's 0.3 m/s to lie in the speed set (a smaller ``u_max``
    is refused at reset, naming the robot and the speed it allows).

    Attributes:
        gap: starting distance of the outer robots from the centre robot, m (default 1.5, as
            ``robot_experiment``).
        speed: their initial speed toward it, m/s (paper: 0.3).
    """

    name = "robot_2d"

    n_agents: int = 4
    max_cycles: int = 200
    k: float = 0.0
    c: float = 0.0
    push: float = 0.05
    push_deadband: float = 0.2
    gap: float = 1.5

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        outer_p, outer_v = circle_toward(self.n_agents - 1, self.gap, self.speed, self.goal)
        positions = np.concatenate([np.asarray(self.goal, dtype=float)[None], outer_p])
        return positions, np.concatenate([np.zeros((1, 2)), outer_v])


@dataclass(frozen=True)
class CustomScenario(Scenario):
    """A user-defined scenario from explicit initial positions and velocities ``(N, 2)``."""

    name = "custom"

    positions: tuple = ()
    velocities: tuple = ()

    def __post_init__(self) -> None:
        positions = np.asarray(self.positions, dtype=float)
        velocities = np.asarray(self.velocities, dtype=float) if len(self.velocities) else np.zeros_like(positions)
        object.__setattr__(self, "n_agents", int(positions.shape[0]) if positions.ndim == 2 else 0)
        super().__post_init__()
        positions, velocities = self.check_state(positions, velocities)
        object.__setattr__(self, "positions", tuple(map(tuple, positions)))
        object.__setattr__(self, "velocities", tuple(map(tuple, velocities)))

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.positions, dtype=float), np.array(self.velocities, dtype=float)


# ----------------------------------------------------------------------------- per-robot goals


def jittered_grid(n_agents: int, side: float, separation: float, rng: np.random.Generator) -> np.ndarray:
    """``(N, 2)`` points in the square ``[-side/2, side/2]^2``, every two at least ``separation``
    apart: N distinct cells of the ``c x c`` grid (``c = ceil(sqrt(N))``, cells of side
    ``side / c``) drawn at random, each point uniform in a box of half-width
    ``(side / c - separation) / 2`` about its cell's centre. Exact, O(N), no rejection."""
    cells = math.ceil(math.sqrt(n_agents))
    width = side / cells
    if width < separation:
        raise InvalidArgumentError(
            f"side: {n_agents} robots {separation:g} m apart need a square of side >= {cells * separation:g} m, "
            f"got {side:g}"
        )
    chosen = rng.permutation(cells * cells)[:n_agents]
    centres = (np.stack([chosen % cells, chosen // cells], axis=-1) + 0.5) * width - side / 2
    half = (width - separation) / 2
    return centres + rng.uniform(-half, half, size=(n_agents, 2))


@dataclass(frozen=True)
class GoalScenario(Scenario):
    """Base of the scenarios where every robot has its own goal (multi-robot CBF benchmarks).

    The nominal input is the PD input (1) toward each robot's goal, critically damped by
    default (k = 1, c = 2); success is every robot within ``success_radius`` of its own goal
    (default r_s) and slower than ``success_speed``. Observations carry ``goal_i - p_i``.
    """

    k: float = 1.0
    c: float = 2.0
    max_cycles: int = 600
    cbf: CBFParams = field(default_factory=lambda: CBFParams(gamma=1.0, t_c=0.025, r_s=0.08))
    position_perturbation: float = 0.01

    @property
    def goal_radius(self) -> float:
        return self.cbf.r_s if self.success_radius is None else self.success_radius


@dataclass(frozen=True)
class AntipodalSwap(GoalScenario):
    """N robots on a circle, each going to the opposite point: the standard test of multi-robot
    CBFs and ORCA. Every straight path crosses the centre at once.

    Attributes:
        radius: circle radius, m; None means ``max(1, 1.5 N r_s / pi)`` (neighbours start about
            3 r_s apart).
        position_perturbation: default 0.01 m, which breaks the symmetry of the start.
    """

    name = "antipodal_swap"

    n_agents: int = 8
    radius: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.radius is not None:
            check_positive("radius", self.radius)

    @property
    def circle_radius(self) -> float:
        """The radius used, m."""
        if self.radius is not None:
            return float(self.radius)
        return max(1.0, 1.5 * self.n_agents * self.cbf.r_s / math.pi)

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        angle = 2.0 * np.pi * np.arange(self.n_agents) / self.n_agents
        positions = self.circle_radius * np.stack([np.cos(angle), np.sin(angle)], axis=-1) + np.asarray(self.goal)
        return positions, np.zeros((self.n_agents, 2))

    def nominal_goals(self) -> np.ndarray:
        positions, _ = self.nominal_state()
        return 2.0 * np.asarray(self.goal) - positions


@dataclass(frozen=True)
class Robot2DCrossing(SectionSixRobots, GoalScenario):
    """Section 6's robots in 2D crossing: N robots evenly on a circle of radius ``gap``, each
    starting at ``speed`` toward the opposite point, its goal, with a gentle critically damped
    PD input toward it (k = 0.1, c = 0.6; the paper's robots had a constant push, which never
    stops them): every path crosses the centre. r_s = 0.4 m, T_c = 0.1, gamma = 0.3, 10 Hz, the
    LiDAR's noise (as :class:`Robot2D`). Success: every robot within r_s of its goal, slow.

    Attributes:
        gap: circle radius, m (default 3: the liveness methods act on robots farther than
            5 r_s = 2 m from their goals, so robots jammed at the centre of a smaller circle get
            no help from them).
        speed: initial speed toward the goal, m/s (default 0.3).
    """

    name = "robot_2d_crossing"

    n_agents: int = 4
    max_cycles: int = 600
    k: float = 0.1
    c: float = 0.6
    gap: float = 3.0

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        return circle_toward(self.n_agents, self.gap, self.speed, self.goal)

    def nominal_goals(self) -> np.ndarray:
        positions, _ = self.nominal_state()
        return 2.0 * np.asarray(self.goal) - positions


@dataclass(frozen=True)
class DiffDriveSwap(AntipodalSwap):
    """The antipodal swap with differential-drive robots of the Robotarium's size: unicycles with
    acceleration inputs, guarded through the point ``look_ahead`` = 0.05 m ahead of each axle
    (:mod:`cbf_marl.unicycle`), the points kept ``r_s`` = 0.25 m apart so the axles stay
    ``body_distance`` = 0.15 m apart (a GRITSbot is 0.11 m across), at 30 Hz (``dt = T_c`` =
    1/30 s) on a circle of radius 1 m.
    """

    name = "diff_drive_swap"

    dt: float = 1.0 / 30.0
    max_cycles: int = 900
    cbf: CBFParams = field(default_factory=lambda: CBFParams(gamma=1.0, t_c=1.0 / 30.0, r_s=0.25))
    look_ahead: float = 0.05
    radius: float | None = 1.0


@dataclass(frozen=True)
class DrawnGoalScenario(GoalScenario):
    """Base of the scenarios whose starts and goals are drawn anew in every episode by
    ``_draw(rng)`` (starts first, then goals, from the episode's generator)."""

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The layout of seed 0 (what ``extent`` and the default action bound are computed from)."""
        return self._draw(np.random.default_rng(0)), np.zeros((self.n_agents, 2))

    def nominal_goals(self) -> np.ndarray:
        rng = np.random.default_rng(0)
        self._draw(rng)
        return self._draw(rng)

    def initial_state(self, rng: np.random.Generator, compute: str | Backend = "auto") -> tuple[np.ndarray, np.ndarray]:
        return self.check_state(self._draw(rng), np.zeros((self.n_agents, 2)), compute)

    def draw_goals(self, rng: np.random.Generator) -> np.ndarray:
        return self._draw(rng)


@dataclass(frozen=True)
class RandomGoals(DrawnGoalScenario):
    """N robots with random starts and random goals in a square, for N from 20 to 1,000.

    Starts and goals are two independent :func:`jittered_grid` draws (every two starts, and
    every two goals, at least ``separation`` apart), new in every episode. ``sensing_radius`` is
    the neighbourhood the benchmark gives the filter (``neighbors=``); a filter made without
    one takes every robot, as the paper.

    Attributes:
        side: side of the square, m; None means ``spacing sqrt(N)`` (about one robot per
            ``spacing^2``).
        spacing: default 0.5 m.
        separation: least distance between two starts (and two goals), m; None means 2 r_s.
        sensing_radius: default 1.0 m (about 12 neighbours at the default spacing).
    """

    name = "random_goals"

    n_agents: int = 20
    side: float | None = None
    spacing: float = 0.5
    separation: float | None = None
    sensing_radius: float | None = 1.0
    position_perturbation: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive("spacing", self.spacing)
        for name in ("side", "separation", "sensing_radius"):
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name))
        jittered_grid(self.n_agents, self.square_side, self.min_separation, np.random.default_rng(0))

    @property
    def square_side(self) -> float:
        """The side used, m."""
        return float(self.side) if self.side is not None else self.spacing * math.sqrt(self.n_agents)

    @property
    def min_separation(self) -> float:
        """The separation used, m."""
        return 2.0 * self.cbf.r_s if self.separation is None else float(self.separation)

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        return jittered_grid(self.n_agents, self.square_side, self.min_separation, rng) + np.asarray(self.goal)


@dataclass(frozen=True)
class CrossingFlows(GoalScenario):
    """Two or four groups of robots crossing at right angles through the goal point.

    Each group is a block of ``ceil(sqrt(n))`` columns ``spacing`` apart, centred ``distance``
    from the crossing point on its side; its goals are the same block moved ``2 distance``
    along its direction. Two groups come from the left and from below; four from all sides.

    Attributes:
        groups: 2 or 4 (robots split as evenly as possible).
        spacing: distance between neighbours in a block, m; default 3 r_s.
        distance: start of a block's centre from the crossing point, m; None means
            ``max(1.5, 2 x block depth)``.
    """

    name = "crossing_flows"

    n_agents: int = 20
    groups: int = 2
    spacing: float | None = None
    distance: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.groups not in (2, 4) or isinstance(self.groups, bool):
            raise InvalidArgumentError(f"groups must be 2 or 4, got {self.groups!r}")
        if self.n_agents < self.groups:
            raise InvalidArgumentError(f"n_agents must be >= groups ({self.groups}), got {self.n_agents}")
        for name in ("spacing", "distance"):
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name))

    def _blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """Offsets of every robot in its block ``(N, 2)`` (x across, y along the motion) and its
        group ``(N,)``."""
        spacing = 3.0 * self.cbf.r_s if self.spacing is None else float(self.spacing)
        sizes = [len(part) for part in np.array_split(np.arange(self.n_agents), self.groups)]
        offsets, group = [], []
        for g, size in enumerate(sizes):
            columns = math.ceil(math.sqrt(size))
            index = np.arange(size)
            across = (index % columns - (columns - 1) / 2) * spacing
            along = (index // columns - (math.ceil(size / columns) - 1) / 2) * spacing
            offsets.append(np.stack([across, along], axis=-1))
            group.append(np.full(size, g))
        return np.concatenate(offsets), np.concatenate(group)

    def _layout(self) -> tuple[np.ndarray, np.ndarray]:
        offsets, group = self._blocks()
        depth = float(np.ptp(offsets[:, 1])) if len(offsets) else 0.0
        distance = max(1.5, 2.0 * depth) if self.distance is None else float(self.distance)
        angle = 0.5 * np.pi * group  # direction of motion: +x, +y, -x, -y
        heading = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        lateral = np.stack([-heading[:, 1], heading[:, 0]], axis=-1)
        local = offsets[:, :1] * lateral + offsets[:, 1:] * heading
        centre = np.asarray(self.goal)
        return centre + local - distance * heading, centre + local + distance * heading

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self._layout()[0], np.zeros((self.n_agents, 2))

    def nominal_goals(self) -> np.ndarray:
        return self._layout()[1]


def free_points(
    n_agents: int, side: float, separation: float, obstacles: Obstacles, room: float, rng: np.random.Generator
) -> np.ndarray:
    """``(N, 2)`` points of a :func:`jittered_grid` in ``[-side/2, side/2]^2`` (every two at least
    ``separation`` apart), each at least ``room`` from every obstacle: the first N of a grid of
    up to 4N candidates that are (a subset keeps the separation). Raises when fewer are free."""
    for factor in (2, 3, 4):
        count = factor * n_agents
        if side / math.ceil(math.sqrt(count)) < separation:
            break
        points = jittered_grid(count, side, separation, rng)
        free = points[(obstacles.distances(points) >= room).all(axis=-1)]
        if len(free) >= n_agents:
            return free[:n_agents]
    raise InvalidArgumentError(
        f"obstacles: fewer than {n_agents} free places {separation:g} m apart and {room:g} m from every obstacle "
        f"in a square of side {side:g} m; use fewer or smaller obstacles, or a larger side"
    )


@dataclass(frozen=True)
class Doorway(GoalScenario):
    """Two groups of N/2 robots swap sides through a doorway: a wall across the arena at x = 0
    with a gap of ``gap`` (default 3 r_s: room for one robot at a time with its clearance from
    both edges), inside a box. The classic deadlock of decentralized collision avoidance.

    Each group is a block ``spacing`` apart (default 3 r_s), centred ``distance`` from the wall;
    its goals are the other block's places mirrored, so every robot crosses. The wall and the
    box are :attr:`obstacles` (made from these fields).

    Attributes:
        gap: the doorway's width, m; None means 3 r_s.
        spacing: m; None means 3 r_s.
        distance: a block's centre from the wall, m; default 1.0.
        max_cycles: default 1200 (30 s): one robot at a time goes through.
    """

    name = "doorway"

    n_agents: int = 8
    gap: float | None = None
    spacing: float | None = None
    distance: float = 1.0
    max_cycles: int = 1200

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("gap", "spacing"):
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name))
        check_positive("distance", self.distance)
        object.__setattr__(self, "obstacles", self._walls())

    def _blocks(self) -> tuple[np.ndarray, np.ndarray]:
        spacing = 3.0 * self.cbf.r_s if self.spacing is None else float(self.spacing)
        left = self.n_agents // 2
        sizes = (left, self.n_agents - left)
        starts = []
        for side, size in zip((-1.0, 1.0), sizes, strict=True):
            rows = math.ceil(math.sqrt(size))
            index = np.arange(size)
            x = side * (self.distance + (index // rows - (math.ceil(size / rows) - 1) / 2) * spacing)
            y = (index % rows - (rows - 1) / 2) * spacing
            starts.append(np.stack([x, y], axis=-1))
        start = np.concatenate(starts) + np.asarray(self.goal)
        goal = np.concatenate([starts[0] * [-1.0, 1.0], starts[1] * [-1.0, 1.0]]) + np.asarray(self.goal)
        return start, goal

    def _walls(self) -> Obstacles:
        gap = 3.0 * self.cbf.r_s if self.gap is None else float(self.gap)
        start, _ = self._blocks()
        gx, gy = self.goal
        half_width = float(np.abs(start[:, 0] - gx).max()) + 0.5  # the box: half a metre beyond the blocks
        half_height = max(float(np.abs(start[:, 1] - gy).max()) + 0.5, 1.0)
        segments = [(gx, gy + gap / 2, gx, gy + half_height), (gx, gy - half_height, gx, gy - gap / 2)]
        return Obstacles(segments=segments, box=(gx - half_width, gy - half_height, gx + half_width, gy + half_height))

    def nominal_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self._blocks()[0], np.zeros((self.n_agents, 2))

    def nominal_goals(self) -> np.ndarray:
        return self._blocks()[1]


@dataclass(frozen=True)
class ObstacleField(DrawnGoalScenario):
    """N robots with random starts and goals among ``n_circles`` discs placed at random in a
    square (the discs seeded by ``layout_seed``, the same in every episode; starts and goals new
    in every episode, none within ``r_s`` of a disc).

    Attributes:
        side: the square's side, m; None means ``0.6 sqrt(N) + 1``.
        n_circles: discs; default 8.
        radius: the discs' largest radius, m (each uniform in [radius / 2, radius]); default 0.2.
        layout_seed: the discs' seed; default 0.
        sensing_radius: the neighbourhood the benchmark gives the filter, m; default 1.0.
    """

    name = "obstacle_field"

    n_agents: int = 20
    side: float | None = None
    n_circles: int = 8
    radius: float = 0.2
    layout_seed: int = 0
    sensing_radius: float | None = 1.0
    position_perturbation: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_count("n_circles", self.n_circles, 1)
        check_positive("radius", self.radius)
        if self.side is not None:
            check_positive("side", self.side)
        if self.radius >= self.square_side / 2:
            raise InvalidArgumentError(f"radius must be < side / 2 = {self.square_side / 2:g} m, got {self.radius:g}")
        rng = np.random.default_rng(self.layout_seed)
        half = self.square_side / 2 - self.radius
        centres = rng.uniform(-half, half, (self.n_circles, 2)) + np.asarray(self.goal)
        radii = rng.uniform(self.radius / 2, self.radius, self.n_circles)
        object.__setattr__(self, "obstacles", Obstacles(circles=np.column_stack([centres, radii])))
        self._draw(np.random.default_rng(0))  # a layout without room fails here, not in an episode

    @property
    def square_side(self) -> float:
        return float(self.side) if self.side is not None else 0.6 * math.sqrt(self.n_agents) + 1.0

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        assert self.obstacles is not None
        points = free_points(
            self.n_agents, self.square_side, 2.0 * self.cbf.r_s, self.obstacles.shifted(-np.asarray(self.goal)),
            self.cbf.r_s, rng,
        )  # fmt: skip
        return points + np.asarray(self.goal)


@dataclass(frozen=True)
class Arena(ObstacleField):
    """Random goals inside a walled box of the Robotarium's proportions (3.2 x 2), with a few
    pillars: :class:`ObstacleField` in a box (the square's side is the box's height).

    Attributes:
        n_circles: pillars; default 3. radius: their largest radius, m; default 0.15.
    """

    name = "arena"

    n_circles: int = 3
    radius: float = 0.15

    def __post_init__(self) -> None:
        super().__post_init__()
        assert self.obstacles is not None
        height = self.square_side
        width = 1.6 * height
        gx, gy = self.goal
        box = (gx - width / 2, gy - height / 2, gx + width / 2, gy + height / 2)
        object.__setattr__(self, "obstacles", Obstacles(circles=self.obstacles.circles, box=box))
        self._draw(np.random.default_rng(0))


SCENARIOS: dict[str, type[Scenario]] = {
    "paper_1d": Paper1D,
    "paper_2d": Paper2D,
    "robot_experiment": RobotExperiment,
    "robot_2d": Robot2D,
    "robot_2d_crossing": Robot2DCrossing,
    "antipodal_swap": AntipodalSwap,
    "diff_drive_swap": DiffDriveSwap,
    "random_goals": RandomGoals,
    "crossing_flows": CrossingFlows,
    "doorway": Doorway,
    "obstacle_field": ObstacleField,
    "arena": Arena,
}
GOAL_SCENARIOS: tuple[str, ...] = ("antipodal_swap", "random_goals", "crossing_flows")
"""The scenarios with per-robot goals in an open plane (``cbf-marl benchmark``)."""
OBSTACLE_SCENARIOS: tuple[str, ...] = ("doorway", "obstacle_field", "arena")
"""The scenarios with per-robot goals among static obstacles (``cbf-marl benchmark``)."""
BENCHMARK_SCENARIOS: tuple[str, ...] = GOAL_SCENARIOS + OBSTACLE_SCENARIOS
"""What ``cbf-marl benchmark --scenario`` offers."""


def make_scenario(scenario: str | Scenario = "paper_2d", **changes) -> Scenario:
    """A scenario by name (``"paper_1d"``, ``"paper_2d"``, ``"robot_experiment"``,
    ``"antipodal_swap"``, ``"random_goals"``, ``"crossing_flows"``) or object,
    with fields changed by keyword (for example ``radius=2.0`` or ``gamma=5.0``; ``gamma``,
    ``t_c``, ``r_s`` and ``mass`` change the scenario's :class:`CBFParams`)."""
    if isinstance(scenario, str):
        if scenario not in SCENARIOS:
            raise UnknownNameError(
                f"scenario must be one of {', '.join(map(repr, SCENARIOS))} or a Scenario; got {scenario!r}"
            )
        scenario = SCENARIOS[scenario]()
    elif not isinstance(scenario, Scenario):
        raise InvalidArgumentError(f"scenario must be a name or a Scenario, got {type(scenario).__name__}")
    cbf_changes = {key: changes.pop(key) for key in ("gamma", "t_c", "r_s", "mass") if key in changes}
    if cbf_changes:
        changes["cbf"] = changes.get("cbf", scenario.cbf).replace(**cbf_changes)
    known = {f.name for f in dataclasses.fields(scenario)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise InvalidArgumentError(
            f"unknown parameter(s) {unknown} for scenario {scenario.name!r}; known: {sorted(known)}"
        )
    return dataclasses.replace(scenario, **changes) if changes else scenario
