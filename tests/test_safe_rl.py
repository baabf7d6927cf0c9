"""The conventions safe-RL libraries expect: a per-agent cost, the six-tuple step, a global
state that carries the goals."""

import numpy as np
import pytest

from cbf_marl import rendezvous_v0
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.policies import PDPolicy
from cbf_marl.scenarios import make_scenario
from cbf_marl.wrappers import SafetyFilter, with_cost


def unfiltered_pd_episode(env):
    """PD steps of paper_2d with no filter, where every pair meets (collisions happen)."""
    pd = PDPolicy.from_env(env)
    observations, infos = env.reset(seed=0)
    yield infos
    while env.agents:
        observations, rewards, terminations, truncations, infos = env.step({a: pd(observations[a]) for a in env.agents})
        yield infos


@pytest.mark.parametrize("mode", ["bare", "nested", "flat"])
def test_cost_is_one_exactly_on_collision_steps(mode):
    env = rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=6)
    if mode != "bare":
        env = SafetyFilter(env, scheme="none", infos=mode)
    limit = env.unwrapped.engine.collision_limit
    costs = []
    for infos in unfiltered_pd_episode(env):
        for info in infos.values():
            assert info["cost"] == (1.0 if info["nearest_distance"] < limit else 0.0)
            assert info["cost"] == float(info["collision"]) and isinstance(info["cost"], float)
            costs.append(info["cost"])
    assert 0 < sum(costs) < len(costs)


def test_vec_env_slots_carry_the_same_cost():
    from cbf_marl.train.vec_env import RendezvousVecEnv

    scenario = make_scenario("paper_2d", n_agents=6)
    venv = RendezvousVecEnv(scenario, 2, scheme="none")
    venv.seed(0)
    venv.reset()
    seen = 0.0
    for _ in range(scenario.max_cycles - 1):
        u = scenario.nominal_input(venv.engine.positions, venv.engine.velocities)
        _, _, _, infos = venv.step(u.reshape(-1, 2))
        for slot in infos:
            assert slot["cost"] == float(slot["collision"])
            seen += slot["cost"]
    assert seen > 0


def test_with_cost_returns_the_six_tuple_and_changes_nothing_else():
    plain = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=6), scheme="none")
    six = with_cost(SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=6), scheme="none"))
    pd = PDPolicy.from_env(plain)
    obs_a, _ = plain.reset(seed=3)
    obs_b, _ = six.reset(seed=3)
    total = 0.0
    while plain.agents:
        actions = {a: pd(obs_a[a]) for a in plain.agents}
        obs_a, rewards_a, term_a, trunc_a, infos_a = plain.step(actions)
        obs_b, rewards_b, costs, term_b, trunc_b, infos_b = six.step(actions)
        assert costs == {a: infos_a[a]["cost"] for a in infos_a}
        assert rewards_a == rewards_b and term_a == term_b and trunc_a == trunc_b
        assert all(np.array_equal(obs_a[a], obs_b[a]) for a in obs_a)
        total += sum(costs.values())
    assert total > 0
    with pytest.raises(InvalidArgumentError, match="rendezvous_v0 parallel env"):
        with_cost(object())


def test_state_carries_the_goals_where_robots_have_their_own():
    """A centralized critic's input (the global state) changes with the goals, and only there."""
    env = rendezvous_v0.parallel_env(scenario="random_goals", n_agents=5)
    n = 5
    p, v = env.scenario.nominal_state()
    env.reset(seed=1, options={"positions": p, "velocities": v})
    first = env.state().copy()
    assert env.state_space.shape == first.shape == (6 * n + 1,)
    np.testing.assert_array_equal(first[4 * n : 6 * n], env.unwrapped.engine.goals[0].ravel())
    env.reset(seed=2, options={"positions": p, "velocities": v})  # same state, other goals
    second = env.state()
    assert not np.array_equal(first[4 * n : 6 * n], second[4 * n : 6 * n])
    np.testing.assert_array_equal(first[: 4 * n], second[: 4 * n])
    rng = np.random.default_rng(0)
    critic = rng.normal(size=(16, first.size))  # a linear critic's first layer
    assert not np.allclose(critic @ first, critic @ second)
    rendezvous = rendezvous_v0.parallel_env(scenario="paper_2d")
    rendezvous.reset(seed=0)
    assert rendezvous.state().shape == rendezvous.state_space.shape == (4 * 20 + 1,)


def test_seeded_ppo_on_the_supersuit_path_is_reproducible_and_shielded():
    """The README's SuperSuit path with PPO(..., seed=0): seedable gives SuperSuit's vector env the
    seed SB3 calls; two runs from the same seed learn the same weights, and the shield holds on
    every step PPO takes."""
    ss = pytest.importorskip("supersuit")
    sb3 = pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from cbf_marl.train import seedable

    class Closest(BaseCallback):
        def _on_step(self) -> bool:
            self.closest = min(
                getattr(self, "closest", np.inf), min(i["nearest_distance"] for i in self.locals["infos"])
            )
            return True

    def run():
        env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=4, max_cycles=60))
        venv = seedable(ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 2, base_class="stable_baselines3"))
        model = sb3.PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
        closest = Closest()
        model.learn(total_timesteps=2 * 4 * 32 * 2, callback=closest)
        weights = torch.cat([p.detach().flatten() for p in model.policy.parameters()])
        return weights, closest.closest, env.unwrapped.scenario.cbf.r_s

    first, closest, r_s = run()
    second, _, _ = run()
    assert torch.equal(first, second)
    assert closest >= r_s * (1 - 1e-10)
    with pytest.raises(InvalidArgumentError, match="SuperSuit's SB3 vector env"):
        seedable(object())


def test_intervention_penalty_subtracts_the_squared_correction():
    """SafetyFilter(intervention_penalty=lam): each reward loses lam |u - u_nom|^2, nothing else changes."""
    lam = 0.7
    plain = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=8, gamma=5.0))
    shaped = SafetyFilter(
        rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=8, gamma=5.0), intervention_penalty=lam
    )
    pd = PDPolicy.from_env(plain)
    obs_a, _ = plain.reset(seed=2)
    obs_b, _ = shaped.reset(seed=2)
    penalised = 0.0
    while plain.agents:
        actions = {a: pd(obs_a[a]) for a in plain.agents}
        obs_a, rewards_a, _, _, infos_a = plain.step(actions)
        obs_b, rewards_b, _, _, infos_b = shaped.step(actions)
        for a in rewards_a:
            correction = infos_a[a]["cbf"]["correction"]
            assert rewards_b[a] == pytest.approx(rewards_a[a] - lam * correction**2, rel=1e-12, abs=1e-12)
            assert infos_b[a]["cbf"]["correction"] == correction
            penalised += correction**2
    assert penalised > 0
    with pytest.raises(InvalidArgumentError, match="intervention_penalty"):
        SafetyFilter(rendezvous_v0.parallel_env(), intervention_penalty=-1.0)
