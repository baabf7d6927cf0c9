"""Certificates beyond the brake (docs/liveness.md, "Beyond the brake certificate"): the rows in a
frame moving at a velocity every robot knows (``frame_velocity``), Theorem 2 in that frame, the
cruise limit lifted for a file moving with it, and the counterexample of a per-pair gamma."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import cbf, qp
from cbf_marl.engine import Sensed
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.params import CBFParams
from cbf_marl.shield import CBFShield
from cbf_marl.sources import Obstacles
from tests.test_sampled import random_sampled_safe_state

PARAMS = CBFParams(1.0, 0.025, 0.08, dt=0.025)


def sensed(p, v):
    p, v = np.asarray(p, dtype=float)[None], np.asarray(v, dtype=float)[None]
    return Sensed(p, v, None, None, p + 5.0)


@settings(max_examples=120, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 9),
    wx=st.floats(-3, 3),
    wy=st.floats(-3, 3),
    scheme=st.sampled_from(["asymmetric", "need_share"]),
    mean=st.booleans(),
)
def test_theorem_2_in_a_moving_frame(seed, n, wx, wy, scheme, mean):
    """In the sampled-data safe set, the brake toward the frame's velocity, -K (v_i - w), satisfies
    every row of every robot (so every QP has a solution), and each pair's two rows add up to the
    same twice (10-D) as in the ground frame, for any w (a constant, or the env's mean)."""
    rng = np.random.default_rng(seed)
    p, v = random_sampled_safe_state(rng, n, PARAMS.r_s, PARAMS.t_c)
    frame = "mean" if mean else (wx, wy)
    w = v.mean(axis=0) if mean else np.array([wx, wy])
    rows = CBFShield(scheme, PARAMS, frame_velocity=frame, compute="numpy").constraints(sensed(p, v))
    ground = CBFShield(scheme, PARAMS, compute="numpy").constraints(sensed(p, v))
    certificate = -PARAMS.brake_gain * (v - w)
    np.testing.assert_allclose(rows.brake[0], certificate, atol=1e-12)
    slack = rows.b[0] - np.einsum("ijk,ik->ij", rows.a[0], certificate)
    assert np.all((slack / (1 + np.abs(rows.b[0])))[rows.mask[0]] >= -1e-9)
    assert qp.solve(rng.normal(0, 10, (1, n, 2)), rows).feasible.all()
    pair_sum = rows.b[0] + rows.b[0].T
    np.testing.assert_allclose(pair_sum[rows.mask[0]], (ground.b[0] + ground.b[0].T)[rows.mask[0]], atol=1e-9)


@pytest.mark.parametrize("scheme", ["asymmetric", "need_share"])
def test_a_file_moving_with_the_frame_coasts_past_the_cruise_limit(scheme):
    """Two robots in file at 0.6 m/s, 3 r_s apart: at gamma 1 the ground frame's rows make the
    follower brake (the cruise limit is 0.078 / 0.156 m/s); in the frame of the file's velocity,
    or of the two robots' mean velocity, both coast."""
    d, speed = 0.24, 0.6
    state = sensed([[0.0, 0.0], [d, 0.0]], [[speed, 0.0], [speed, 0.0]])
    ground = CBFShield(scheme, PARAMS, compute="numpy")(state, np.zeros((1, 2, 2)))
    assert ground.u[0, 0, 0] < -1.0  # the follower brakes
    for frame in ((speed, 0.0), "mean"):
        moving = CBFShield(scheme, PARAMS, frame_velocity=frame, compute="numpy")(state, np.zeros((1, 2, 2)))
        np.testing.assert_allclose(moving.u, 0.0, atol=1e-12)
        assert moving.certified.all()


def test_a_per_pair_gamma_can_leave_a_robot_without_a_solution():
    """The candidate 'gamma large while a pair separates, small while it closes' with the (42)
    rows: a robot between a leader that pulls away (gamma 40) and a follower that closes on it
    (gamma 1), both pairs in the sampled set, gets rows with no common input (with either gamma for
    both pairs it has one: Theorem 2; docs/liveness.md)."""
    p = np.array([[0.0, 0.0], [0.0801, 0.0], [-0.09, 0.0]])  # i, the leader j ahead, the follower k behind
    v = np.array([[0.5, 0.0], [0.9, 0.0], [0.6, 0.0]])
    rows = []
    for other, gamma in ((1, 40.0), (2, 1.0)):
        params = PARAMS.replace(gamma=gamma)
        one = cbf.rows((p[other] - p[0])[None, None, None], (v[other] - v[0])[None, None, None], v[:1][None],
                       np.ones((1, 1, 1), dtype=bool), scheme="asymmetric", params=params)  # fmt: skip
        rows.append((one.a[0, 0, 0] / one.row_norm, one.b[0, 0, 0] / one.row_norm))
    (a_j, b_j), (a_k, b_k) = rows
    # both normals lie on the x axis, opposite: u_x <= b_j and -u_x <= b_k, empty when b_j + b_k < 0
    assert a_j[0] > 0.99 and a_k[0] < -0.99
    assert b_j + b_k < 0
    for gamma in (1.0, 40.0):  # one gamma for both pairs: a solution, as Theorem 2 says
        same = cbf.constraints(p, v, scheme="asymmetric", params=PARAMS.replace(gamma=gamma))
        assert qp.solve(np.zeros((3, 2)), same).feasible[0]
    for other, gamma in ((1, 40.0), (2, 1.0)):  # each pair is in its set: the empty polygon is the rule's fault
        params = PARAMS.replace(gamma=gamma)
        assert cbf.h_sampled((p[other] - p[0])[None], (v[other] - v[0])[None], params)[0] >= 0


def test_a_speed_dependent_horizon_per_pair_can_leave_a_robot_without_a_solution():
    """The candidate 'a longer horizon T_c while a pair closes' (0.1 s, and dt = 0.025 s, the
    least the sampled-data proof admits, while it separates) with the (42) rows: in a file at
    about 1 m/s, a robot between a leader that draws away and a follower that closes on it, both
    pairs in their sampled sets, gets rows with no common input. The brake certificate's gain
    ``m (gamma + 1/T_c)`` then differs between its two pairs, as with a per-pair gamma (above);
    one horizon for both pairs has a solution (Theorem 2-D; docs/liveness.md)."""
    p = np.array([[0.0, 0.0], [0.2, 0.0], [-0.2, 0.0]])  # i, the leader j ahead, the follower k behind
    v = np.array([[1.0, 0.0], [1.1, 0.0], [1.05, 0.0]])
    horizons = ((1, 0.025), (2, 0.1))  # j separates from i, k closes on i
    rows = []
    for other, t_c in horizons:
        params = PARAMS.replace(t_c=t_c)
        assert cbf.h_sampled((p[other] - p[0])[None], (v[other] - v[0])[None], params)[0] >= 0  # in its set
        one = cbf.rows((p[other] - p[0])[None, None, None], (v[other] - v[0])[None, None, None], v[:1][None],
                       np.ones((1, 1, 1), dtype=bool), scheme="asymmetric", params=params)  # fmt: skip
        rows.append((one.a[0, 0, 0] / one.row_norm, one.b[0, 0, 0] / one.row_norm))
    (a_j, b_j), (a_k, b_k) = rows
    assert a_j[0] > 0.99 and a_k[0] < -0.99  # u_x <= b_j and -u_x <= b_k
    assert b_j + b_k < 0
    for t_c in (0.025, 0.1):  # one horizon for both pairs: a solution
        same = cbf.constraints(p, v, scheme="asymmetric", params=PARAMS.replace(t_c=t_c))
        assert qp.solve(np.zeros((3, 2)), same).feasible[0]


def test_bad_frames_get_one_clear_error():
    with pytest.raises(InvalidArgumentError, match="frame_velocity must be"):
        CBFShield("asymmetric", PARAMS, frame_velocity=(1.0, np.nan))
    with pytest.raises(InvalidArgumentError, match="frame_velocity must be"):
        CBFShield("asymmetric", PARAMS, frame_velocity="median")
    for options in ({"u_max": 2.0}, {"field_of_view": 240.0}, {"sources": [Obstacles(circles=[(0, 0, 0.1)])]}):
        with pytest.raises(InvalidArgumentError, match="frame_velocity: not with"):
            CBFShield("asymmetric", PARAMS, frame_velocity=(0.5, 0.0), **options)
    with pytest.raises(InvalidArgumentError, match="frame_velocity: not with"):
        CBFShield("asymmetric", PARAMS, frame_velocity="mean").with_sources([Obstacles(circles=[(0, 0, 0.1)])])
    assert CBFShield("centralized", PARAMS, frame_velocity="mean").frame_velocity == "mean"  # the same QP in any frame


def test_evaluate_takes_the_frame_for_the_decentralized_filters():
    """``evaluate(..., frame_velocity="mean")`` (``cbf-marl evaluate --frame-velocity mean``):
    need_share's rows change, the centralized QP's (the same in every frame) do not."""
    from cbf_marl.experiments.evaluation import evaluate

    kwargs = {"episodes": 2, "scenario": "crossing_flows", "n_agents": 8}
    ground = evaluate(["pd"], ["need_share", "centralized"], **kwargs)
    framed = evaluate(["pd"], ["need_share", "centralized"], frame_velocity="mean", **kwargs)
    by = {r["scheme"]: r for r in ground}, {r["scheme"]: r for r in framed}
    assert by[0]["need_share"]["mean_correction"] != by[1]["need_share"]["mean_correction"]
    assert by[0]["centralized"]["mean_correction"] == by[1]["centralized"]["mean_correction"]
    assert by[1]["need_share"]["collision_episodes"] == 0
