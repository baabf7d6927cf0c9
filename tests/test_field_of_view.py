"""A limited field of view: rows only for the neighbours a robot senses, and the whole condition
for the pairs whose other robot cannot sense it (the responsibility rule). Every QP keeps a
solution in the safe set (the brake input satisfies every row); the rows against an independent
computation; 360 degrees is the filter without the option; bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cbf_marl import cbf
from cbf_marl.engine import Sensed
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.params import CBFParams
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield

PARAMS = CBFParams(gamma=5.0, t_c=0.025, r_s=0.08, dt=0.025)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 15),
    fov=st.floats(30.0, 360.0),
    scheme=st.sampled_from(["asymmetric", "need_share"]),
)
def test_every_qp_keeps_a_solution_in_the_safe_set(seed, n, fov, scheme):
    """In the safe set, each robot's brake input satisfies its rows for the neighbours it senses
    (Theorem 2-D) and the whole-condition rows, whose slack at the brake inputs is the sum of the
    two robots' own slacks there: the certificate holds for every robot, so every QP is feasible."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.3, 0.3, (1, n, 2)) * np.sqrt(n)
    v = rng.normal(0.0, 0.3, (1, n, 2))
    d = np.linalg.norm(p[0, :, None] - p[0, None], axis=-1) + np.eye(n)
    assume(d.min() >= PARAMS.r_s and cbf.lowest_h(p[0], v[0], PARAMS).min() >= 0.0)
    shield = CBFShield(scheme, PARAMS, field_of_view=fov, compute="numpy")
    out = shield(Sensed(p, v, None, None, p), rng.normal(0.0, 5.0, (1, n, 2)))
    assert out.certified.all() and out.result.feasible.all()


def test_the_rows_of_a_pair_seen_from_one_side():
    """Robot 0 drives at robot 1, which drives away from it (a 240-degree view sees 120 degrees
    each side of the motion): robot 0 keeps b_01 + b_10 - a_10 . u_1^brake, robot 1 no row."""
    p = np.array([[[0.0, 0.0], [0.3, 0.0]]])
    v = np.array([[[0.4, 0.0], [0.2, 0.05]]])
    sensed = Sensed(p, v, None, None, p)
    every = CBFShield("asymmetric", PARAMS, compute="numpy").constraints(sensed)
    seen = CBFShield("asymmetric", PARAMS, field_of_view=240.0, compute="numpy").constraints(sensed)
    brake_1 = cbf.brake_input(v[0, 1], PARAMS)
    expected = every.b[0, 0, 1] + every.b[0, 1, 0] - every.a[0, 1, 0] @ brake_1
    assert seen.mask[0, 0, 1] and not seen.mask[0, 1, 0]
    assert seen.b[0, 0, 1] == pytest.approx(expected, rel=1e-12)
    np.testing.assert_array_equal(seen.a[0, 0, 1], every.a[0, 0, 1])


def test_a_robot_at_rest_senses_every_direction():
    p = np.array([[[0.0, 0.0], [0.3, 0.0]]])
    v = np.array([[[0.0, 0.0], [0.3, 0.0]]])  # robot 1 moves away from robot 0, which stands
    seen = CBFShield("asymmetric", PARAMS, field_of_view=90.0, compute="numpy").constraints(Sensed(p, v, None, None, p))
    assert seen.mask[0, 0, 1] and not seen.mask[0, 1, 0]


def test_a_full_view_is_the_filter_without_the_option():
    scenario = make_scenario("paper_2d", gamma=5.0)
    plain = run_episodes(scenario, "asymmetric", seeds=[0, 1], steps=150)
    full = run_episodes(scenario, "asymmetric", seeds=[0, 1], steps=150, field_of_view=360.0)
    np.testing.assert_allclose(full.min_distance_per_step, plain.min_distance_per_step, rtol=1e-12)


def test_240_degrees_keep_the_goal_scenario_apart():
    """The measured envelope the docs give: a 240-degree view (the paper's LiDAR) behind the
    roundabout, antipodal_swap N = 20 at gamma 5: no pair below r_s (benchmarks/field_of_view.py)."""
    scenario = make_scenario("antipodal_swap", gamma=5.0, n_agents=20)
    batch = run_episodes(scenario, "asymmetric", seeds=[1000, 1001, 1002], field_of_view=240.0, liveness="roundabout")
    assert batch.collisions.sum() == 0 and batch.no_solution_steps.sum() == 0


@pytest.mark.parametrize("bad", [0.0, -30.0, 400.0, np.nan])
def test_a_field_of_view_outside_0_360_is_named(bad):
    with pytest.raises(InvalidArgumentError, match="field_of_view"):
        CBFShield("asymmetric", PARAMS, field_of_view=bad)


def test_no_field_of_view_for_the_centralized_qp():
    with pytest.raises(InvalidArgumentError, match="field_of_view.*centralized"):
        CBFShield("centralized", PARAMS, field_of_view=240.0)
