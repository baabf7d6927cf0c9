"""The scenarios with per-robot goals, and Theorem 2 beyond rendezvous."""

import zlib

import numpy as np
import pytest

from cbf_marl import InvalidArgumentError, cbf, rendezvous_v0
from cbf_marl.engine import RendezvousEngine
from cbf_marl.experiments import run_episodes
from cbf_marl.policies import PDPolicy
from cbf_marl.scenarios import GOAL_SCENARIOS, jittered_grid, make_scenario
from cbf_marl.wrappers import SafetyFilter

STRESS_TOLERANCE = 1e-10  # m below r_s allowed between samples with the sampled-data rows (round-off)


def closest(points):
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    return (d + np.eye(len(points)) * 1e9).min()


def test_jittered_grid_keeps_its_separation_and_its_square():
    for seed in range(200):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(2, 400))
        side, separation = float(rng.uniform(0.5, 20.0)), float(rng.uniform(0.01, 0.2))
        separation = min(separation, side / np.ceil(np.sqrt(n)))
        points = jittered_grid(n, side, separation, rng)
        assert points.shape == (n, 2) and np.all(np.abs(points) <= side / 2)
        assert closest(points) >= separation - 1e-12
    with pytest.raises(InvalidArgumentError, match="side: 100 robots"):
        jittered_grid(100, 1.0, 0.2, np.random.default_rng(0))


def test_antipodal_goals_are_the_opposite_points():
    sc = make_scenario("antipodal_swap", n_agents=20, goal=(1.0, -2.0))
    start, _ = sc.nominal_state()
    np.testing.assert_allclose(sc.nominal_goals() + start, np.broadcast_to([2.0, -4.0], (20, 2)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(start - sc.goal, axis=-1), sc.circle_radius)
    assert sc.circle_radius == 1.0 and make_scenario("antipodal_swap", n_agents=100).circle_radius > 3.8


@pytest.mark.parametrize("groups", [2, 4])
def test_crossing_flows_cross_at_right_angles(groups):
    sc = make_scenario("crossing_flows", n_agents=20, groups=groups)
    start, _ = sc.nominal_state()
    motion = sc.nominal_goals() - start
    directions = {tuple(np.round(m / np.linalg.norm(m), 12)) for m in motion}
    expected = {(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)}
    assert directions == {d for d in expected if groups == 4 or d[0] + d[1] > 0}
    assert closest(start) >= 3 * sc.cbf.r_s - 1e-12 and closest(sc.nominal_goals()) >= 3 * sc.cbf.r_s - 1e-12
    assert np.allclose(np.linalg.norm(motion, axis=-1), np.linalg.norm(motion[0]))  # every robot travels alike


def test_random_goals_are_drawn_per_episode_and_seen_in_observations():
    engine = RendezvousEngine(make_scenario("random_goals", n_agents=30), 3)
    engine.reset([1, 1, 2])
    np.testing.assert_array_equal(engine.goals[0], engine.goals[1])
    assert not np.array_equal(engine.goals[0], engine.goals[2])
    assert closest(engine.goals[2]) >= 2 * engine.scenario.cbf.r_s and closest(engine.positions[2]) >= 0.16
    obs = engine.observations()
    np.testing.assert_allclose(obs[..., :2], (engine.goals - engine.positions).astype(np.float32))
    # PD toward each robot's own goal: the observation's policy and the scenario's agree
    pd = PDPolicy.from_scenario(engine.scenario, bound=np.inf)
    np.testing.assert_allclose(
        pd(obs), engine.scenario.nominal_input(engine.positions, engine.velocities, engine.goals), atol=1e-5
    )


@pytest.mark.parametrize("name", GOAL_SCENARIOS)
def test_success_means_every_robot_at_its_own_goal(name):
    sc = make_scenario(name, n_agents=8)
    engine = RendezvousEngine(sc, 1)
    engine.reset([0])
    assert not engine.success()[0]
    goals = engine.goals[0].copy()
    engine.reset([0], positions=goals, velocities=np.zeros((8, 2)), goals=goals)
    assert engine.success()[0]
    engine.reset([0], positions=goals + sc.goal_radius * 1.01, velocities=np.zeros((8, 2)), goals=goals)
    assert not engine.success()[0]
    with pytest.raises(InvalidArgumentError, match=r"goals must have shape \(8, 2\)"):
        engine.reset([0], goals=np.zeros((3, 2)))


@pytest.mark.parametrize("name", GOAL_SCENARIOS)
def test_filtered_pd_reaches_the_goals_or_says_why(name):
    """Under the centralized QP every robot arrives (no deadlock at N = 8); the env's success
    and the runner's time to goal agree."""
    sc = make_scenario(name, n_agents=8)
    batch = run_episodes(sc, "centralized", seeds=range(3), neighbors=getattr(sc, "sensing_radius", None))
    assert batch.success.all() and np.isfinite(batch.time_to_rendezvous).all()
    assert batch.no_solution_steps.sum() == 0


def in_safe_set(p, v, params):
    p_rel, v_rel = cbf.relative_states(p, v)
    off = ~np.eye(p.shape[0], dtype=bool)
    return bool(np.all(cbf.h(p_rel[off], v_rel[off], params) >= 0))


@pytest.mark.slow
@pytest.mark.parametrize("name", GOAL_SCENARIOS)
def test_stress_theorem_2_beyond_rendezvous(name):
    """Seeded episodes over N, gamma and sensing radius from states in the safe set: the
    asymmetric scheme never loses its solution, (10) holds for every pair with rows, and the
    closest approach between the samples is r_s to round-off (the sampled-data rows)."""
    rng = np.random.default_rng(zlib.crc32(name.encode()))  # not hash(): it changes per process
    episodes, worst = 0, np.inf
    for n_agents in (3, 8, 20, 50):
        for gamma in (0.3, 1.0, 5.0, 20.0):
            radius = [None, float(rng.uniform(1.0, 2.0))][int(rng.integers(2))]
            sc = make_scenario(name, n_agents=n_agents, gamma=gamma, max_cycles=300)
            seeds = [int(s) for s in rng.integers(0, 2**31, 12)]
            states = [sc.initial_state(np.random.default_rng(s)) for s in seeds]
            assert all(in_safe_set(p, v, sc.cbf) for p, v in states)
            batch = run_episodes(sc, "asymmetric", seeds=seeds, neighbors=radius)
            assert batch.no_solution_steps.sum() == 0, (n_agents, gamma, radius)
            assert batch.fallback_count.sum() == 0
            assert batch.centralized_margin.min() >= -1e-9
            assert batch.min_distance >= sc.cbf.r_s - STRESS_TOLERANCE, (n_agents, gamma, radius)
            worst = min(worst, batch.min_distance - sc.cbf.r_s)
            episodes += batch.episodes
    print(
        f"stress {name}: {episodes} asymmetric episodes (sampled-data rows), "
        f"closest approach between samples r_s {worst:+.3e} m"
    )


@pytest.mark.parametrize("name", GOAL_SCENARIOS)
def test_safety_filter_holds_on_the_new_scenarios(name):
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario=name, n_agents=12, gamma=5.0), scheme="asymmetric")
    observations, _ = env.reset(seed=4)
    pd = PDPolicy.from_env(env)
    while env.agents:
        observations, _, _, _, infos = env.step({a: pd(observations[a]) for a in env.agents})
        assert all(info["cbf"]["feasible"] for info in infos.values())
    assert env.stats.min_distance[0] >= env.unwrapped.scenario.cbf.r_s - 1e-6


