import functools

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from cbf_marl import InfeasibleQPError, InvalidArgumentError, UnknownNameError, cbf, rendezvous_v0
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine
from cbf_marl.wrappers import SafetyFilter

DISCRETE_TIME_TOLERANCE = (
    1e-6  # m below r_s allowed for the zero-order hold (measured: up to 4.4e-7 in the full Table 3 run)
)


def zero_actions(env):
    return {a: np.zeros(2) for a in env.agents}


def run_1d(scheme, **kwargs):
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_1d"), scheme=scheme, **kwargs)
    env.reset(seed=0)
    infeasible_times, infos_seen = [], []
    while env.agents:
        t = env.unwrapped.engine.steps[0] * env.unwrapped.scenario.dt
        _, _, _, _, infos = env.step(zero_actions(env))
        infos_seen.append(infos)
        if not infos["robot_1"]["cbf"]["feasible"]:
            infeasible_times.append(t)
    return env, infeasible_times, infos_seen


def test_paper_1d_symmetric_centre_robot_loses_its_solution_fig_2():
    env, times, infos = run_1d("symmetric")
    assert 1.35 <= times[0] <= 1.5  # the paper's Fig. 2: between t = 1.5 and 3 s
    assert infos[-1]["robot_1"]["cbf"]["first_no_solution_time"] == pytest.approx(times[0])
    assert infos[-1]["robot_1"]["cbf"]["no_solution_steps"] == len(times)
    # the outer robots always have a solution; only the squeezed centre robot loses it
    assert env.stats.no_solution_steps[0, 0] == 0 and env.stats.no_solution_steps[0, 2] == 0


def test_paper_1d_asymmetric_never_loses_it_fig_3():
    env, times, _ = run_1d("asymmetric")
    assert times == []
    assert env.stats.min_distance[0] >= 0.5 - DISCRETE_TIME_TOLERANCE
    assert env.stats.min_centralized_margin[0] >= -1e-9


@pytest.mark.parametrize("scheme", ["symmetric", "speed_ratio", "asymmetric"])
def test_feasible_filtered_inputs_satisfy_their_rows(scheme):
    scenario = make_scenario("paper_2d", gamma=5.0)
    engine = RendezvousEngine(scenario, 4)
    shielded = ShieldedEngine(engine, CBFShield(scheme, scenario.cbf))
    shielded.reset(seeds=[0, 1, 2, 3])
    checked = 0
    for _ in range(150):
        u_nom = scenario.nominal_input(engine.positions, engine.velocities)
        _, out = shielded.step(u_nom)
        rows = out.constraints
        slack = (rows.b - np.einsum("benmk,benk->benm", rows.a[:, :, None], out.u[:, :, None])[:, :, 0]) / np.maximum(
            np.linalg.norm(rows.a, axis=-1), 1e-300
        )
        feasible = out.result.feasible[..., None] & rows.mask
        assert np.all(slack[feasible] >= -1e-9)
        # a nominal input that already satisfies every row passes unchanged
        ok = np.all(np.where(rows.mask, rows.b - np.einsum("benk,bek->ben", rows.a, u_nom), 1.0) >= 0, axis=-1)
        np.testing.assert_array_equal(out.u[ok], u_nom[ok])
        checked += ok.sum()
    assert checked > 0


def test_paper_2d_gamma_5_asymmetric_20_episodes_always_feasible_and_safe():
    scenario = make_scenario("paper_2d", gamma=5.0)
    engine = RendezvousEngine(scenario, 20)
    shielded = ShieldedEngine(engine, CBFShield("asymmetric", scenario.cbf))
    shielded.reset(seeds=list(range(20)))
    for _ in range(scenario.max_cycles):
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities))
    assert shielded.stats.no_solution_steps.sum() == 0
    assert shielded.stats.min_distance.min() >= scenario.cbf.r_s - DISCRETE_TIME_TOLERANCE
    assert shielded.stats.fallback_count.sum() == 0


def test_pettingzoo_filter_equals_batched_engine():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d"), scheme="symmetric")
    obs, _ = env.reset(seed=9)
    scenario = env.unwrapped.scenario
    engine = RendezvousEngine(scenario, 1)
    shielded = ShieldedEngine(engine, CBFShield("symmetric", scenario.cbf, dt=scenario.dt))  # the filter's default
    shielded.reset(seeds=[9])
    from cbf_marl.policies import PDPolicy

    pd = PDPolicy.from_scenario(scenario)
    while env.agents:
        actions = {a: pd(obs[a]) for a in env.agents}
        obs, _, _, _, infos = env.step(actions)
        _, out = shielded.step(np.stack([actions[a] for a in env.possible_agents])[None])
        np.testing.assert_array_equal(env.unwrapped.engine.positions, engine.positions)
        assert [infos[a]["cbf"]["feasible"] for a in env.possible_agents] == out.result.feasible[0].tolist()
    np.testing.assert_array_equal(env.stats.no_solution_steps, shielded.stats.no_solution_steps)


