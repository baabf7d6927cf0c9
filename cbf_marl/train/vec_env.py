"""An SB3 ``VecEnv`` over the batched, shielded engine: every robot of every env is one slot.

Parameter sharing: ``num_envs = B x N`` slots with the same observation and action spaces;
slot ``e * N + i`` is robot ``i`` of env ``e``. Actions are the nominal inputs ``u_nom``; the
shield filters them before the engine steps. Episodes end by truncation at ``max_cycles`` for
all robots of an env together; the env then resets automatically, and each of its slots'
``infos`` carries ``terminal_observation`` and ``TimeLimit.truncated = True`` as SB3 expects.
Every slot's info is the shield's flat report (:meth:`cbf_marl.report.ShieldReport.flat`: the
``cbf_*`` keys of ``SafetyFilter(infos="flat")``) plus ``collision`` and ``cost`` (1.0 on a step
where the robot collides, else 0.0, as the PettingZoo env's); at an episode's end also ``success``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from cbf_marl._validation import check_positive
from cbf_marl.cbf import lowest_h
from cbf_marl.engine import RendezvousEngine, RewardWeights
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.scenarios import Scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params


class RendezvousVecEnv(VecEnv):
    """SB3 vectorized rendezvous with the CBF shield.

    Args:
        scenario: the scenario.
        n_envs: B, the number of rendezvous envs (``num_envs = B x N`` slots).
        scheme: shield scheme (``"none"`` trains without the shield).
        action_bound: actions are ``Box(-action_bound, action_bound, (2,))`` (SB3 clips to it).
        k_neighbors: neighbours in each observation.
        reward_weights: the dense reward's weights.
        compute: ``"auto"``, ``"numpy"`` or ``"numba"`` (engine and shield).
        discrete_time: the sampled-data rows for the scenario's ``dt`` (default) or, False, the
            paper's continuous-time rows (:func:`cbf_marl.shield.sampled_params`).
        shield_kwargs: more :class:`~cbf_marl.shield.CBFShield` arguments (solver,
            on_infeasible, neighbors, u_max, tol).

    Seeding: ``seed(s)`` makes the next reset draw env ``e``'s initial state from seed
    ``s + e``; later automatic resets continue each env's own generator, so a run is
    reproducible from its seed.
    """

    def __init__(
        self,
        scenario: Scenario,
        n_envs: int = 8,
        *,
        scheme: str = "asymmetric",
        action_bound: float = 2.0,
        k_neighbors: int = 6,
        reward_weights: RewardWeights | None = None,
        compute: str = "auto",
        discrete_time: bool = True,
        **shield_kwargs: Any,
    ):
        check_positive("action_bound", action_bound)
        self.engine = RendezvousEngine(
            scenario, n_envs, k_neighbors=k_neighbors, reward_weights=reward_weights, compute=compute
        )
        params = sampled_params(scenario.cbf, scenario.dt, discrete_time)
        self.shielded = ShieldedEngine(self.engine, CBFShield(scheme, params, compute=compute, **shield_kwargs))
        self.n_agents = scenario.n_agents
        self.n_envs_inner = n_envs
        self.render_mode = None
        obs_space = spaces.Box(-np.inf, np.inf, (self.engine.obs_dim,), np.float32)
        act_space = spaces.Box(-action_bound, action_bound, (2,), np.float32)
        super().__init__(n_envs * scenario.n_agents, obs_space, act_space)
        self._actions: np.ndarray | None = None
        self._needs_reset = True
        self._start_h = np.full((n_envs, scenario.n_agents), np.inf)

    def _env_seeds(self) -> list[int | None]:
        return [self._seeds[e * self.n_agents] for e in range(self.n_envs_inner)]

    def _reset_envs(self, env_ids: np.ndarray | None = None, seeds: list[int | None] | None = None) -> None:
        """Reset envs (all by default) and record each robot's smallest ECBF at the start."""
        self.shielded.reset(seeds, env_ids)
        engine, params = self.engine, self.shielded.shield.params  # type: ignore[union-attr]
        for e in range(self.n_envs_inner) if env_ids is None else env_ids:
            self._start_h[e] = lowest_h(engine.positions[e], engine.velocities[e], params)

    def reset(self) -> np.ndarray:
        self._reset_envs(seeds=self._env_seeds())
        self._reset_seeds()
        self._needs_reset = False
        return self.engine.observations().reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, 2):
            raise InvalidArgumentError(f"actions must have shape ({self.num_envs}, 2), got {actions.shape}")
        self._actions = actions

    def step_wait(self):
        if self._needs_reset:
            raise InvalidArgumentError("call reset() before step()")
        assert self._actions is not None
        u_nom = self._actions.reshape(self.n_envs_inner, self.n_agents, 2)
        result, out = self.shielded.step(u_nom)
        rewards = result.rewards.astype(np.float32)
        obs = self.engine.observations()
        done_envs = np.flatnonzero(result.truncated)
        infos: list[dict[str, Any]] = self.shielded.report(self._start_h).flat_slots()  # one per slot, as SB3 asks
        for slot, collided in zip(infos, result.collision.ravel().tolist(), strict=True):
            slot["collision"] = collided
            slot["cost"] = float(collided)
        if done_envs.size:
            for e in done_envs:
                for i in range(self.n_agents):
                    slot = infos[e * self.n_agents + i]
                    slot["terminal_observation"] = obs[e, i].copy()
                    slot["TimeLimit.truncated"] = True
                    slot["success"] = bool(result.success[e])
            self._reset_envs(done_envs)
            obs = self.engine.observations()
        dones = np.repeat(result.truncated, self.n_agents)
        return obs.reshape(self.num_envs, -1), rewards.reshape(-1), dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
