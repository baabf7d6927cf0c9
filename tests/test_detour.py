"""The detour liveness method: robots round obstacles and through doorways, the rows untouched."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbf_marl import liveness
from cbf_marl.engine import Sensed
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield
from cbf_marl.sources import Obstacles


def _brute_segments_distance(p, g, a, b, samples=601):
    s = np.linspace(0.0, 1.0, samples)
    one = p + s[:, None] * (g - p)
    two = a + s[:, None] * (b - a)
    return np.linalg.norm(one[:, None] - two[None], axis=-1).min()


def test_segment_distances_against_dense_sampling():
    rng = np.random.default_rng(3)
    for _ in range(40):
        p, g, a, b = rng.uniform(-1, 1, (4, 2))
        exact, brute = liveness.segments_distance(p, g, a, b), _brute_segments_distance(p, g, a, b)
        assert brute - 5e-3 <= exact <= brute + 1e-12  # 5e-3: the sampling's resolution
    assert liveness.segments_distance(np.array([-1.0, 0]), np.array([1.0, 0]), np.array([0, -1.0]),
                                      np.array([0, 1.0])) == 0.0  # fmt: skip


def test_the_tangent_touches_the_disc_on_the_side_asked():
    """Outside the disc the direction is tangent (the centre is exactly ``radius`` from the line),
    with the disc on the robot's right for side +1; inside it is across the centre's direction."""
    rng = np.random.default_rng(5)
    offset = rng.uniform(-2, 2, (50, 2))
    d = np.linalg.norm(offset, axis=-1)
    radius = 0.8 * d
    for side in (1.0, -1.0):
        t = liveness.tangent_direction(offset, radius, np.full(50, side))
        cross = t[:, 0] * offset[:, 1] - t[:, 1] * offset[:, 0]  # < 0: the centre is on the right
        np.testing.assert_allclose(np.abs(cross), radius, rtol=1e-12)
        assert np.all(np.sign(cross) == -side)
        assert np.all((t * offset).sum(-1) > 0)  # forward, toward the disc's side
    inside = liveness.tangent_direction(offset, 2 * d, np.ones(50))
    np.testing.assert_allclose((inside * offset).sum(-1), 0.0, atol=1e-12)


def test_discs_that_no_robot_passes_between_are_one_cluster():
    grown = 0.08
    circles = np.array([[0.0, 0.0, 0.2], [0.5, 0.0, 0.2], [1.0, 0.0, 0.2], [3.0, 0.0, 0.2]])
    labels = liveness.disc_clusters(circles, grown)  # gaps 0.1 < 2 grown: chained; the last is apart
    assert labels[0] == labels[1] == labels[2] != labels[3]


def test_a_wall_built_against_the_box_has_a_closed_end():
    obstacles = make_scenario("doorway", n_agents=8).obstacles
    closed = liveness.closed_ends(obstacles, obstacles.clearance(make_scenario("doorway").cbf))
    # each wall runs from the gap to the box: its box end is closed, its gap end open
    for (_, y0, _, y1), shut in zip(obstacles.segments, closed, strict=True):
        at_box = [abs(y) >= obstacles.box[3] - 1e-9 for y in (y0, y1)]
        assert list(shut) == at_box


def test_without_obstacles_the_detour_is_the_roundabout():
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5, 0.5, (2, 12, 2))
    v = rng.normal(0, 0.05, (2, 12, 2))
    goals = rng.uniform(-1, 1, (2, 12, 2))
    u = rng.normal(0, 1, (2, 12, 2))
    params = make_scenario("antipodal_swap").cbf
    sensed = Sensed(p, v, None, None, goals)
    np.testing.assert_array_equal(
        liveness.Detour()(sensed, u, params, None), liveness.Roundabout()(sensed, u, params, None)
    )


def test_robots_behind_a_disc_go_round_it_only_with_the_detour():
    """Two robots swap places through a disc's centre (antipodal, N = 2): the filter alone stops
    them at the disc (the projection of an input that points at its centre is zero), the
    roundabout too (no neighbour is in the way); the detour gets them home, never nearer the disc
    than the clearance and never without a solution."""
    disc = Obstacles(circles=[[0.0, 0.0, 0.2]])
    scenario = make_scenario("antipodal_swap", n_agents=2, gamma=5.0, obstacles=disc)
    start = tuple(x[None] for x in scenario.nominal_state())  # exactly on the line through the centre
    results = {
        method: run_episodes(scenario, "asymmetric", seeds=[0], liveness=method, cost_every=0, initial_states=start)
        for method in ("none", "roundabout", "detour")
    }
    assert not results["none"].success.any() and not results["roundabout"].success.any()
    assert results["detour"].success.all()
    assert results["detour"].min_obstacle_distance.min() >= disc.clearance(scenario.cbf) - 1e-6
    assert results["detour"].no_solution_episodes == 0


@pytest.mark.parametrize("name", ["doorway", "obstacle_field", "arena"])
def test_with_the_detour_no_qp_loses_its_solution_and_no_robot_touches_anything(name):
    """Only the reference changes, so Theorem 2-O holds as without it: episodes at gamma 5 behind
    the asymmetric and need_share rows have no no-solution step, no pair below r_s and no robot
    nearer an obstacle than its clearance (exact between samples)."""
    scenario = make_scenario(name, n_agents=8, gamma=5.0)
    for scheme in ("asymmetric", "need_share"):
        batch = run_episodes(scenario, scheme, seeds=[11, 12, 13], liveness="detour", cost_every=0, steps=300)
        assert batch.no_solution_episodes == 0
        assert batch.min_distance >= scenario.cbf.r_s - 1e-6
        assert batch.min_obstacle_distance.min() >= scenario.obstacles.clearance(scenario.cbf) - 1e-6


def test_the_detours_rows_are_the_schemes_rows():
    """The shield with the detour solves the QP of its reference over the same rows as without."""
    scenario = make_scenario("doorway", n_agents=8, gamma=5.0)
    from cbf_marl.engine import RendezvousEngine

    engine = RendezvousEngine(scenario, 2)
    engine.reset([1, 2])
    sensed = engine.sense()
    u = scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
    params = scenario.cbf.replace(dt=scenario.dt)
    with_detour = CBFShield("asymmetric", params, liveness="detour", sources=[scenario.obstacles], compute="numpy")
    plain = CBFShield("asymmetric", params, sources=[scenario.obstacles], compute="numpy")
    out = with_detour(sensed, u)
    reference = liveness.reference("detour", sensed, u, params, None)
    again = plain(sensed, reference)
    np.testing.assert_allclose(out.u, again.u, atol=1e-12)
    assert not math.isclose(float(np.abs(reference - u).max()), 0.0)  # the walls block some robot's path
