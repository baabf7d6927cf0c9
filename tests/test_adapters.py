"""The safety filter on envs it did not make: mpe2's multi-particle envs and the docs' own-env
example, each with PettingZoo's API test and the shield holding in the env's own physics
(distances counted from the env's positions, not ours)."""

import copy
import importlib.util
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from cbf_marl.adapters import Dynamics, DynamicsAdapter, find
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.params import CBFParams
from cbf_marl.wrappers import SafetyFilter
from tests.test_damped import simulate

mpe2 = pytest.importorskip("mpe2")
from mpe2 import simple_spread_v4, simple_tag_v4  # noqa: E402

from cbf_marl.adapters.mpe import pd_actions  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("own_env", ROOT / "examples" / "own_env.py")
own_env = importlib.util.module_from_spec(spec)
sys.modules["own_env"] = own_env  # pickle finds the example's classes by module name
spec.loader.exec_module(own_env)


def spread(n=3, **kwargs):
    return simple_spread_v4.parallel_env(continuous_actions=True, N=n, max_cycles=60, **kwargs)


def tag(**kwargs):
    return simple_tag_v4.parallel_env(continuous_actions=True, max_cycles=60, **kwargs)


def world_nearest(env):
    """The closest two agents are, from the world's own positions."""
    p = np.array([body.state.p_pos for body in env.unwrapped.world.agents])
    gaps = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.diag(np.full(len(p), np.inf))
    return gaps.min()


def safe_seeds(make, count, first=9000):
    """The first ``count`` seeds from ``first`` whose start has every pair in the safe set (an env's
    reset may place agents closer than the safe distance: no filter can undo that)."""
    seeds, seed = [], first
    while len(seeds) < count:
        env = SafetyFilter(make())
        _, infos = env.reset(seed=seed)
        if all(info["cbf"]["in_safe_set"] for info in infos.values()):
            seeds.append(seed)
        seed += 1
    return seeds


@pytest.mark.parametrize("make", [spread, tag, lambda: spread(6)], ids=["spread_3", "tag", "spread_6"])
def test_pettingzoo_api_test_passes_behind_the_filter(make):
    parallel_api_test(SafetyFilter(make()), num_cycles=100)


MPE_ENVS = ["simple_v3", "simple_adversary_v3", "simple_push_v3", "simple_reference_v3", "simple_speaker_listener_v4",
            "simple_world_comm_v3"]  # fmt: skip


@pytest.mark.parametrize("name", MPE_ENVS)
def test_every_mpe2_env_with_a_moving_agent_passes_the_api_test_behind_the_filter(name):
    """One agent, agents of different sizes, speakers that do not move (their actions pass
    unchanged), communication actions kept: PettingZoo's API test behind the filter."""
    module = importlib.import_module(f"mpe2.{name}")
    env = SafetyFilter(module.parallel_env(continuous_actions=True))
    parallel_api_test(env, num_cycles=30)
    moving = [body.name for body in env.unwrapped.world.agents if body.movable]
    assert env.adapter.robots(env.unwrapped, env.possible_agents) == [a for a in env.possible_agents if a in moving]


def test_an_env_where_no_agent_moves_is_refused():
    from mpe2 import simple_crypto_v3

    with pytest.raises(InvalidArgumentError, match="none of its agents moves"):
        SafetyFilter(simple_crypto_v3.parallel_env(continuous_actions=True))


def test_seeded_runs_repeat_behind_the_filter():
    parallel_seed_test(lambda: SafetyFilter(spread()))
    runs = []
    for _ in range(2):
        env = SafetyFilter(spread())
        env.reset(seed=3)
        trail = [world_nearest(env)]
        while env.agents:
            env.step(pd_actions(env))
            trail.append(world_nearest(env))
        runs.append(trail)
    assert runs[0] == runs[1]


def test_the_adapter_predicts_mpes_own_step():
    """The integrator the filter's rows are built for is the one MPE runs: from the world's state
    and the adapter's acceleration, the step simulated here lands where MPE puts the agents."""
    env = spread(4)
    env.reset(seed=0)
    adapter, base = find(env.unwrapped), env.unwrapped
    params = adapter.dynamics(base).params(1.0, None, 0.3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        actions = {a: rng.uniform(0, 1, 5).astype(np.float32) for a in env.agents}
        p, v = adapter.state(base, env.agents)
        u = adapter.to_input(base, env.agents, actions)
        points, v1 = simulate(p, v, u, params)
        env.step(actions)
        p1, v_after = adapter.state(base, env.agents)
        np.testing.assert_allclose(p1, points[-1], atol=1e-6)  # contact forces act only when discs touch
        np.testing.assert_allclose(v_after, v1, atol=1e-5)


def test_an_action_and_its_acceleration_go_both_ways():
    env = tag()
    env.reset(seed=0)
    adapter, base = find(env.unwrapped), env.unwrapped
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, (len(env.agents), 2)) * adapter.input_limit(base, env.agents).u_max[:, None]
    actions = adapter.to_action(base, env.agents, u, {a: np.zeros(5, np.float32) for a in env.agents})
    assert all(env.action_space(a).contains(actions[a]) for a in env.agents)
    np.testing.assert_allclose(adapter.to_input(base, env.agents, actions), u, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("n", "count"), [(3, 6), (6, 4)])
