"""The obstacle stress set on a few random worlds: Theorem 2-O and its lemma where nobody chose the world."""

from __future__ import annotations

import pytest

from cbf_marl.experiments.stress import random_world, run_world


def test_random_worlds_are_valid_and_reproducible():
    one, again = random_world(5), random_world(5)
    assert one.n_agents == again.n_agents and (one.starts == again.starts).all()
    assert 3 <= one.n_agents <= 50 and 0.3 <= one.gamma <= 20.0
    clearance = one.obstacles.distances(one.starts.reshape(-1, 2)).min()
    assert clearance >= 0.08  # every start at least r_s from every obstacle


@pytest.mark.parametrize("world", [3, 8])
@pytest.mark.parametrize("scheme", ["asymmetric", "need_share"])
@pytest.mark.parametrize("method", ["none", "detour"])
def test_no_qp_loses_its_solution_and_nothing_is_touched_in_a_random_world(world, scheme, method):
    row = run_world(random_world(world, n_envs=2), scheme, method, steps=120)
    assert row["no_solution_robot_steps"] == 0
    assert row["collision_env_steps"] == 0
    assert row["min_distance_over_r_s"] >= 1 - 1e-6
    assert row["min_obstacle_distance_over_r_o"] >= 1 - 1e-6
