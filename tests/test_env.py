import functools
import pickle

import numpy as np
import pytest
from pettingzoo.test import max_cycles_test, parallel_api_test, parallel_seed_test, render_test

from cbf_marl import InvalidArgumentError, UnknownNameError, UnsafeStateError, rendezvous_v0
from cbf_marl.engine import RendezvousEngine
from cbf_marl.policies import PDPolicy
from cbf_marl.scenarios import CustomScenario, make_scenario

SCENARIOS = ["paper_2d", "paper_1d", "robot_experiment", "antipodal_swap", "random_goals", "crossing_flows"]


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_pettingzoo_api(scenario):
    parallel_api_test(rendezvous_v0.parallel_env(scenario=scenario), num_cycles=60)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_pettingzoo_seed(scenario):
    parallel_seed_test(functools.partial(rendezvous_v0.parallel_env, scenario=scenario, max_cycles=30))


def test_max_cycles_and_render():
    max_cycles_test(rendezvous_v0)
    for scenario in SCENARIOS:
        render_test(functools.partial(rendezvous_v0.env, scenario=scenario))


def rollout(env, seed, steps=50):
    obs, _ = env.reset(seed=seed)
    pd = PDPolicy.from_scenario(env.scenario)
    trace = []
    for t in range(steps):
        actions = {a: pd(obs[a]) + 0.1 * np.sin(t + i) for i, a in enumerate(env.agents)}
        obs, rewards, _, _, infos = env.step(actions)
        trace.append((np.stack(list(obs.values())), np.array(list(rewards.values())), infos))
    return trace


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_multistep_determinism(scenario):
    """pettingzoo 1.27's seed test compares only the first step: compare 50."""
    a = rollout(rendezvous_v0.parallel_env(scenario=scenario), seed=11)
    b = rollout(rendezvous_v0.parallel_env(scenario=scenario), seed=11)
    c = rollout(rendezvous_v0.parallel_env(scenario=scenario), seed=12)
    for (oa, ra, ia), (ob, rb, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)
        assert ia == ib
    if scenario != "paper_1d":  # paper_1d has no randomness at all
        assert not np.array_equal(a[-1][0], c[-1][0])


def test_pickle_round_trip():
    env = rendezvous_v0.parallel_env(scenario="robot_experiment", gap=2.0)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.scenario == env.scenario
    a, b = rollout(env, seed=5, steps=10), rollout(clone, seed=5, steps=10)
    np.testing.assert_array_equal(a[-1][0], b[-1][0])


def test_batched_engine_equals_separate_envs():
    scenario = make_scenario("robot_experiment")  # noisy sensing: the hardest case
    seeds = [3, 1, 4, 1, 5]
    engine = RendezvousEngine(scenario, len(seeds))
    engine.reset(seeds)
    envs = [rendezvous_v0.parallel_env(scenario="robot_experiment") for _ in seeds]
    obs_list = [env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)]
    batched_obs = engine.observations()
    for t in range(40):
        for e, obs in enumerate(obs_list):
            np.testing.assert_array_equal(batched_obs[e], np.stack(list(obs.values())))
        u = scenario.nominal_input(engine.positions, engine.velocities) + 0.01 * t
        result = engine.step(u)
        for e, env in enumerate(envs):
            obs_list[e], rewards, *_ = env.step({a: u[e, i] for i, a in enumerate(env.agents)})
            np.testing.assert_array_equal(result.rewards[e], list(rewards.values()))
        batched_obs = engine.observations()
    for e, env in enumerate(envs):
        np.testing.assert_array_equal(engine.positions[e], env.engine.positions[0])


