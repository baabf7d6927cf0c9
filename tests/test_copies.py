"""The shield on every path that copies, pickles, wraps or vectorizes the env.

The filter lives in the env at the bottom of the stack, so whatever re-creates the env
(EzPickle) re-creates the shield; these tests hold every such path to the guarantee: every pair
stays >= r_s - 1e-6 under PD at gamma = 5, and the copy's trajectory equals the original's.
"""

import copy
import pickle

import cloudpickle
import numpy as np
import pytest
from helpers import pd_episode
from pettingzoo.utils.wrappers import BaseParallelWrapper

from cbf_marl import InvalidArgumentError, rendezvous_v0
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine
from cbf_marl.wrappers import SafetyFilter

R_S = 0.08  # paper_2d
DIP = 1e-6  # the zero-order hold's allowance below r_s


def shielded_paper_2d(**env_kwargs):
    return SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0, **env_kwargs), scheme="asymmetric")


def test_unfiltered_pd_collides():
    """The premise the other tests rest on: without the shield these robots come closer than r_s."""
    _, closest = pd_episode(rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0))
    assert closest < R_S / 2


COPIES = {
    "deepcopy": copy.deepcopy,
    "pickle": lambda env: pickle.loads(pickle.dumps(env)),
    "cloudpickle": lambda env: cloudpickle.loads(cloudpickle.dumps(env)),
}


@pytest.mark.parametrize("how", list(COPIES))
@pytest.mark.parametrize("used", [False, True])
def test_a_copied_filter_still_filters(how, used):
    env = shielded_paper_2d()
    if used:  # copied mid-episode: the copy is a fresh env (EzPickle) with the same shield
        env.reset(seed=3)
        env.step({a: np.zeros(2) for a in env.agents})
    copied = COPIES[how](env)
    assert copied.unwrapped is not env.unwrapped
    assert copied.shield.scheme == "asymmetric" and copied.unwrapped.shield is copied.shield
    reference, closest_reference = pd_episode(env)
    states, closest = pd_episode(copied)
    np.testing.assert_array_equal(states, reference)
    assert closest == closest_reference >= R_S - DIP
    assert copied.stats.no_solution_steps.sum() == 0 and copied.stats.steps[0] == 400


def test_the_copy_keeps_every_option():
    env = SafetyFilter(
        rendezvous_v0.parallel_env(scenario="paper_2d", radius=1.2),
        scheme="symmetric",
        on_infeasible="brake",
        neighbors=0.5,
        u_max=3.0,
        tol=1e-5,
        compute="numpy",
        cost_every=3,
        liveness="roundabout",
    )
    shield = copy.deepcopy(env).shield
    for name in ("scheme", "on_infeasible", "neighbors", "u_max", "tol", "compute", "solver", "cost_every", "liveness"):
        assert getattr(shield, name) == getattr(env.shield, name), name
    assert shield.params == env.shield.params
    assert copy.deepcopy(env).unwrapped.scenario == env.unwrapped.scenario


def test_filtering_an_env_twice_is_an_error():
    env = shielded_paper_2d()
    with pytest.raises(InvalidArgumentError, match="already has a shield"):
        SafetyFilter(env)


class ClipActions(BaseParallelWrapper):
    """Clips actions to the action space before passing them on, as PettingZoo's
    ``clip_out_of_bounds`` does for AEC envs."""

    def step(self, actions):
        clipped = {}
        for agent, action in actions.items():
            space = self.action_space(agent)
            clipped[agent] = np.clip(action, space.low, space.high)
        return super().step(clipped)


class ReverseOrder(BaseParallelWrapper):
    """Hands the actions on in reverse agent order (an ``order``-style wrapper)."""

    def step(self, actions):
        return super().step(dict(reversed(list(actions.items()))))


STACKS = {
    "bare": lambda env: env,
    "base_wrapper": BaseParallelWrapper,
    "clip": ClipActions,
    "order": ReverseOrder,
    "all": lambda env: ReverseOrder(ClipActions(BaseParallelWrapper(env))),
}


@pytest.mark.parametrize("bound", [np.inf, 1.0])
@pytest.mark.parametrize("stack", list(STACKS))
def test_wrappers_between_give_the_bare_filters_trajectory(stack, bound):
    """paper_1d, symmetric: the centre robot loses its solution and gets inputs of size 5 and more,
    outside an action bound of 1; wrappers between the filter and the env see the policy's
    (zero) actions, and the robots get the filtered inputs, exactly as the batched engine does."""
    env = SafetyFilter(STACKS[stack](rendezvous_v0.parallel_env(scenario="paper_1d", action_bound=bound)), "symmetric")
    scenario = make_scenario("paper_1d")
    engine = RendezvousEngine(scenario, 1)
    shielded = ShieldedEngine(engine, CBFShield("symmetric", scenario.cbf, dt=scenario.dt))  # the filter's default
    shielded.reset([4])
    env.reset(seed=4)
    largest = 0.0
    while env.agents:
        _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
        _, out = shielded.step(np.zeros((1, 3, 2)))
        np.testing.assert_array_equal(env.unwrapped.engine.positions, engine.positions)
        assert [infos[a]["cbf"]["feasible"] for a in env.possible_agents] == out.result.feasible[0].tolist()
        largest = max(largest, float(np.abs(out.u).max()))
    assert env.unwrapped.engine.steps[0] == scenario.max_cycles == 320
    assert largest > 1.0 and env.stats.no_solution_steps[0, 1] > 0  # outside the bound, and squeezed


