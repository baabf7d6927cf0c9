"""The filter on VMAS's batched tensors: its integrator predicted, the shield holding in VMAS's
own physics (distances from VMAS's positions) where the bare env collides, and clear errors."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
vmas = pytest.importorskip("vmas")

from cbf_marl.adapters.vmas import VMASSafetyFilter, nearest_pair, pd_actions  # noqa: E402
from cbf_marl.errors import InvalidArgumentError  # noqa: E402
from tests.test_damped import simulate  # noqa: E402


def navigation(n_agents=20, num_envs=8, seed=9000, **kwargs):
    env = vmas.make_env("navigation", num_envs=num_envs, n_agents=n_agents, device="cpu",
                        continuous_actions=True, seed=seed, **kwargs)  # fmt: skip
    env.reset()
    return env


def test_the_filter_predicts_vmass_own_step():
    """The semi-implicit integrator with VMAS's drag and substeps lands where VMAS puts agents
    kept apart (no contact force acts), to VMAS's float32."""
    env = navigation(n_agents=4, num_envs=4, collisions=False)
    shield = VMASSafetyFilter(env)
    params = shield.params
    assert (params.integrator, params.substeps, params.damping) == ("semi_implicit", 2, 0.25)
    rng = np.random.default_rng(0)
    for _ in range(10):
        p, v = shield.state()
        actions = [torch.as_tensor(rng.uniform(-1, 1, (4, 2)), dtype=torch.float32) for _ in env.agents]
        u = torch.stack(actions, dim=1).double() * shield._gain
        points, v1 = simulate(p.numpy(), v.numpy(), u.numpy(), params)
        env.step(actions)
        p_after, v_after = shield.state()
        np.testing.assert_allclose(p_after.numpy(), points[-1], atol=1e-5)
        np.testing.assert_allclose(v_after.numpy(), v1, atol=1e-5)


def test_the_shield_holds_in_vmas_physics_where_the_env_alone_collides():
    """N = 20 navigation (6 envs, 40 steps, every start in the safe set as VMAS spawns them):
    with the filter no pair comes closer than r_s (VMAS's float32 positions, 1e-6) and every QP
    has a solution; the same pushes without it bring discs into contact."""
    env = navigation(num_envs=6)
    shield = VMASSafetyFilter(env)
    assert bool(shield.in_safe_set().all())
    r_s = shield.params.r_s
    for _ in range(40):
        _, _, _, infos = shield.step(pd_actions(env))
        assert all(bool(info["cbf_feasible"].all()) for info in infos)
        assert float(nearest_pair(env).min()) >= r_s - 1e-6
        assert min(float(info["nearest_distance"].min()) for info in infos) >= r_s - 1e-6
    alone = navigation(num_envs=6)
    touched = torch.zeros(6, dtype=torch.bool)
    for _ in range(20):
        alone.step(pd_actions(alone))
        touched |= nearest_pair(alone) < 0.2  # the two discs' radii
    assert bool(touched.any())


def test_float32_filtering_keeps_the_pairs_apart_too():
    env = navigation(num_envs=4)
    shield = VMASSafetyFilter(env, dtype=torch.float32, tol=1e-4)
    for _ in range(25):
        shield.step(pd_actions(env))
        assert float(nearest_pair(env).min()) >= shield.params.r_s - 1e-5


def test_bad_envs_and_actions_get_one_clear_error_each():
    discrete = vmas.make_env("navigation", num_envs=2, n_agents=3, device="cpu", continuous_actions=False, seed=0)
    with pytest.raises(InvalidArgumentError, match="continuous_actions=True"):
        VMASSafetyFilter(discrete)
    shield = VMASSafetyFilter(navigation(n_agents=3, num_envs=2))
    with pytest.raises(InvalidArgumentError, match="one \\(B, 2\\) tensor per agent"):
        shield.step([torch.zeros(2, 2)])
    with pytest.raises(InvalidArgumentError, match="finite"):
        shield.step([torch.full((2, 2), float("nan"))] * 3)
