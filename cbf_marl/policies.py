"""Nominal policies that act on the env's observations."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbf_marl.dynamics import pd_input
from cbf_marl.errors import MissingDependencyError
from cbf_marl.scenarios import Scenario


@dataclass(frozen=True)
class PDPolicy:
    """The paper's nominal controller (1) ``u = k (goal - p) - c v`` on an observation, clipped
    to the action space.

    Uses the observation's first four entries (``goal - p_i`` and ``v_i``), so it works for
    one robot's ``(obs_dim,)`` observation or any batch ``(..., obs_dim)``::

        pd = PDPolicy.from_env(env)
        actions = {a: pd(obs[a]) for a in env.agents}

    Attributes:
        k, c: gains. push, deadband: the scenario's constant push toward the goal.
        bound: each component is clipped to ``[-bound, bound]``, as RL libraries clip to the
            action space (robots that collide and scatter under a weak filter ask for more than
            any fixed space holds); ``inf`` for the unclipped (1).
    """

    k: float
    c: float
    push: float = 0.0
    deadband: float = 0.0
    bound: float = np.inf

    @classmethod
    def from_scenario(cls, scenario: Scenario, bound: float | None = None) -> PDPolicy:
        """The scenario's gains, clipped to ``bound`` (None: its default action bound)."""
        bound = scenario.default_action_bound if bound is None else bound
        return cls(scenario.k, scenario.c, scenario.push, scenario.push_deadband, float(bound))

    @classmethod
    def from_env(cls, env) -> PDPolicy:
        """The gains of a (wrapped) ``rendezvous_v0`` env's scenario, clipped to its action space."""
        base = env.unwrapped
        return cls.from_scenario(base.scenario, bound=base.action_bound)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation, dtype=np.float64)
        u = pd_input(obs[..., 0:2], obs[..., 2:4], k=self.k, c=self.c, push=self.push, deadband=self.deadband)
        if self.bound == np.inf:
            return u
        return np.minimum(np.maximum(u, -self.bound), self.bound)  # np.clip's result, at half its cost


@dataclass
class RandomPolicy:
    """Uniform random inputs in ``[-bound, bound]^2`` from a seeded generator."""

    bound: float = 1.0
    seed: int | None = None

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        shape = np.asarray(observation).shape[:-1] + (2,)
        return self._rng.uniform(-self.bound, self.bound, size=shape)


def load_policy(path: str | Path) -> Callable[[np.ndarray], np.ndarray]:
    """A batched policy ``(..., obs_dim) -> (..., 2)`` from a saved SB3 model (deterministic).

    The algorithm (``"ppo"`` or ``"sac"``) comes from ``config.json`` beside the model when it
    exists. An SB3 ``model.zip`` holds pickles, and loading one runs code from it: load only
    models you made or trust.
    """
    path = Path(path)
    config_path = path.parent / "config.json"
    algo = json.loads(config_path.read_text())["algo"] if config_path.exists() else "ppo"
    try:
        from stable_baselines3 import PPO, SAC
    except ImportError as error:
        raise MissingDependencyError("loading a learned policy needs stable-baselines3", extra="train") from error

    model = (PPO if algo == "ppo" else SAC).load(path, device="cpu")

    def policy(observations: np.ndarray) -> np.ndarray:
        flat = observations.reshape(-1, observations.shape[-1])
        actions, _ = model.predict(flat, deterministic=True)
        return np.asarray(actions, dtype=np.float64).reshape(*observations.shape[:-1], 2)

    return policy
