"""Differential-drive robots through a look-ahead point: the map between the drive's inputs and the
point's acceleration, checked against a fine simulation of the whole unicycle; the bodies' axles
keep ``body_distance`` wherever the points keep ``r_s``; the env option and bad input."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import rendezvous_v0
from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params
from cbf_marl.unicycle import axle_of, heading_after, point_input, point_of, unicycle_input
from cbf_marl.wrappers import SafetyFilter

finite = st.floats(-3.0, 3.0)


@settings(max_examples=200, deadline=None)
@given(wx=finite, wy=finite, vx=finite, vy=finite, theta=st.floats(-4.0, 4.0), look_ahead=st.floats(0.01, 0.5))
def test_the_drive_map_inverts(wx, wy, vx, vy, theta, look_ahead):
    w, qdot = np.array([wx, wy]), np.array([vx, vy])
    a, alpha = unicycle_input(w, qdot, np.float64(theta), look_ahead)
    np.testing.assert_allclose(point_input(a, alpha, qdot, np.float64(theta), look_ahead), w, atol=1e-9)


def _unicycle_rate(state, w, look_ahead):
    """The whole unicycle (x, y, theta, v, omega) with the drive's inputs from the map at every instant."""
    x, y, theta, v, omega = state
    h = np.array([np.cos(theta), np.sin(theta)])
    h_perp = np.array([-np.sin(theta), np.cos(theta)])
    qdot = v * h + look_ahead * omega * h_perp
    a, alpha = unicycle_input(w, qdot, np.float64(theta), look_ahead)
    return np.array([v * h[0], v * h[1], omega, a, alpha])


@settings(max_examples=30, deadline=None)
@given(
    wx=finite, wy=finite, v=st.floats(-1.0, 1.0), omega=st.floats(-3.0, 3.0), theta=st.floats(-3.0, 3.0),
    look_ahead=st.floats(0.03, 0.3),
)  # fmt: skip
def test_the_point_of_a_simulated_unicycle_is_a_double_integrator(wx, wy, v, omega, theta, look_ahead):
    """Integrate the unicycle itself (RK4, 200 substeps of a 0.05 s step) with the drive applying
    the map continuously: its look-ahead point ends where the held double integrator does, and its
    heading where :func:`heading_after` puts it."""
    dt, n = 0.05, 200
    w = np.array([wx, wy])
    state = np.array([0.3, -0.2, theta, v, omega])
    h, h_perp = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
    q0 = state[:2] + look_ahead * h
    qdot0 = v * h + look_ahead * omega * h_perp
    step = dt / n
    for _ in range(n):
        k1 = _unicycle_rate(state, w, look_ahead)
        k2 = _unicycle_rate(state + 0.5 * step * k1, w, look_ahead)
        k3 = _unicycle_rate(state + 0.5 * step * k2, w, look_ahead)
        k4 = _unicycle_rate(state + step * k3, w, look_ahead)
        state = state + (step / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    q_end = point_of(state[:2], np.float64(state[2]), look_ahead)
    np.testing.assert_allclose(q_end, q0 + qdot0 * dt + 0.5 * w * dt * dt, atol=1e-9)
    theta_end = heading_after(np.float64(theta), qdot0, w, look_ahead, dt)
    assert abs(np.angle(np.exp(1j * (theta_end - state[2])))) < 1e-7


def test_the_axles_keep_the_body_distance_through_an_episode():
    """diff_drive_swap behind need_share + roundabout: the points' exact closest approach is at
    least r_s, every axle is look_ahead behind its point, and axles stay body_distance apart."""
    scenario = make_scenario("diff_drive_swap")
    engine = RendezvousEngine(scenario, 3)
    shielded = ShieldedEngine(
        engine, CBFShield("need_share", sampled_params(scenario.cbf, scenario.dt, True), liveness="roundabout")
    )
    shielded.reset([5, 6, 7])
    axle_gap, turned = np.inf, 0.0
    start = engine.headings.copy()
    for _ in range(400):
        result, _ = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        assert result.nearest_distance.min() >= scenario.cbf.r_s - 1e-9
        axles = engine.axles()
        np.testing.assert_allclose(np.linalg.norm(engine.positions - axles, axis=-1), scenario.look_ahead)
        gaps = np.linalg.norm(axles[:, :, None] - axles[:, None], axis=-1) + 1e9 * np.eye(scenario.n_agents)
        axle_gap = min(axle_gap, gaps.min())
        turned = max(turned, float(np.abs(engine.headings - start).max()))
    assert axle_gap >= scenario.body_distance
    assert turned > 0.1  # the robots steer


def test_a_copy_of_the_filtered_env_steers_as_the_original():
    """A copy (a fresh env with the same shield, as every copy path) reset to the same seed has
    the original's headings and trajectory, and its points keep r_s."""
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="diff_drive_swap"), scheme="asymmetric")
    twin = copy.deepcopy(env)
    env.reset(seed=2)
    twin.reset(seed=2)
    actions = {a: np.array([0.3, -0.1]) * (1 + k) for k, a in enumerate(env.agents)}
    for _ in range(40):
        _, _, _, _, infos = env.step(actions)
        twin.step(actions)
        assert min(info["nearest_distance"] for info in infos.values()) >= env.unwrapped.scenario.cbf.r_s - 1e-9
    a, b = env.unwrapped.engine, twin.unwrapped.engine
    np.testing.assert_array_equal(a.headings, b.headings)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.state().shape[-1] == a.state_dim  # the headings are in the global state


def test_initial_headings_follow_the_velocity_else_the_goal():
    scenario = make_scenario("antipodal_swap", n_agents=4, look_ahead=0.02)
    engine = RendezvousEngine(scenario, 1)
    engine.reset([0])
    toward = engine.goals[0] - engine.positions[0]
    np.testing.assert_allclose(engine.headings[0], np.arctan2(toward[:, 1], toward[:, 0]))
    engine.reset(positions=engine.positions[0], velocities=np.tile([0.0, 0.2], (4, 1)))
    np.testing.assert_allclose(engine.headings[0], np.pi / 2)


def test_the_axle_is_behind_the_point():
    theta = np.array([0.0, np.pi / 2])
    q = np.array([[1.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(axle_of(q, theta, 0.1), [[0.9, 1.0], [0.0, -0.1]], atol=1e-15)


@pytest.mark.parametrize(
    ("changes", "message"),
    [({"look_ahead": 0.04}, "look_ahead must be below r_s / 2 = 0.04"), ({"look_ahead": -0.01}, "look_ahead"),
     ({"look_ahead": np.nan}, "look_ahead")],
)  # fmt: skip
def test_a_bad_look_ahead_is_named(changes, message):
    with pytest.raises(InvalidArgumentError, match=message):
        make_scenario("paper_2d", **changes)


def test_no_look_ahead_on_the_rail():
    with pytest.raises(InvalidArgumentError, match="on the rail"):
        make_scenario("robot_experiment", look_ahead=0.05)


def test_point_robots_have_no_drive_inputs():
    engine = RendezvousEngine(make_scenario("paper_2d"), 1)
    with pytest.raises(InvalidArgumentError, match="drive_inputs"):
        engine.drive_inputs(np.zeros((1, 20, 2)))