def test_observation_layout():
    env = rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=5, k_neighbors=6)
    obs, _ = env.reset(seed=2)
    p, v = env.engine.positions[0], env.engine.velocities[0]
    o = obs["robot_2"]
    assert o.dtype == np.float32 and o.shape == (4 + 5 * 6,)
    np.testing.assert_allclose(o[:2], -p[2], rtol=1e-6)
    np.testing.assert_allclose(o[2:4], v[2], rtol=1e-6, atol=1e-7)
    others = sorted((j for j in range(5) if j != 2), key=lambda j: np.linalg.norm(p[j] - p[2]))
    for k, j in enumerate(others):
        block = o[4 + 5 * k : 9 + 5 * k]
        np.testing.assert_allclose(block[:2], p[j] - p[2], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(block[2:4], v[j] - v[2], rtol=1e-5, atol=1e-7)
        assert block[4] == 1.0
    np.testing.assert_array_equal(o[4 + 5 * 4 :], 0.0)  # padding for the 5th and 6th neighbour


def test_robot_order_and_scenario_parameters():
    env = rendezvous_v0.parallel_env(scenario="paper_1d")
    env.reset()
    x = env.engine.positions[0, :, 0]
    assert list(x) == [-10.0, 0.0, 10.0] and env.possible_agents[1] == "robot_1"
    assert env.metadata["name"] == "rendezvous_v0"
    env = rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0, radius=2.0, n_agents=7)
    assert env.scenario.cbf.gamma == 5.0 and env.scenario.radius == 2.0 and len(env.possible_agents) == 7
    env = rendezvous_v0.parallel_env(scenario="robot_experiment")
    assert env.scenario.dt == 0.1 and env.scenario.position_noise > 0


def test_rewards_and_infos():
    env = rendezvous_v0.parallel_env(
        scenario="paper_2d", n_agents=2, radius=1.0, position_perturbation=0.0, velocity_perturbation=0.0, max_cycles=3
    )
    env.reset(seed=0, options={"positions": np.array([[1.0, 0.0], [0.0, 0.05 + 0.04]]), "velocities": np.zeros((2, 2))})
    u = np.array([-2.0, 0.0])
    _, rewards, terminations, truncations, infos = env.step({"robot_0": u, "robot_1": np.zeros(2)})
    dt = env.scenario.dt
    new_x = 1.0 - 0.5 * 2.0 * dt**2
    assert rewards["robot_0"] == pytest.approx((1.0 - new_x) - 0.01 * 4.0 * dt)
    assert infos["robot_0"]["goal_distance"] == pytest.approx(new_x)
    assert not infos["robot_1"]["collision"]
    assert not any(terminations.values()) and not any(truncations.values())
    env.step({a: np.zeros(2) for a in env.agents})
    *_, truncations, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert all(truncations.values()) and env.agents == []


def test_collision_penalty_and_success():
    env = rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=2, max_cycles=5, action_bound=np.inf)
    env.reset(seed=0, options={"positions": np.array([[0.0, 0.0], [0.081, 0.0]]), "velocities": np.zeros((2, 2))})
    _, rewards, *_, infos = env.step({"robot_0": np.array([0.0, 0.0]), "robot_1": np.array([-10.0, 0.0])})
    assert infos["robot_0"]["collision"] and infos["robot_1"]["collision"]
    assert rewards["robot_0"] == pytest.approx(-1.0)
    assert infos["robot_0"]["success"] is False  # robot_1 is moving fast


def test_bad_input():
    env = rendezvous_v0.parallel_env()
    env.reset(seed=0)
    zero = {a: np.zeros(2) for a in env.agents}
    with pytest.raises(InvalidArgumentError, match="missing for agent"):
        env.step({"robot_0": np.zeros(2)})
    with pytest.raises(InvalidArgumentError, match="unknown agent"):
        env.step({**zero, "robot_99": np.zeros(2)})
    with pytest.raises(InvalidArgumentError, match=r"actions\['robot_0'\] must have shape \(2,\)"):
        env.step({**zero, "robot_0": np.zeros(3)})
    with pytest.raises(InvalidArgumentError, match="must be finite"):
        env.step({**zero, "robot_0": np.array([np.nan, 0.0])})
    with pytest.raises(UnsafeStateError, match="closer than r_s"):
        env.reset(
            options={"positions": np.zeros((20, 2)) + np.arange(20)[:, None] * 0.01, "velocities": np.zeros((20, 2))}
        )
    with pytest.raises(InvalidArgumentError, match=r"positions must have shape \(20, 2\)"):
        env.reset(options={"positions": np.zeros((3, 2))})
    with pytest.raises(UnknownNameError, match="scenario must be one of"):
        rendezvous_v0.parallel_env(scenario="paper_3d")
    with pytest.raises(InvalidArgumentError, match="unknown parameter"):
        rendezvous_v0.parallel_env(radiuss=2.0)
    with pytest.raises(InvalidArgumentError, match="n_agents must be an integer >= 2"):
        rendezvous_v0.parallel_env(n_agents=1)
    with pytest.raises(UnknownNameError, match="render_mode"):
        rendezvous_v0.parallel_env(render_mode="ascii")


