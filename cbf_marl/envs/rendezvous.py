"""The rendezvous task as a PettingZoo ``ParallelEnv``: the batch-of-one view of the engine."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec, parallel_to_aec_wrapper

from cbf_marl import cbf
from cbf_marl._validation import check_choice
from cbf_marl.cbf import nearest_distance, norm
from cbf_marl.engine import RendezvousEngine, RewardWeights, StepResult
from cbf_marl.errors import InvalidArgumentError, MissingDependencyError
from cbf_marl.report import ShieldReport
from cbf_marl.scenarios import Scenario, make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, ShieldOutput

INFO_FORMATS = ("nested", "flat")
"""How a shielded env reports (:meth:`RendezvousEnv.install_shield`)."""
# fmt: skip


class RendezvousEnv(ParallelEnv, EzPickle):
    """## Description

    N second-order robots (1) in the plane gather at one goal, as in Etchu et al. Robots are
    double integrators ``m p'' = u`` under a zero-order hold of length ``dt``. Each robot sees
    only what a real robot can sense: relative positions and velocities of its neighbours and
    its own velocity. Wrap the env in :class:`cbf_marl.wrappers.SafetyFilter` to project every
    action through the robot's decentralized CBF QP.

    Agents are ``robot_0 ... robot_{N-1}``; in ``paper_1d`` and ``robot_experiment`` they are
    ordered left to right (``robot_1`` is the centre robot).

    ## Action Space

    ``Box(-action_bound, action_bound, (2,), float32)`` per agent: the input ``u`` (force, an
    acceleration when m = 1), applied as given, never clipped. Actions outside the space,
    non-finite actions and wrong shapes raise :class:`cbf_marl.InvalidArgumentError`. The
    :class:`~cbf_marl.wrappers.SafetyFilter` checks the policy's actions against the space and
    may then apply filtered inputs outside it (Theorem 2's brake can be large).

    | Num | Action | Min | Max |
    |-----|--------|-----|-----|
    | 0 | u_x | -action_bound | action_bound |
    | 1 | u_y | -action_bound | action_bound |

    ## Observation Space

    ``Box(-inf, inf, (4 + 5 K,), float32)`` per agent, K = ``k_neighbors`` nearest sensed robots:

    | Index | Observation | Unit |
    |-------|-------------|------|
    | 0-1 | goal - p_i | m |
    | 2-3 | v_i (own velocity) | m/s |
    | 4 + 5k + (0-1) | p_j - p_i of the k-th nearest neighbour (sensed) | m |
    | 4 + 5k + (2-3) | v_j - v_i of the k-th nearest neighbour (sensed) | m/s |
    | 4 + 5k + 4 | 1 if that neighbour exists, else 0 (then the row is zeros) | - |
    | 4 + 5K + 3o + (0-1) | with obstacles: offset to the o-th nearest obstacle's nearest point (o < 3) | m |
    | 4 + 5K + 3o + 2 | 1 (that obstacle exists) | - |

    ``state()`` is ``(state_space.shape[0],)`` float64, for centralized critics: every position
    (N x 2, row-major), every velocity (N x 2), every robot's goal (N x 2) in the scenarios with
    per-robot goals (``antipodal_swap``, ``random_goals``, ``crossing_flows``; ``6N + 1`` in all),
    then the step count (``4N + 1`` in the rendezvous scenarios), then the obstacles where the
    scenario has them (``Obstacles.state()``: discs ``x, y, r``, segments ``x0, y0, x1, y1``, the box).

    ## Rewards

    Per robot per step: ``progress * (decrease of |goal - p_i|) - effort * |u_i|^2 dt
    - collision * [another robot closer than r_s]``, weights from ``reward_weights``
    (defaults 1, 0.01, 1).

    ## Starting State

    The scenario's initial state with seeded Gaussian perturbations (perturbed states with two
    robots closer than r_s are resampled). ``reset(options={"positions": (N, 2),
    "velocities": (N, 2)})`` sets an explicit state; one with robots closer than r_s raises
    :class:`cbf_marl.UnsafeStateError`. ``"goals": (N, 2)`` sets every robot's goal (the
    scenarios with per-robot goals, ``antipodal_swap``, ``random_goals`` and
    ``crossing_flows``, draw or place them otherwise; the paper's share one goal).

    ## Episode End

    Truncation after ``max_cycles`` steps; there are no terminations (no robot drops out, so
    parameter sharing works). ``infos[agent]["success"]`` says whether every robot is within
    the scenario's success radius of the goal and slower than its success speed.

    ## Arguments

    - ``scenario``: ``"paper_2d"`` (default), ``"paper_1d"``, ``"robot_experiment"`` or a
      :class:`cbf_marl.scenarios.Scenario`.
    - ``n_agents``, ``max_cycles``: override the scenario's.
    - ``k_neighbors``: K, default 6.
    - ``action_bound``: bound of the action space; None (default) takes the scenario's
      :attr:`~cbf_marl.scenarios.Scenario.default_action_bound` (paper_2d: 5, the others: 1);
      ``np.inf`` for an unbounded space.
    - ``reward_weights``: :class:`cbf_marl.engine.RewardWeights`.
    - ``render_mode``: None, ``"rgb_array"`` or ``"human"`` (pygame window).
    - ``compute``: ``"auto"`` (default), ``"numpy"`` or ``"numba"`` (see :data:`cbf_marl.COMPUTES`).
    - any scenario field by keyword, e.g. ``radius=2.0``, ``gamma=5.0``, ``position_noise=0.02``.

    ## Infos

    ``goal_distance``, ``nearest_distance`` (m: the closest approach to another robot over the
    step, between the samples too), ``collision`` (bool: that approach is below ``r_s`` to
    round-off), ``cost`` (float: 1.0 on a step where the robot collides, else 0.0, the per-agent
    safety cost that safe-RL libraries read beside the reward; :func:`~cbf_marl.wrappers.with_cost`
    returns it as the 6-tuple of Safety-Gymnasium), ``success`` (bool) and ``step`` (int): plain
    Python types, no wall-clock values. With a shield installed (by
    :class:`~cbf_marl.wrappers.SafetyFilter`) also ``infos[agent]["cbf"]``.

    ## Shield

    :meth:`install_shield` makes every step of this env go through a
    :class:`~cbf_marl.shield.CBFShield`: the actions are the policy's nominal inputs, checked
    against the action space, and the robots get the filtered inputs. The shield is part of the
    env's state: ``copy.deepcopy``, ``pickle`` and ``cloudpickle`` re-create the env (EzPickle)
    with the same shield, so a copy filters as the original does (a copy starts unreset).

    ## Version History

    - v0: initial release.
    """

    metadata: dict[str, Any] = {
        "name": "rendezvous_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 20,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | Scenario = "paper_2d",
        *,
        n_agents: int | None = None,
        max_cycles: int | None = None,
        k_neighbors: int = 6,
        action_bound: float | None = None,
        reward_weights: RewardWeights | None = None,
        render_mode: str | None = None,
        compute: str = "auto",
        **scenario_params,
    ):
        EzPickle.__init__(
            self,
            scenario,
            n_agents=n_agents,
            max_cycles=max_cycles,
            k_neighbors=k_neighbors,
            action_bound=action_bound,
            reward_weights=reward_weights,
            render_mode=render_mode,
            compute=compute,
            **scenario_params,
        )
        if n_agents is not None:
            scenario_params["n_agents"] = n_agents
        if max_cycles is not None:
            scenario_params["max_cycles"] = max_cycles
        self.scenario = make_scenario(scenario, **scenario_params)
        if render_mode is not None:
            check_choice("render_mode", render_mode, self.metadata["render_modes"])
        if action_bound is None:
            action_bound = self.scenario.default_action_bound
        if isinstance(action_bound, bool) or not (
            isinstance(action_bound, (int, float, np.integer, np.floating)) and action_bound > 0
        ):
            raise InvalidArgumentError(f"action_bound must be a number > 0 (inf: unbounded), got {action_bound!r}")
        self.render_mode = render_mode
        self.action_bound = float(action_bound)
        self._bound_float32 = float(np.float32(self.action_bound))  # what the float32 space holds
        self.engine = RendezvousEngine(
            self.scenario, 1, k_neighbors=k_neighbors, reward_weights=reward_weights, compute=compute
        )
        self._shielded = ShieldedEngine(self.engine, None)
        self._info_format = "nested"
        self._start_h = np.full((1, self.scenario.n_agents), np.inf)
        self.possible_agents = [f"robot_{i}" for i in range(self.scenario.n_agents)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        obs_space = spaces.Box(-np.inf, np.inf, (self.engine.obs_dim,), np.float32)
        act_space = spaces.Box(-self.action_bound, self.action_bound, (2,), np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, (self.engine.state_dim,), np.float64)
        self.flagged = np.zeros(self.scenario.n_agents, dtype=bool)
        self._trail: list[np.ndarray] = []
        self._window = None
        self._seeded = False

    # ------------------------------------------------------------------ the shield

    def install_shield(self, shield: CBFShield, *, infos: str = "nested") -> None:
        """Filter every step of this env through ``shield`` (see the class docstring).

        ``infos``: ``"nested"`` (``infos[agent]["cbf"]``, a dict) or ``"flat"`` (``cbf_*`` keys
        in ``infos[agent]``, every value a number or bool, the same keys at reset and step: for
        clients that turn infos into tensors, such as TorchRL).

        Raises:
            InvalidArgumentError: ``shield`` is not a CBFShield, or this env already has one.
        """
        if not isinstance(shield, CBFShield):
            raise InvalidArgumentError(f"shield must be a CBFShield, got {type(shield).__name__}")
        if self._shielded.shield is not None:
            raise InvalidArgumentError("this env already has a shield (it is wrapped in a SafetyFilter already)")
        self._info_format = check_choice("infos", infos, INFO_FORMATS)
        self._shielded = ShieldedEngine(self.engine, shield)

    @property
    def shield(self) -> CBFShield | None:
        """The installed :class:`~cbf_marl.shield.CBFShield`, or None."""
        return self._shielded.shield

    @property
    def stats(self):
        """This episode's totals (:class:`cbf_marl.stats.ShieldStats`, batch of one)."""
        return self._shielded.stats

    @property
    def last_output(self) -> ShieldOutput | None:
        """The shield's output of the last step (None before the first or without a shield)."""
        return self._shielded.last

    def __getstate__(self) -> dict:
        state = EzPickle.__getstate__(self)
        state["shield"] = self.shield
        state["info_format"] = self._info_format
        return state

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        shield = state.pop("shield", None)
        info_format = state.pop("info_format", "nested")
        EzPickle.__setstate__(self, state)
        if shield is not None:
            self.install_shield(shield, infos=info_format)

    # max_cycles lives on the engine (parallel_api_test sets it on the env)
    @property
    def max_cycles(self) -> int:
        return self.engine.max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self.engine.max_cycles = int(value)

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ reset / step

    def reset(self, seed: int | None = None, options: dict | None = None):
        if options is not None and not isinstance(options, dict):
            raise InvalidArgumentError(f"options must be a dict or None, got {type(options).__name__}")
        options = options or {}
        unknown = sorted(set(options) - {"positions", "velocities", "goals"})
        if unknown:  # PettingZoo's API test passes an unknown option: warn, as gymnasium does, never ignore silently
            warnings.warn(
                f"options: unknown key(s) {unknown} ignored; known: 'positions', 'velocities', 'goals'",
                UserWarning,
                stacklevel=2,
            )
        if seed is None and not self._seeded:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        self._seeded = True
        self._shielded.reset(
            [seed], positions=options.get("positions"), velocities=options.get("velocities"), goals=options.get("goals")
        )
        self.agents = list(self.possible_agents)
        self.flagged[:] = False
        self._trail = [self.engine.positions[0].copy()]
        observations = self._observations()
        infos = self._infos(None)
        if self.shield is not None:
            self._add_reset_cbf_infos(infos)
        return observations, infos

    def actions_to_array(self, actions: dict) -> np.ndarray:
        """``(1, N, 2)`` inputs from an actions dict; every live agent must have one."""
        if not isinstance(actions, dict):
            raise InvalidArgumentError(f"actions must be a dict agent -> (2,) array, got {type(actions).__name__}")
        unknown = sorted(set(actions) - set(self.possible_agents))
        if unknown:
            raise InvalidArgumentError(f"actions: unknown agent(s) {unknown}; agents are {self.agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise InvalidArgumentError(f"actions: missing for agent(s) {missing}")
        agents = self.agents
        try:  # one array of every action; what is not a real (n, 2) array is named below, agent by agent
            stacked = np.array([actions[agent] for agent in agents])
        except (ValueError, TypeError):
            stacked = None
        if stacked is None or stacked.shape != (len(agents), 2) or stacked.dtype.kind not in "fiub":
            for agent in agents:
                if np.iscomplexobj(actions[agent]):
                    raise InvalidArgumentError(f"actions[{agent!r}] must be real, got {actions[agent]!r}")
            values = [np.asarray(actions[agent], dtype=np.float64) for agent in agents]
            for agent, value in zip(agents, values, strict=True):
                if value.shape != (2,):
                    raise InvalidArgumentError(f"actions[{agent!r}] must have shape (2,), got {value.shape}")
            stacked = np.stack(values) if values else np.zeros((0, 2))
        stacked = stacked.astype(np.float64, copy=False)
        finite = np.asarray(np.isfinite(stacked).all(axis=1))
        inside = np.asarray((np.abs(stacked) <= self._bound_float32).all(axis=1))  # the float32 space's bound
        if not (finite.all() and inside.all()):
            k = int(np.argmin(finite & inside))
            what = (
                "be finite"
                if not finite[k]
                else f"lie in the action space [-{self.action_bound:g}, {self.action_bound:g}]^2"
            )
            raise InvalidArgumentError(f"actions[{agents[k]!r}] must {what}, got {stacked[k].tolist()}")
        inputs = np.zeros((1, self.scenario.n_agents, 2))
        inputs[0, [self._index[agent] for agent in agents]] = stacked
        return inputs

    def step(self, actions: dict):
        if not self.agents:
            raise InvalidArgumentError("step() called on a finished episode; call reset() first")
        result, out = self._shielded.step(self.actions_to_array(actions))
        self._trail.append(self.engine.positions[0].copy())
        self._trail = self._trail[-200:]
        observations = self._observations()
        paid = result.rewards[0].tolist()
        rewards = {a: paid[i] for a, i in self._index.items()}
        terminations = dict.fromkeys(self.agents, False)
        truncated = bool(result.truncated[0])
        truncations = dict.fromkeys(self.agents, truncated)
        infos = self._infos(result)
        if out is not None:
            self.flagged[:] = ~out.result.feasible[0]
            self._add_step_cbf_infos(infos, out)
        if truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def _add_reset_cbf_infos(self, infos: dict) -> None:
        """The report of a robot with nothing to do yet, with ``min_h``: robot i's smallest ECBF
        value (8) over its pairs, and ``in_safe_set`` (``min_h >= 0``): Theorem 2's invariance
        starts from states where every pair has h >= 0."""
        engine = self.engine
        params = self.scenario.cbf if self.shield is None else self.shield.params
        self._start_h = cbf.lowest_h(engine.positions[0], engine.velocities[0], params)[None]
        bound = np.inf if self.shield is None else self.shield.input_bound(engine.n_agents)
        self._add_cbf_infos(infos, ShieldReport.at_reset(self._start_h, bound))

    def _add_step_cbf_infos(self, infos: dict, out: ShieldOutput) -> None:
        self._add_cbf_infos(infos, self._shielded.report(self._start_h))

    def _add_cbf_infos(self, infos: dict, report: ShieldReport) -> None:
        if self._info_format == "flat":
            for agent, record in zip(self.possible_agents, report.flat(0), strict=True):
                infos[agent].update(record)
        else:
            for agent, record in zip(self.possible_agents, report.nested(0), strict=True):
                infos[agent]["cbf"] = record

    def _observations(self) -> dict:
        obs = self.engine.observations()[0]
        return {a: obs[i] for a, i in self._index.items()}

    def _infos(self, result: StepResult | None) -> dict:
        engine = self.engine
        obstacles = engine.scenario.obstacles
        if result is None:
            goal = norm(engine.goals[0] - engine.positions[0])
            nearest = nearest_distance(engine.positions, compute=engine.backend)[0]
            success = bool(engine.success()[0])
            clear = None if obstacles is None else obstacles.distances(engine.positions[0]).min(axis=-1)
        else:
            goal, nearest, success = result.goal_distance[0], result.nearest_distance[0], bool(result.success[0])
            clear = None if obstacles is None else result.obstacle_distance[0]
        limit = engine.collision_limit
        step = int(engine.steps[0])
        goal, near = np.asarray(goal).tolist(), np.asarray(nearest).tolist()
        hit = [d < limit for d in near]
        if clear is not None:  # the obstacles' distance, and a collision with one counts as a collision
            clear = np.asarray(clear).tolist()
            hit_obstacle = [d < engine.obstacle_limit for d in clear]
            hit = [a or b for a, b in zip(hit, hit_obstacle, strict=True)]
        infos = {
            a: {
                "goal_distance": goal[i],
                "nearest_distance": near[i],
                "collision": hit[i],
                "cost": float(hit[i]),
                "success": success,
                "step": step,
            }
            for a, i in self._index.items()
        }
        if clear is not None:
            for a, i in self._index.items():
                infos[a]["obstacle_distance"] = clear[i]
                infos[a]["obstacle_collision"] = hit_obstacle[i]
        return infos

    def state(self) -> np.ndarray:
        return self.engine.state()[0]

    # ------------------------------------------------------------------ rendering

    def render(self):
        if self.render_mode is None:
            import gymnasium

            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from cbf_marl.render import draw_frame

        frame = draw_frame(
            self.engine.positions[0],
            self.engine.velocities[0],
            goal=self.scenario.goal,
            r_s=self.scenario.cbf.r_s,
            extent=self.scenario.extent,
            flagged=self.flagged,
            trails=self._trail,
            obstacles=self.scenario.obstacles,
        )
        if self.render_mode == "rgb_array":
            return frame
        try:
            import pygame
        except ImportError as error:
            raise MissingDependencyError("render_mode='human' needs pygame", extra="render") from error
        if self._window is None:
            pygame.init()
            self._window = pygame.display.set_mode(frame.shape[:2][::-1])
            pygame.display.set_caption("rendezvous_v0")
        surface = pygame.surfarray.make_surface(frame.swapaxes(0, 1))
        self._window.blit(surface, (0, 0))
        pygame.event.pump()
        pygame.display.flip()
        return None

    def close(self) -> None:
        if self._window is not None:
            import pygame

            pygame.display.quit()
            self._window = None


def parallel_env(**kwargs) -> RendezvousEnv:
    """The rendezvous task as a PettingZoo ``ParallelEnv`` (see :class:`RendezvousEnv`)."""
    return RendezvousEnv(**kwargs)


def raw_env(**kwargs):
    """The AEC version, without PettingZoo's order-enforcing wrapper."""
    return parallel_to_aec_wrapper(RendezvousEnv(**kwargs))


def env(**kwargs):
    """The AEC version (PettingZoo's conversion of :func:`parallel_env`)."""
    return parallel_to_aec(RendezvousEnv(**kwargs))
