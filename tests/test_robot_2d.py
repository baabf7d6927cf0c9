"""The paper's robots in 2D (``robot_2d``, ``robot_2d_crossing``): Section 6's parameters without
the rails, through the env, the filter with realistic noise and delay declared, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import InvalidArgumentError, UnsafeStateError
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine


@pytest.mark.parametrize("name", ["robot_2d", "robot_2d_crossing"])
def test_section_6_parameters_without_the_rails(name):
    scenario = make_scenario(name)
    assert (scenario.cbf.r_s, scenario.cbf.t_c, scenario.cbf.gamma, scenario.dt) == (0.4, 0.1, 0.3, 0.1)
    assert not scenario.rail and scenario.position_noise == 0.01


@pytest.mark.parametrize("n", [4, 7])
def test_robot_2d_squeezes_the_centre_robot_from_every_side(n):
    """Robot 0 at rest at the centre; the others evenly on the circle of radius gap, each at
    speed toward the centre (checked against the geometry)."""
    scenario = make_scenario("robot_2d", n_agents=n, gap=2.0, speed=0.25)
    p, v = scenario.nominal_state()
    np.testing.assert_array_equal(p[0], scenario.goal)
    np.testing.assert_array_equal(v[0], 0.0)
    np.testing.assert_allclose(np.linalg.norm(p[1:], axis=-1), 2.0)
    np.testing.assert_allclose(v[1:], -0.25 * p[1:] / 2.0)  # toward the centre
    angles = np.sort(np.mod(np.arctan2(p[1:, 1], p[1:, 0]), 2 * np.pi))
    np.testing.assert_allclose(np.diff(angles), 2 * np.pi / (n - 1))
    u = scenario.nominal_input(p, v)
    np.testing.assert_array_equal(u[0], 0.0)  # the deadband keeps the centre robot's push 0
    np.testing.assert_allclose(np.linalg.norm(u[1:], axis=-1), 0.05)


def test_robot_2d_crossing_goes_to_the_opposite_points():
    scenario = make_scenario("robot_2d_crossing", n_agents=5)
    p, v = scenario.nominal_state()
    np.testing.assert_allclose(scenario.nominal_goals(), -p)
    np.testing.assert_allclose(np.einsum("nk,nk->n", v, -p) / scenario.gap, 0.3)


def test_in_2d_only_the_symmetric_split_loses_its_solution():
    """The squeeze without the rails, the paper's rows (10) and the LiDAR's noise (as Figs. 12-13)."""
    scenario = make_scenario("robot_2d")
    seeds = list(range(4000, 4010))
    symmetric = run_episodes(scenario, "symmetric", seeds=seeds, discrete_time=False)
    asymmetric = run_episodes(scenario, "asymmetric", seeds=seeds, discrete_time=False)
    assert (symmetric.no_solution_steps.sum(-1) > 0).all()
    assert asymmetric.no_solution_steps.sum() == 0


@pytest.mark.parametrize("name", ["robot_2d", "robot_2d_crossing"])
def test_realistic_noise_and_delay_declared_keep_every_pair_apart(name):
    """Bounded LiDAR noise (0.01 m, 0.02 m/s) told to the filter and a one-step delay predicted,
    with a liveness method for the crossing: no pair below r_s between samples."""
    scenario = make_scenario(name, noise="bounded", control_delay=1)
    batch = run_episodes(
        scenario, "asymmetric", seeds=list(range(4000, 4008)), noise_bound=(0.01, 0.02), predict_delay=True,
        liveness="roundabout",
    )  # fmt: skip
    assert batch.collisions.sum() == 0
    assert batch.min_distance_per_step.min() >= scenario.cbf.r_s


def test_a_bound_too_tight_for_the_start_speed_is_refused_naming_it():
    """With T_c = 0.1 the brake input is about 6.9 v: 0.3 m/s needs u_max >= 2.1 m/s^2."""
    scenario = make_scenario("robot_2d")
    engine = RendezvousEngine(scenario, 1)
    shielded = ShieldedEngine(engine, CBFShield("asymmetric", scenario.cbf.replace(dt=0.1), u_max=1.0))
    with pytest.raises(UnsafeStateError, match="speed"):
        shielded.reset([0])
    ShieldedEngine(engine, CBFShield("asymmetric", scenario.cbf.replace(dt=0.1), u_max=2.2)).reset([0])


@pytest.mark.parametrize(("field", "value"), [("gap", 0.0), ("gap", np.nan), ("speed", -0.1)])
def test_bad_layout_is_named(field, value):
    with pytest.raises(InvalidArgumentError, match=field):
        make_scenario("robot_2d", **{field: value})