def test_custom_scenario_and_pettingzoo_make():
    scenario = CustomScenario(positions=((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)), cbf=make_scenario("paper_2d").cbf)
    env = rendezvous_v0.parallel_env(scenario=scenario)
    env.reset(seed=0)
    np.testing.assert_array_equal(env.engine.positions[0], [[0, 0], [1, 0], [0, 1]])
    import pettingzoo

    made = pettingzoo.make("parallel", rendezvous_v0.ENV_ID, scenario="paper_1d", max_cycles=7)
    assert made.max_cycles == 7 and made.scenario.name == "paper_1d"
    with pytest.raises(UnsafeStateError):
        CustomScenario(positions=((0.0, 0.0), (0.01, 0.0)), cbf=make_scenario("paper_2d").cbf)


def test_render_rgb_array_and_gif(tmp_path):
    from cbf_marl.render import record_episode

    env = rendezvous_v0.parallel_env(scenario="paper_2d", render_mode="rgb_array", max_cycles=5)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    env.flagged[:] = True
    red = env.render()
    assert (red[..., 0] > 200).sum() > (frame[..., 0] > 200).sum()  # flagged robots are red
    pd = PDPolicy.from_scenario(env.scenario)
    path = record_episode(env, lambda obs: {a: pd(o) for a, o in obs.items()}, tmp_path / "ep.gif", seed=1)
    from PIL import Image

    with Image.open(path) as gif:
        assert gif.n_frames == 6


def test_actions_outside_a_finite_space_are_refused():
    env = rendezvous_v0.parallel_env(n_agents=3, action_bound=1.0)
    env.reset(seed=0)
    zero = {a: np.zeros(2) for a in env.agents}
    with pytest.raises(InvalidArgumentError, match=r"must lie in the action space \[-1, 1\]\^2"):
        env.step({**zero, "robot_2": np.array([1.5, 0.0])})
    env.step({**zero, "robot_2": np.array([1.0, -1.0])})  # the boundary is inside


def test_the_action_space_accepts_everything_it_contains():
    """The bound check runs against the float32 space itself: its own low and high pass (SB3
    clips to them), anything beyond is refused naming the agent."""
    env = rendezvous_v0.parallel_env(scenario="paper_2d", action_bound=0.3)
    env.reset(seed=0)
    space = env.action_space("robot_0")
    env.step({a: space.low.copy() if i % 2 else space.high.copy() for i, a in enumerate(env.agents)})
    beyond = {a: np.zeros(2) for a in env.agents}
    beyond["robot_3"] = np.array([0.0, np.nextafter(np.float32(0.3), np.float32(1.0))], dtype=np.float64)
    with pytest.raises(InvalidArgumentError, match=r"actions\['robot_3'\] must lie in the action space"):
        env.step(beyond)