@pytest.mark.parametrize("num_cpus", [0, 2])
def test_supersuit_vector_env_keeps_the_shield(num_cpus):
    """SuperSuit's PettingZoo-to-SB3 path copies the env (in-process, or into worker processes)."""
    ss = pytest.importorskip("supersuit")
    from cbf_marl.policies import PDPolicy

    env = shielded_paper_2d(action_bound=5.0)
    pd = PDPolicy.from_scenario(env.unwrapped.scenario)
    venv = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(env), 2, num_cpus=num_cpus, base_class="stable_baselines3"
    )
    try:
        obs, _ = venv.venv.reset(seed=0)  # seeded (SB3's reset() draws fresh seeds): a reproducible test
        closest, corrected = np.inf, 0.0
        for _ in range(400):
            obs, _, _, infos = venv.step(pd(obs))
            assert len(infos) == 40 and all("cbf" in info for info in infos)
            closest = min(closest, min(info["nearest_distance"] for info in infos))
            corrected = max(corrected, max(info["cbf"].get("correction", 0.0) for info in infos))
    finally:
        venv.close()
    assert corrected > 0.1  # the shield acted
    assert closest >= R_S - DIP


@pytest.mark.slow
@pytest.mark.parametrize("num_cpus", [0, 2])
def test_sb3_ppo_through_supersuit_keeps_the_shield(num_cpus):
    """SB3's PPO on SuperSuit's vector env of the filtered env, the way SuperSuit's docs use it:
    every step PPO takes (exploring, so any action in the space) keeps the pairs apart."""
    ss = pytest.importorskip("supersuit")
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.callbacks import BaseCallback

    from cbf_marl.train import seedable

    class Closest(BaseCallback):
        closest, steps = np.inf, 0

        def _on_step(self) -> bool:
            infos = self.locals["infos"]
            Closest.closest = min(Closest.closest, min(info["nearest_distance"] for info in infos))
            Closest.steps += 1
            assert all("cbf" in info for info in infos)
            return True

    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=5, max_cycles=100), "asymmetric")
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    # SuperSuit's SB3 wrapper forwards SB3's seed() to a vector env that has none: seedable gives it one
    venv = seedable(ss.concat_vec_envs_v1(vec, 2, num_cpus=num_cpus, base_class="stable_baselines3"))
    try:
        model = sb3.PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
        model.learn(total_timesteps=2 * 5 * 64 * 3, callback=Closest())
    finally:
        venv.close()
    assert Closest.steps >= 3 * 64
    assert Closest.closest >= R_S - DIP


@pytest.mark.parametrize("how", list(COPIES))
def test_a_copied_centralized_filter_and_goal_scenario_still_filter(how):
    """The centralized scheme and a scenario with per-robot goals travel with the copy; under
    the centralized QP (10) holds at every step (pairs dip below r_s only by the hold's amount)."""
    env = SafetyFilter(
        rendezvous_v0.parallel_env(scenario="crossing_flows", n_agents=12, max_cycles=200),
        scheme="centralized",
        cost_every=5,
    )
    copied = COPIES[how](env)
    assert copied.shield.scheme == "centralized" and copied.shield.cost_every == 5
    reference, closest_reference = pd_episode(env)
    states, closest = pd_episode(copied)
    np.testing.assert_array_equal(states, reference)
    assert closest == closest_reference >= 0.08 - 1e-4
    assert copied.stats.pair_violation_steps.sum() == 0 and copied.stats.cost_steps[0] == 40


@pytest.mark.parametrize("how", list(COPIES))
def test_a_copied_filter_with_a_liveness_method_still_filters_and_turns(how):
    """A liveness method travels with the copy: the copy's antipodal swap (N = 8, behind (42) +
    roundabout) is the original's step for step, every robot gets through (behind (42) alone
    they stop), and no pair comes closer than r_s (the sampled rows: round-off only)."""

    def make(liveness):
        scenario = make_scenario("antipodal_swap", n_agents=8, max_cycles=645)
        return SafetyFilter(rendezvous_v0.parallel_env(scenario=scenario), scheme="asymmetric", liveness=liveness)

    env = make("roundabout")
    copied = COPIES[how](env)
    assert copied.shield.liveness == "roundabout"
    reference, closest_reference = pd_episode(env)
    states, closest = pd_episode(copied)
    np.testing.assert_array_equal(states, reference)
    assert closest == closest_reference >= R_S * (1 - 1e-10)
    assert copied.stats.no_solution_steps.sum() == 0
    stuck, _ = pd_episode(make("none"))
    assert _farthest_from_goal(states[-1], 8) <= R_S < _farthest_from_goal(stuck[-1], 8)


def _farthest_from_goal(state: np.ndarray, n: int) -> float:
    """The largest distance of a robot from its goal in an env state (positions, velocities, goals, step)."""
    positions, goals = state[: 2 * n].reshape(n, 2), state[4 * n : 6 * n].reshape(n, 2)
    return float(np.linalg.norm(positions - goals, axis=-1).max())


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_shared_certificate_filter_still_filters(how):
    """The split around the shared certificate (its joint QP warm-started from the engine's state)
    on a copy: the same trajectory, every pair >= r_s - 1e-6, no step without a solution."""
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0), scheme="shared_certificate")
    env.reset(seed=3)
    env.step({a: np.zeros(2) for a in env.agents})
    copied = COPIES[how](env)
    assert copied.shield.scheme == "shared_certificate"
    reference, closest_reference = pd_episode(env)
    states, closest = pd_episode(copied)
    np.testing.assert_array_equal(states, reference)
    assert closest == closest_reference >= R_S - DIP
    assert copied.stats.no_solution_steps.sum() == 0