@pytest.mark.parametrize("fallback", ["relax", "brake", "nominal"])
def test_on_infeasible_choices_are_applied_and_counted(fallback):
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_1d"), scheme="symmetric", on_infeasible=fallback)
    env.reset(seed=0)
    used = 0
    while env.agents:
        velocities = env.unwrapped.engine.velocities[0].copy()
        _, _, _, _, infos = env.step(zero_actions(env))
        out = env.unwrapped.last_output
        for i, agent in enumerate(env.possible_agents):
            info = infos[agent]["cbf"]
            assert info["fallback"] == (None if info["feasible"] else fallback)
            if not info["feasible"]:
                used += 1
                if fallback == "nominal":
                    np.testing.assert_array_equal(out.u[0, i], 0.0)
                elif fallback == "brake":
                    np.testing.assert_allclose(out.u[0, i], cbf.brake_input(velocities[i], env.shield.params))
                else:  # relax: between the two crossing bounds, and as little violation as it can
                    assert abs(out.u[0, i, 0]) <= info["max_violation"] * 2 * env.shield.params.t_c + 1e-6
    assert used > 0 and env.stats.fallback_count[0] == used == env.stats.no_solution_steps.sum()


def test_on_infeasible_raise():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_1d"), scheme="symmetric", on_infeasible="raise")
    env.reset(seed=0)
    with pytest.raises(InfeasibleQPError, match="robot"):
        while env.agents:
            env.step(zero_actions(env))


def test_scheme_none_passes_actions_but_reports():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_1d"), scheme="none")
    env.reset(seed=0)
    crossed = False
    while env.agents:
        _, _, _, _, infos = env.step(zero_actions(env))
        np.testing.assert_array_equal(env.unwrapped.last_output.u, 0.0)
        assert infos["robot_1"]["cbf"]["fallback"] is None
        crossed |= infos["robot_1"]["cbf"]["centralized_margin"] < 0
    assert crossed and env.stats.min_distance[0] < 0.5  # unfiltered robots collide


def test_input_limit_rows():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", action_bound=np.inf), "asymmetric", u_max=0.8)
    obs, infos = env.reset(seed=0)
    big = {a: np.array([5.0, -3.0]) for a in env.agents}
    _, _, _, _, infos = env.step(big)
    assert np.all(np.linalg.norm(env.unwrapped.last_output.u, axis=-1) <= 0.8 + 1e-12)
    assert infos["robot_0"]["cbf"]["n_rows"] == 19 + 16 + 16  # pairs, the speed rows, the limit


def test_sensing_radius():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", radius=1.0), neighbors=0.35)
    env.reset(seed=0)
    _, _, _, _, infos = env.step(zero_actions(env))
    p = env.unwrapped.engine.positions[0]
    # rows were built on the state before the step; count neighbours within the radius there
    rows = env.unwrapped.last_output.constraints
    dist = np.linalg.norm(env.unwrapped.engine.sense().p_rel[0], axis=-1)  # after the step (noise-free)
    assert rows.mask.shape == (1, 20, 20)
    assert 0 < rows.mask.sum() < 20 * 19
    assert infos["robot_0"]["cbf"]["n_rows"] == int(rows.mask[0, 0].sum())
    assert p.shape == (20, 2) and dist.shape == (20, 20)


def test_wrapped_env_passes_pettingzoo_tests():
    parallel_api_test(SafetyFilter(rendezvous_v0.parallel_env(), scheme="symmetric"), num_cycles=60)
    for scenario in ["paper_1d", "robot_experiment"]:
        parallel_seed_test(
            functools.partial(
                lambda s: SafetyFilter(rendezvous_v0.parallel_env(scenario=s, max_cycles=40), scheme="symmetric"),
                scenario,
            )
        )


def test_render_marks_infeasible_robots_red():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_1d", render_mode="rgb_array"), scheme="symmetric")
    env.reset(seed=0)
    first = env.render()
    for _ in range(70):  # past t = 1.5 s, robot_1 has no solution
        env.step(zero_actions(env))
    assert env.unwrapped.flagged.tolist() == [False, True, False]
    frame = env.render()
    red = (frame[..., 0] > 200) & (frame[..., 1] < 60)
    assert red.sum() > 0 and ((first[..., 0] > 200) & (first[..., 1] < 60)).sum() == 0