def test_the_shield_holds_in_mpes_physics_where_the_env_alone_collides(n, count):
    """From safe starts, agents pushed at each other never come closer than r_s (the world's own
    positions, on the straight path of each Euler step), with a solution at every step; the same
    pushes without the filter bring discs into contact."""
    make = lambda: spread(n)  # noqa: E731
    closest_alone = []
    for seed in safe_seeds(make, count):
        env = SafetyFilter(make())
        env.reset(seed=seed)
        r_s = env.shield.params.r_s
        while env.agents:
            _, _, _, _, infos = env.step(pd_actions(env))
            assert world_nearest(env) >= r_s - 1e-6
            assert all(info["cbf"]["feasible"] and info["nearest_distance"] >= r_s - 1e-6 for info in infos.values())
            assert not any(info["collision"] for info in infos.values())
        alone = make()
        alone.reset(seed=seed)
        closest = np.inf
        while alone.agents:
            alone.step(pd_actions(alone))
            closest = min(closest, world_nearest(alone))
        closest_alone.append(closest)
    assert min(closest_alone) < 2 * 0.15  # the bodies' sizes: without the filter they touch


def test_simple_tag_keeps_agents_apart_and_off_the_obstacles():
    """simple_tag's obstacles (landmarks that collide) become obstacle rows: every agent keeps its
    clearance from them, and the agents from each other."""
    for seed in safe_seeds(tag, 4):
        env = SafetyFilter(tag())
        env.reset(seed=seed)
        base = env.unwrapped
        marks = [m for m in base.world.landmarks if m.collide]
        r_o = env.adapter.obstacles(base, env.agents).r_o
        while env.agents:
            env.step(pd_actions(env))
            assert world_nearest(env) >= env.shield.params.r_s - 1e-6
            for body in base.world.agents:
                for mark in marks:
                    assert np.linalg.norm(body.state.p_pos - mark.state.p_pos) >= mark.size + r_o - 1e-6


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copy_of_a_filtered_mpe_env_filters_as_the_original(how):
    """mpe2's envs copy as EzPickle makes them (a fresh env from the constructor's arguments, to
    reset); the filter comes with the copy, and from one seed both runs are the same, filtered."""
    seed = safe_seeds(lambda: spread(4), 1)[0]
    env = SafetyFilter(spread(4))
    env.reset(seed=seed)
    for _ in range(5):
        env.step(pd_actions(env))
    twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    assert twin.shield.params == env.shield.params and twin.adapter == env.adapter
    env.reset(seed=seed)
    twin.reset(seed=seed)
    while env.agents:
        env.step(pd_actions(env))
        twin.step(pd_actions(twin))
        assert world_nearest(twin) == world_nearest(env) >= env.shield.params.r_s - 1e-6
    assert twin.stats.min_distance == env.stats.min_distance
    assert env.stats.fallback_count.sum() == 0 and np.isfinite(env.stats.min_distance).all()


@pytest.mark.parametrize("num_cpus", [0, 2])
def test_supersuit_vector_env_of_filtered_mpe_keeps_the_shield(num_cpus):
    """SuperSuit's PettingZoo-to-SB3 path re-creates the env (in-process, or in worker
    processes): every env of the vector whose agents all started in the safe set keeps r_s."""
    ss = pytest.importorskip("supersuit")
    venv = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(SafetyFilter(spread(3))), 2, num_cpus=num_cpus, base_class="stable_baselines3"
    )
    try:
        obs, _ = venv.venv.reset(seed=0)
        checked = 0
        for _ in range(120):
            u = np.clip((-3.0 * obs[:, 2:4] - 1.0 * obs[:, 0:2]) / 5.0, -1, 1)  # obs: velocity, position, ...
            zero = np.zeros(len(u))
            actions = np.stack([zero, np.maximum(-u[:, 0], 0), np.maximum(u[:, 0], 0),
                                np.maximum(-u[:, 1], 0), np.maximum(u[:, 1], 0)], axis=-1)  # fmt: skip
            obs, _, _, infos = venv.step(actions.astype(np.float32))
            for start in range(0, len(infos), 3):  # one env's three agents
                env_infos = infos[start : start + 3]
                if all("cbf" in info and info["cbf"]["in_safe_set"] for info in env_infos):
                    assert min(info["nearest_distance"] for info in env_infos) >= 0.32 - 1e-6
                    checked += 1
    finally:
        venv.close()
    assert checked > 50