def test_control_delay_lag_and_saturation_act_as_documented():
    base = make_scenario("paper_2d", n_agents=3, position_perturbation=0.0, velocity_perturbation=0.0)
    command = np.array([[[0.3, -0.4]] * 3])  # |u| = 0.5
    delayed = RendezvousEngine(base.replace(control_delay=2), 1)
    delayed.reset([0])
    applied = [delayed.step(command * (t + 1)).applied.copy() for t in range(4)]
    np.testing.assert_array_equal(applied[0], 0.0)
    np.testing.assert_array_equal(applied[1], 0.0)
    np.testing.assert_array_equal(applied[2], command)  # the first command, two steps late
    np.testing.assert_array_equal(applied[3], 2 * command)
    lag = 0.1
    lagged = RendezvousEngine(base.replace(actuator_lag=lag), 1)
    lagged.reset([0])
    for t in range(1, 6):
        got = lagged.step(command).applied
        np.testing.assert_allclose(got, command * (1 - np.exp(-t * base.dt / lag)), rtol=1e-12)
    saturated = RendezvousEngine(base.replace(input_limit=0.2), 1)
    saturated.reset([0])
    got = saturated.step(command).applied
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 0.2)
    np.testing.assert_allclose(got / 0.2, command / 0.5)  # the direction is kept
    np.testing.assert_array_equal(saturated.step(command * 0.1).applied, command * 0.1)  # below: unchanged
    for bad in ({"control_delay": -1}, {"control_delay": 1.5}, {"actuator_lag": -0.1}, {"input_limit": 0.0}):
        with pytest.raises(InvalidArgumentError, match=next(iter(bad))):
            base.replace(**bad)


@pytest.mark.parametrize("distribution", ["gaussian", "box", "position_box"])
def test_initial_perturbation_distributions(distribution):
    scenario = make_scenario("paper_2d", perturbation=distribution, position_perturbation=0.01)
    nominal_p, nominal_v = scenario.nominal_state()
    rng = np.random.default_rng(0)
    draws = [scenario.initial_state(rng) for _ in range(200)]
    dp = np.concatenate([p - nominal_p for p, _ in draws]).ravel()
    dv = np.concatenate([v - nominal_v for _, v in draws]).ravel()
    assert abs(dp.std() - 0.01) < 0.0015  # the same std for every distribution
    if distribution == "gaussian":
        assert np.abs(dp).max() > np.sqrt(3) * 0.01
    else:
        assert np.abs(dp).max() <= np.sqrt(3) * 0.01 + 1e-12
    assert (np.abs(dv).max() == 0.0) == (distribution == "position_box")
    with pytest.raises(UnknownNameError, match="perturbation must be one of"):
        make_scenario("paper_2d", perturbation="laplace")


def test_mistakes_fail_up_front_with_the_argument_named():
    from cbf_marl.engine import RewardWeights
    from cbf_marl.wrappers import SafetyFilter

    env = rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=3, action_bound=np.inf)
    with pytest.warns(UserWarning, match=r"options: unknown key\(s\) \['position'\] ignored"):
        env.reset(seed=0, options={"position": np.zeros((3, 2))})
    with pytest.raises(InvalidArgumentError, match="options must be a dict or None, got str"):
        env.reset(seed=0, options="x")
    with pytest.raises(InvalidArgumentError, match="RewardWeights.progress must be a finite number"):
        RewardWeights(progress=float("nan"))
    with pytest.raises(InvalidArgumentError, match="reward_weights must be a RewardWeights or None, got str"):
        rendezvous_v0.parallel_env(reward_weights="x")
    with pytest.raises(InvalidArgumentError, match="tol must be a finite number >= 0, got -1"):
        SafetyFilter(rendezvous_v0.parallel_env(), tol=-1)
    with pytest.raises(InvalidArgumentError, match=r"neighbors: a mask must be \(20, 20\), got shape \(3, 3\)"):
        SafetyFilter(rendezvous_v0.parallel_env(), neighbors=np.ones((3, 3), dtype=bool))
    with pytest.raises(InvalidArgumentError, match="neighbors: a mask must be a bool array"):
        SafetyFilter(rendezvous_v0.parallel_env(), neighbors=np.ones((20, 20)))
    with pytest.raises(InvalidArgumentError, match="env must be a PettingZoo ParallelEnv"):
        SafetyFilter(rendezvous_v0.env())
    assert rendezvous_v0.parallel_env(action_bound=np.float32(2.0)).action_space("robot_0").high[0] == 2.0
    env.reset(seed=0)
    with pytest.raises(InvalidArgumentError, match=r"actions\['robot_0'\] must be real"):
        env.step({a: np.array([1 + 2j, 0.0]) for a in env.agents})
    with pytest.raises(InvalidArgumentError, match="drove the state of env"):
        for _ in range(60):
            env.step({a: np.array([1.7e308, 1.7e308]) for a in env.agents})
    rail = make_scenario("robot_experiment")
    with pytest.raises(InvalidArgumentError, match="robots on the rail need y = 0"):
        RendezvousEngine(rail, 1).reset([0], positions=np.array([[-1.0, 0.0], [0.0, 0.1], [1.0, 0.0]]))