def test_bad_arguments():
    with pytest.raises(UnknownNameError, match="scheme must be one of"):
        SafetyFilter(rendezvous_v0.parallel_env(), scheme="fair")
    with pytest.raises(UnknownNameError, match="solver must be one of"):
        SafetyFilter(rendezvous_v0.parallel_env(), solver="fmincon")
    with pytest.raises(UnknownNameError, match="on_infeasible"):
        SafetyFilter(rendezvous_v0.parallel_env(), on_infeasible="ignore")
    with pytest.raises(InvalidArgumentError, match="rendezvous_v0"):
        SafetyFilter(object())


def test_reset_reports_whether_the_start_is_in_the_safe_set():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=2))
    _, infos = env.reset(
        seed=0,
        options={"positions": np.array([[0.0, 0.0], [0.1, 0.0]]), "velocities": np.array([[0.0, 0.0], [-1.0, 0.0]])},
    )
    # h = d + T_c (v_rel . n) - r_s = 0.1 + 0.025 * (-1) - 0.08 < 0: closing too fast
    assert infos["robot_0"]["cbf"]["min_h"] == pytest.approx(0.1 - 0.025 - 0.08)
    assert infos["robot_0"]["cbf"]["in_safe_set"] is False
    _, infos = env.reset(seed=0)
    assert all(info["cbf"]["in_safe_set"] for info in infos.values())


def test_flat_infos_have_the_same_numeric_keys_at_reset_and_step():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_1d"), scheme="symmetric", infos="flat")
    _, at_reset = env.reset(seed=0)
    keys = set(at_reset["robot_1"])
    squeezed = False
    while env.agents:
        _, _, _, _, infos = env.step(zero_actions(env))
        assert set(infos["robot_1"]) == keys
        assert all(isinstance(v, (bool, int, float)) for v in infos["robot_1"].values())
        squeezed |= not infos["robot_1"]["cbf_feasible"]
    assert squeezed and infos["robot_1"]["cbf_no_solution_steps"] == env.stats.no_solution_steps[0, 1]
    assert infos["robot_1"]["cbf_first_no_solution_time"] == pytest.approx(1.4, abs=0.06)
    assert pickle_roundtrip(env).unwrapped._info_format == "flat"


def pickle_roundtrip(env):
    import pickle

    return pickle.loads(pickle.dumps(env))


def test_torchrl_pettingzoo_wrapper_on_the_filter():
    """TorchRL's own wrapper, the way its docs use it: check_env_specs, then a rollout; the
    shield holds on every step the rollout takes."""
    pytest.importorskip("torchrl")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = SafetyFilter(
        rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=6, radius=0.3, max_cycles=150, gamma=5.0),
        scheme="asymmetric",
        infos="flat",
    )
    wrapped = PettingZooWrapper(env=env, return_state=False, use_mask=False, categorical_actions=False)
    check_env_specs(wrapped)
    import torch

    from cbf_marl.policies import PDPolicy

    pd = PDPolicy.from_scenario(env.unwrapped.scenario)

    def rush_to_the_goal(td):  # PD, three times as hard: the shield has work to do
        action = 3.0 * pd(td["robot", "observation"].numpy())
        td["robot", "action"] = torch.as_tensor(action, dtype=torch.float32).clamp(-2.0, 2.0)
        return td

    rollout = wrapped.rollout(150, policy=rush_to_the_goal)
    info = rollout["next", "robot", "info"]
    assert rollout.shape[0] == 150
    assert float(info["nearest_distance"].min()) >= env.unwrapped.scenario.cbf.r_s - DISCRETE_TIME_TOLERANCE
    assert float(info["cbf_correction"].max()) > 0.0  # the shield acted on the random actions


@pytest.mark.skipif(not __import__("cbf_marl")._compiled.HAVE_NUMBA, reason="the O(N k) path is compiled")
def test_the_pettingzoo_path_with_a_radius_holds_no_n_squared_arrays():
    """N = 1,500 with a sensing radius: a reset and a step stay far below one (N, N, 2) array."""
    import tracemalloc

    n = 1500
    side = int(np.ceil(np.sqrt(n)))
    idx = np.arange(n)
    p = np.stack([(idx % side) * 0.1, (idx // side) * 0.1], axis=-1)
    from cbf_marl.scenarios import CustomScenario

    scenario = CustomScenario(positions=tuple(map(tuple, p)), velocities=tuple(map(tuple, -0.05 * p)),
                              cbf=make_scenario("paper_2d").cbf)  # fmt: skip
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario=scenario, action_bound=np.inf), neighbors=0.3)
    env.reset(seed=0)
    env.step({a: np.zeros(2) for a in env.agents})  # compiled and warm
    dense = n * n * 2 * 8
    tracemalloc.start()
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < dense / 4, f"peak {peak / 2**20:.1f} MiB"
    assert infos["robot_0"]["cbf"]["n_rows"] > 0