def test_flat_infos_have_the_same_numeric_keys_at_reset_and_step():
    """infos="flat" (TorchRL's tensors): every key at reset is there at every step, all numbers."""
    env = SafetyFilter(spread(), infos="flat")
    _, at_reset = env.reset(seed=1001)
    _, _, _, _, at_step = env.step(pd_actions(env))
    for agent in env.agents:
        assert set(at_reset[agent]) == set(at_step[agent]) >= {"cbf_feasible", "nearest_distance", "collision"}
        assert all(isinstance(value, (bool, int, float)) for value in at_step[agent].values())


def test_torchrl_pettingzoo_wrapper_on_filtered_mpe():
    """TorchRL's wrapper as its docs use it (check_env_specs, then a rollout) on a filtered mpe2
    env: the shield holds on every step of the rollout, from a safe start."""
    pytest.importorskip("torchrl")
    import torch
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = SafetyFilter(spread(3), infos="flat")
    wrapped = PettingZooWrapper(env=env, return_state=False, use_mask=False, categorical_actions=False)
    check_env_specs(wrapped)
    wrapped.set_seed(1001)  # a start in the safe set (seeds 1000 on: the benchmark's held-out ones)

    def push_to_centre(td):
        actions = pd_actions(env)
        td["agent", "action"] = torch.as_tensor(np.stack([actions[a] for a in env.possible_agents]))
        return td

    rollout = wrapped.rollout(60, policy=push_to_centre, auto_reset=False, tensordict=wrapped.reset())
    info = rollout["next", "agent", "info"]
    assert bool(rollout["agent", "info", "cbf_in_safe_set"][0].all())
    assert float(info["nearest_distance"].min()) >= env.shield.params.r_s - 1e-6
    assert float(info["cbf_correction"].max()) > 0.1  # the shield acted


def test_filtering_an_adapted_env_twice_is_an_error():
    with pytest.raises(InvalidArgumentError, match="already filtered"):
        SafetyFilter(SafetyFilter(spread()))


def test_the_own_env_example_passes_the_api_test_and_keeps_its_discs_apart():
    parallel_api_test(SafetyFilter(own_env.Discs()), num_cycles=100)
    env = SafetyFilter(own_env.Discs(n=6))
    obs, _ = env.reset(seed=0)
    assert env.shield.params.integrator == "semi_implicit" and env.shield.params.damping == 0.1
    while env.agents:
        obs, _, _, _, infos = env.step({a: -obs[a][:2] for a in env.agents})
        p = env.unwrapped.p
        gaps = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.diag(np.full(len(p), np.inf))
        assert gaps.min() >= env.shield.params.r_s - 1e-6
    pickle.loads(pickle.dumps(env))  # the adapter holds no env reference


def test_params_take_the_envs_dynamics_and_keep_the_users_gains():
    env = SafetyFilter(spread(), params=CBFParams(gamma=4.0, t_c=0.2, r_s=0.4))
    params = env.shield.params
    assert (params.gamma, params.t_c, params.r_s) == (4.0, 0.2, 0.4)
    assert (params.dt, params.damping, params.integrator) == (0.1, 0.25, "euler")


def test_bad_envs_and_options_get_one_clear_error_each():
    with pytest.raises(InvalidArgumentError, match="continuous_actions=True"):
        SafetyFilter(simple_spread_v4.parallel_env())
    with pytest.raises(InvalidArgumentError, match="u_max"):
        SafetyFilter(spread(), u_max=1.0)
    with pytest.raises(InvalidArgumentError, match="liveness"):
        SafetyFilter(spread(), liveness="roundabout")

    class Bare(own_env.Discs):
        def cbf_adapter(self):
            return None

    with pytest.raises(InvalidArgumentError, match="cbf_adapter"):
        SafetyFilter(Bare())

    class Lacking(DynamicsAdapter):
        def check(self, env):
            from cbf_marl.adapters import require

            require(env, "world.dt", what="this adapter")

    with pytest.raises(InvalidArgumentError, match="'world.dt'"):
        SafetyFilter(own_env.Discs(), adapter=Lacking())
    with pytest.raises(InvalidArgumentError, match="damping"):
        Dynamics(dt=0.1, damping=1.0, integrator="euler").params(1.0, None, 0.2)


def test_bad_actions_are_refused_by_agent():
    env = SafetyFilter(spread())
    env.reset(seed=0)
    actions = pd_actions(env)
    actions["agent_1"] = np.array([0, np.nan, 0, 0, 0], np.float32)
    with pytest.raises(InvalidArgumentError, match="agent_1"):
        env.step(actions)
    actions = pd_actions(env)
    del actions["agent_2"]
    with pytest.raises(InvalidArgumentError, match="agent_2"):
        env.step(actions)