def test_a_new_scenario_is_one_class_and_one_entry(monkeypatch):
    """docs/architecture.md's recipe, followed with a throwaway scenario: a frozen dataclass with
    its ``nominal_state`` and one entry in ``SCENARIOS``; then the PettingZoo env (PettingZoo's
    own API test, behind the filter), ``run_episodes`` and ``make_scenario`` take it by name, and
    the asymmetric filter keeps its robots apart."""
    from dataclasses import dataclass

    from pettingzoo.test import parallel_api_test

    from cbf_marl import scenarios

    @dataclass(frozen=True)
    class Square(scenarios.Scenario):
        """Four robots at the corners of a square, driven to its centre."""

        name = "square"
        n_agents: int = 4
        side: float = 1.0

        def nominal_state(self):
            half = self.side / 2
            corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
            return corners + np.asarray(self.goal), np.zeros((4, 2))

    monkeypatch.setitem(scenarios.SCENARIOS, "square", Square)
    assert make_scenario("square", side=0.6).side == 0.6
    parallel_api_test(SafetyFilter(rendezvous_v0.parallel_env(scenario="square")), num_cycles=40)
    batch = run_episodes(make_scenario("square", gamma=5.0), "asymmetric", seeds=[0, 1, 2], steps=200)
    assert batch.no_solution_steps.sum() == 0
    assert batch.min_distance >= make_scenario("square").cbf.r_s - STRESS_TOLERANCE
    assert batch.success.all()  # a square of four gathers: nothing blocks