def test_one_collision_definition():
    """infos["collision"], the reward's penalty and the counts use r_s (1 - COLLISION_TOL)."""
    from cbf_marl.params import COLLISION_TOL

    env = rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=2, k_neighbors=1)
    r_s = env.scenario.cbf.r_s
    for gap, collides in ((r_s * (1 - COLLISION_TOL / 2), False), (r_s * (1 - 2 * COLLISION_TOL), True)):
        closing = np.array([[0.0, 0.0], [-(r_s - gap) / env.scenario.dt, 0.0]])
        env.reset(seed=0, options={"positions": np.array([[0.0, 0.0], [r_s, 0.0]]), "velocities": closing})
        _, rewards, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
        assert infos["robot_0"]["nearest_distance"] == pytest.approx(gap, abs=1e-12)
        assert infos["robot_0"]["collision"] is collides
        assert (rewards["robot_0"] < -0.5) is collides


def test_the_default_action_space_is_finite_and_from_the_scenario():
    for name, bound in (("paper_2d", 5.0), ("paper_1d", 1.0), ("robot_experiment", 1.0)):
        space = rendezvous_v0.parallel_env(scenario=name).action_space("robot_0")
        assert np.all(np.isfinite(space.low)) and space.high[0] == bound == make_scenario(name).default_action_bound
    wide = make_scenario("paper_2d", radius=3.0)
    assert wide.default_action_bound == pytest.approx(5 * wide.k * 3.0)  # five times the PD input at the start
    assert rendezvous_v0.parallel_env(action_bound=np.inf).action_space("robot_0").high[0] == np.inf


def test_pettingzoo_make_after_import_cbf_marl():
    import subprocess
    import sys

    code = (
        "import cbf_marl, pettingzoo; print(len(pettingzoo.make('parallel', 'cbf_marl/rendezvous-v0').possible_agents))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "20"


def test_pd_policy_clips_to_the_action_space():
    from cbf_marl.policies import PDPolicy

    env = rendezvous_v0.parallel_env(scenario="paper_2d", action_bound=0.5)
    pd = PDPolicy.from_env(env)
    far = np.zeros(34)
    far[0:2] = [30.0, -0.2]  # goal 30 m away: the unclipped PD input is 30
    np.testing.assert_array_equal(pd(far), [0.5, -0.2])
    unclipped = PDPolicy.from_scenario(env.scenario, bound=np.inf)
    np.testing.assert_array_equal(unclipped(far), [30.0, -0.2])


def test_render_schemes_side_by_side_flags_what_has_no_solution(tmp_path):
    """`cbf-marl render`'s frames: one panel per scheme on the same start; red robots only where
    the QP had no solution (symmetric at gamma = 5), none under the asymmetric scheme."""
    from cbf_marl.render import COLOURS, render_schemes, scheme_frames

    frames = scheme_frames("paper_2d", ["symmetric", "asymmetric"], gamma=5.0, steps=240, every=8, size=200)
    assert len(frames) == 31 and frames[0].shape == (200, 402, 3)
    red = [np.all(f == COLOURS["flagged"], axis=-1) for f in frames]
    assert any(r[:, :200].any() for r in red) and not any(r[:, 202:].any() for r in red)
    # both panels start from the same state: the first frames are pixel-identical below the label
    np.testing.assert_array_equal(frames[0][20:, :200], frames[0][20:, 202:])
    path = render_schemes("antipodal_swap", ["centralized"], tmp_path / "swap.gif", n_agents=6, steps=20, every=5)
    from PIL import Image

    assert Image.open(path).n_frames == 5
    with pytest.raises(InvalidArgumentError, match="path must end in .gif or .mp4"):
        render_schemes("paper_2d", ["asymmetric"], tmp_path / "x.png")
    with pytest.raises(UnknownNameError, match="schemes must be one of .*; got 'magic'"):
        scheme_frames("paper_2d", ["magic"])
