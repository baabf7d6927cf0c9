"""A known control delay (Theorem 2-K): with ``predict_delay=True`` the rows are put on the state
each command will meet (the present state advanced by the commands in flight), so the guarantee
of the hold holds as without the delay; without it a delay takes pairs below ``r_s``."""

from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import rendezvous_v0
from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import GuaranteeWarning, InvalidArgumentError
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params
from cbf_marl.wrappers import SafetyFilter


@pytest.mark.parametrize("delay", [1, 3])
@pytest.mark.parametrize("changes", [{}, {"input_limit": 0.5}, {"scenario": "robot_experiment"}])
def test_ahead_is_where_the_engine_goes_whatever_is_sent_now(delay, changes):
    """The state of ``ahead()`` is the state the engine reaches ``control_delay`` steps later,
    whatever commands are sent meanwhile (they have not arrived yet): stepped on a copy."""
    changes = dict(changes)
    scenario = make_scenario(changes.pop("scenario", "paper_2d"), control_delay=delay, **changes)
    engine = RendezvousEngine(scenario, 3, compute="numpy")
    engine.reset([1, 2, 3])
    rng = np.random.default_rng(0)
    for _ in range(delay + 2):  # commands in flight that are not zero
        engine.step(rng.normal(0.0, 1.0, engine.positions.shape))
    predicted = engine.ahead()
    twin = copy.deepcopy(engine)
    for _ in range(delay):
        twin.step(rng.normal(0.0, 5.0, engine.positions.shape))
    np.testing.assert_allclose(predicted[0], twin.positions, rtol=0, atol=1e-14)
    np.testing.assert_allclose(predicted[1], twin.velocities, rtol=0, atol=1e-14)


def test_without_a_delay_predicting_changes_nothing():
    scenario = make_scenario("paper_2d", gamma=5.0)
    runs = [run_episodes(scenario, "asymmetric", seeds=[0, 1], predict_delay=flag) for flag in (False, True)]
    np.testing.assert_array_equal(runs[0].min_distance_per_step, runs[1].min_distance_per_step)
    np.testing.assert_array_equal(runs[0].infeasible_per_step, runs[1].infeasible_per_step)


@pytest.mark.parametrize("scheme", ["asymmetric", "need_share"])
def test_a_two_step_delay_collides_without_the_prediction_and_never_with_it(scheme):
    """paper_2d at gamma 5 with a 2-step delay: the filter on the present state lets pairs below
    r_s; on the predicted state no step loses its solution and no pair comes below r_s (exact
    between the samples)."""
    scenario = make_scenario("paper_2d", gamma=5.0, control_delay=2)
    seeds = list(range(2000, 2008))
    blind = run_episodes(scenario, scheme, seeds=seeds, predict_delay=False)
    assert blind.min_distance_per_step.min() < scenario.cbf.r_s * (1 - 1e-6)  # the delay breaks the paper's filter
    seeing = run_episodes(scenario, scheme, seeds=seeds, predict_delay=True)
    assert seeing.no_solution_steps.sum() == 0 and seeing.collisions.sum() == 0
    assert seeing.min_distance_per_step.min() >= scenario.cbf.r_s - 1e-6


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 12),
    delay=st.integers(1, 4),
    gamma=st.floats(0.5, 20.0),
    u_max=st.one_of(st.none(), st.floats(0.5, 5.0)),
    scheme=st.sampled_from(["asymmetric", "need_share"]),
)
def test_theorem_2_k_random_nominal_inputs_through_a_delay(seed, n, delay, gamma, u_max, scheme):
    """Random goal-scenario starts and random nominal inputs (up to 10 m/s^2) through a delay
    of 1-4 steps, with or without an input limit: every QP has a solution and no pair comes
    below r_s at any time (the engine's exact closest approach between samples)."""
    scenario = make_scenario("random_goals", n_agents=n, gamma=gamma, control_delay=delay)
    params = sampled_params(scenario.cbf, scenario.dt, True)
    engine = RendezvousEngine(scenario, 2)
    shielded = ShieldedEngine(engine, CBFShield(scheme, params, u_max=u_max, predict_delay=True))
    shielded.reset([seed % 1000, seed % 1000 + 1])
    rng = np.random.default_rng(seed)
    for _ in range(40):
        result, out = shielded.step(rng.uniform(-10.0, 10.0, engine.positions.shape))
        assert out.result.feasible.all()
        assert result.nearest_distance.min() >= scenario.cbf.r_s - 1e-6
        if u_max is not None:
            assert np.linalg.norm(result.applied, axis=-1).max() <= u_max * (1 + 1e-9)


def test_the_filter_warns_about_a_delay_it_does_not_predict():
    env = rendezvous_v0.parallel_env(scenario="paper_2d", control_delay=2)
    with pytest.warns(GuaranteeWarning, match="predict_delay=True"):
        SafetyFilter(env)
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", control_delay=2), predict_delay=True)
        SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", control_delay=2), predict_delay=False)
        SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d"))  # no delay: nothing to say


def test_a_lagging_actuator_is_named_when_predicting():
    scenario = make_scenario("paper_2d", control_delay=1, actuator_lag=0.1)
    with pytest.warns(GuaranteeWarning, match="lag"):
        ShieldedEngine(RendezvousEngine(scenario, 1), CBFShield("asymmetric", scenario.cbf, predict_delay=True))


def test_predict_delay_must_be_a_bool():
    with pytest.raises(InvalidArgumentError, match="predict_delay must be True or False, got 2"):
        CBFShield("asymmetric", make_scenario("paper_2d").cbf, predict_delay=2)


def test_the_filtered_env_with_a_delay_keeps_its_pairs_apart():
    """Through the PettingZoo env, the way a user runs it: PD actions, a 2-step delay, gamma 5."""
    from cbf_marl.policies import PDPolicy

    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0, control_delay=2), predict_delay=True)
    pd = PDPolicy.from_env(env)
    obs, infos = env.reset(seed=3)
    closest = np.inf
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step({a: pd(obs[a]) for a in env.agents})
        closest = min(closest, min(info["nearest_distance"] for info in infos.values()))
        assert all(info["cbf"]["feasible"] for info in infos.values())
    assert closest >= env.unwrapped.scenario.cbf.r_s - 1e-6
