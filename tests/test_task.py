"""The task owns the reward: a scenario that overrides it changes the rewards every client sees,
and nothing else (the physics, the shield, the observations stay bit for bit)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from cbf_marl import rendezvous_v0
from cbf_marl.experiments import run_episodes
from cbf_marl.policies import PDPolicy
from cbf_marl.scenarios import Paper2D, RewardWeights, Transition, make_scenario
from cbf_marl.wrappers import SafetyFilter


@dataclass(frozen=True)
class SpreadOut(Paper2D):
    """Paid for speed, less half the distance moved per second: a reward unrelated to the default's."""

    def reward(self, step: Transition, weights: RewardWeights) -> np.ndarray:
        speed = np.linalg.norm(step.velocities, axis=-1)
        return speed - 0.5 * np.linalg.norm(step.positions - step.positions_before, axis=-1) / step.dt


BASE = make_scenario("paper_2d", n_agents=6, max_cycles=40)
MINE = SpreadOut(**{f: getattr(BASE, f) for f in BASE.__dataclass_fields__})


def _independent_reward(before_p, after_p, after_v, dt):
    return np.linalg.norm(after_v, axis=-1) - 0.5 * np.linalg.norm(after_p - before_p, axis=-1) / dt


def _pettingzoo(scenario):
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario=scenario), scheme="asymmetric")
    policy = PDPolicy.from_env(env)
    obs, _ = env.reset(seed=2)
    out = []
    while env.agents:
        before = env.unwrapped.engine.positions[0].copy()
        obs, rewards, _, _, infos = env.step({a: policy(obs[a]) for a in env.agents})
        engine = env.unwrapped.engine
        out.append(
            (
                np.array([rewards[a] for a in env.possible_agents]),
                np.concatenate([obs[a] for a in env.possible_agents]) if obs else None,
                [infos[a]["cbf"]["correction"] for a in env.possible_agents],
                _independent_reward(before, engine.positions[0], engine.velocities[0], scenario.dt),
            )
        )
    return out


def test_the_pettingzoo_env_pays_what_the_scenario_says_and_nothing_else_changes():
    default, mine = _pettingzoo(BASE), _pettingzoo(MINE)
    assert len(default) == len(mine) == 40
    for (r0, o0, c0, _), (r1, o1, c1, expected) in zip(default, mine, strict=True):
        np.testing.assert_allclose(r1, expected, rtol=1e-6)  # float32 rewards
        assert not np.allclose(r0, r1)
        assert c0 == c1
        if o0 is not None:
            np.testing.assert_array_equal(o0, o1)


def test_run_episodes_and_the_vec_env_use_the_scenario_reward():
    default = run_episodes(BASE, "asymmetric", seeds=[0, 1])
    mine = run_episodes(MINE, "asymmetric", seeds=[0, 1])
    np.testing.assert_array_equal(default.min_distance, mine.min_distance)
    np.testing.assert_array_equal(default.no_solution_steps, mine.no_solution_steps)
    assert not np.allclose(default.returns, mine.returns)

    pytest.importorskip("stable_baselines3")
    from cbf_marl.train.vec_env import RendezvousVecEnv

    rewards = {}
    for name, scenario in (("default", BASE), ("mine", MINE)):
        venv = RendezvousVecEnv(scenario, 2, scheme="asymmetric")
        venv.seed(0)
        venv.reset()
        engine = venv.engine
        before = engine.positions.copy()
        _, reward, _, _ = venv.step(np.full((12, 2), 0.2))
        rewards[name] = reward
        expected = _independent_reward(before, engine.positions, engine.velocities, scenario.dt).ravel()
    np.testing.assert_allclose(rewards["mine"], expected, rtol=1e-6)
    assert not np.allclose(rewards["default"], rewards["mine"])
