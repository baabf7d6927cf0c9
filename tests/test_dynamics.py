import numpy as np

from cbf_marl import dynamics, rendezvous_v0


def test_constant_input_matches_closed_form():
    """p(t) = p0 + v0 t + u t^2 / (2m), v(t) = v0 + u t / m, to 1e-12 after many steps."""
    env = rendezvous_v0.parallel_env(
        scenario="paper_2d",
        n_agents=2,
        max_cycles=200,
        radius=3.0,
        position_perturbation=0.0,
        velocity_perturbation=0.0,
    )
    p0 = np.array([[1.0, 2.0], [-3.0, 0.5]])
    v0 = np.array([[0.3, -0.2], [0.0, 0.1]])
    env.reset(seed=0, options={"positions": p0, "velocities": v0})
    u = {"robot_0": np.array([0.25, -0.5]), "robot_1": np.array([-1.0, 0.125])}
    steps = 160
    for _ in range(steps):
        env.step(u)
    t = steps * env.scenario.dt
    ua = np.stack([u["robot_0"], u["robot_1"]])
    np.testing.assert_allclose(env.engine.positions[0], p0 + v0 * t + 0.5 * ua * t**2, atol=1e-12, rtol=0)
    np.testing.assert_allclose(env.engine.velocities[0], v0 + ua * t, atol=1e-12, rtol=0)
    state = env.state()
    np.testing.assert_array_equal(state[:4], env.engine.positions[0].reshape(-1))
    np.testing.assert_array_equal(state[4:8], env.engine.velocities[0].reshape(-1))


def test_mass_scales_acceleration():
    p, v = dynamics.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[2.0, 0.0]]), mass=4.0, dt=1.0)
    np.testing.assert_allclose(p, [[0.25, 0.0]])
    np.testing.assert_allclose(v, [[0.5, 0.0]])


def test_pd_on_a_single_robot_converges_to_the_goal():
    env = rendezvous_v0.parallel_env(
        scenario="paper_2d",
        n_agents=2,
        max_cycles=6000,
        radius=1.0,
        position_perturbation=0.0,
        velocity_perturbation=0.0,
        goal=(0.5, -0.25),
        action_bound=np.inf,  # the PD input from 50 m away is far outside the scenario's default bound
    )
    obs, _ = env.reset(
        seed=0, options={"positions": np.array([[3.0, 1.0], [-50.0, -50.0]]), "velocities": np.zeros((2, 2))}
    )
    from cbf_marl.policies import PDPolicy

    pd = PDPolicy.from_scenario(env.scenario)
    while env.agents:
        actions = {a: pd(obs[a]) for a in env.agents}
        actions["robot_1"] = np.zeros(2)
        obs, *_ = env.step(actions)
    assert np.linalg.norm(env.engine.positions[0, 0] - [0.5, -0.25]) < 1e-5


def test_pd_policy_equals_the_formula():
    from cbf_marl.policies import PDPolicy

    env = rendezvous_v0.parallel_env()
    obs, _ = env.reset(seed=3)
    pd = PDPolicy.from_scenario(env.scenario)
    for i, agent in enumerate(env.agents):
        p, v = env.engine.positions[0, i], env.engine.velocities[0, i]
        np.testing.assert_allclose(pd(obs[agent]), 1.0 * (np.zeros(2) - p) - 0.3 * v, rtol=1e-6, atol=1e-6)
