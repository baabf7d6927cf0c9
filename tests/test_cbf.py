import numpy as np
import pytest
from helpers import h_direct
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import CBFParams, InvalidArgumentError, UnknownNameError, UnsafeStateError, cbf, qp

PARAMS = CBFParams(gamma=2.0, t_c=0.025, r_s=0.5)


def random_state(rng, n, spread=3.0, speed=2.0, r_s=0.5):
    while True:
        p = rng.uniform(-spread, spread, (n, 2))
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(n) * 1e9
        if d.min() >= r_s:
            return p, rng.normal(0, speed, (n, 2))


def test_pair_terms_match_finite_differences():
    """Lf_h (13) and Lg_h (12) are the derivatives of h (8) along the pair dynamics (9)."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        p, v = rng.normal(size=2) * 2, rng.normal(size=2)
        eps = 1e-6
        grad_p = np.array(
            [
                (h_direct(p + eps * e, v, 0.025, 0.5) - h_direct(p - eps * e, v, 0.025, 0.5)) / (2 * eps)
                for e in np.eye(2)
            ]
        )
        grad_v = np.array(
            [
                (h_direct(p, v + eps * e, 0.025, 0.5) - h_direct(p, v - eps * e, 0.025, 0.5)) / (2 * eps)
                for e in np.eye(2)
            ]
        )
        assert cbf.h(p, v, PARAMS) == pytest.approx(h_direct(p, v, 0.025, 0.5), rel=1e-12)
        assert cbf.lf_h(p, v, PARAMS) == pytest.approx(grad_p @ v, rel=1e-6, abs=1e-8)
        np.testing.assert_allclose(cbf.lg_h(p, PARAMS), grad_v / PARAMS.mass, rtol=1e-6, atol=1e-9)
        assert cbf.h0(p, 0.5) == pytest.approx(np.hypot(*p) - 0.5)


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 8),
    scheme=st.sampled_from(["symmetric", "asymmetric", "need_share"]),
)
def test_rows_of_a_pair_add_up_to_twice_the_centralized_condition(seed, n, scheme):
    """(37) with w1_ij + w1_ji = 2 and w2_ij + w2_ji = 2 (40)-(41): rows (i,j) + (j,i) = 2 x (10)."""
    rng = np.random.default_rng(seed)
    p, v = random_state(rng, n)
    u = rng.normal(0, 5, (n, 2))
    rows = cbf.constraints(p, v, scheme=scheme, params=PARAMS)
    slack = rows.b - np.einsum("ijk,ik->ij", rows.a, u)  # b_ij - a_ij . u_i
    total = slack + slack.T
    condition = cbf.centralized_condition(p, v, u, PARAMS)
    off = ~np.eye(n, dtype=bool)
    np.testing.assert_allclose(total[off], 2 * condition[off], rtol=1e-10, atol=1e-9)


def test_speed_ratio_weights_add_to_one_as_printed():
    """(45) as printed: w2_ij + w2_ji = 1 (not 2), so speed_ratio rows do NOT add up to 2 x (10)."""
    rng = np.random.default_rng(1)
    p, v = random_state(rng, 6)
    v[0] = 0.0
    v[1] = 0.0  # both at rest: w2 = 1/2 each
    rows = cbf.constraints(p, v, scheme="speed_ratio", params=PARAMS)
    p_rel, v_rel = cbf.relative_states(p, v)
    off = ~np.eye(6, dtype=bool)
    safe = np.where(off[..., None], p_rel, 1.0)
    drift, barrier = cbf.lf_h(safe, v_rel, PARAMS), cbf.h(safe, v_rel, PARAMS)
    w2 = (rows.b - drift) / (PARAMS.gamma * barrier)
    np.testing.assert_allclose((w2 + w2.T)[off], 1.0, rtol=1e-9)
    assert w2[0, 1] == pytest.approx(0.5) and w2[1, 0] == pytest.approx(0.5)
    speeds = np.linalg.norm(v, axis=1)
    assert w2[2, 3] == pytest.approx(speeds[3] / (speeds[2] + speeds[3]))
    np.testing.assert_allclose(rows.a, 2 * cbf.lg_h(safe, PARAMS) * off[..., None], atol=1e-15)


def test_asymmetric_equals_the_weighted_form_with_weights_38_39():
    rng = np.random.default_rng(2)
    p, v = random_state(rng, 5)
    rows = cbf.constraints(p, v, scheme="asymmetric", params=PARAMS)
    for i in range(5):
        for j in range(5):
            if i == j:
                continue
            pr, vr = p[j] - p[i], v[j] - v[i]
            d = np.hypot(*pr)
            n = pr / d
            cross = pr[1] * vr[0] - pr[0] * vr[1]
            lf = vr @ n + 0.025 * cross**2 / d**3
            hh = d + 0.025 * vr @ n - 0.5
            w1 = (-2 * v[i] @ n + 0.025 * cross**2 / d**3) / lf  # (38)
            w2 = (d - 2 * v[i] @ n * 0.025 - 0.5) / hh  # (39)
            assert rows.b[i, j] == pytest.approx(w1 * lf + w2 * 2.0 * hh, rel=1e-9, abs=1e-9)
            w1_ji = (-2 * v[j] @ (-n) + 0.025 * cross**2 / d**3) / lf
            assert w1 + w1_ji == pytest.approx(2.0)


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 12),
    gamma=st.floats(0.05, 20),
    t_c=st.floats(0.005, 1.0),
    r_s=st.floats(0.05, 2.0),
    mass=st.floats(0.2, 5.0),
    scheme=st.sampled_from(["asymmetric", "need_share"]),
)
def test_theorem_2_brake_satisfies_every_asymmetric_row(seed, n, gamma, t_c, r_s, mass, scheme):
    """Theorem 2 for (42), and for every brake-certified split (need_share): the brake input
    satisfies every row whenever every distance is at least r_s, so every QP has a solution."""
    rng = np.random.default_rng(seed)
    params = CBFParams(gamma, t_c, r_s, mass)
    p, v = random_state(rng, n, spread=r_s * n, speed=3.0, r_s=r_s)
    if rng.random() < 0.3:  # some pairs exactly at r_s
        direction = rng.normal(size=2)
        p[1] = p[0] + r_s * direction / np.linalg.norm(direction)
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(n) * 1e9
        if d.min() < r_s * (1 - 1e-12):
            return
    rows = cbf.constraints(p, v, scheme=scheme, params=params)
    brake = cbf.brake_input(v, params)
    slack = rows.b - np.einsum("ijk,ik->ij", rows.a, brake)
    scale = 1 + np.abs(rows.b)
    assert np.all((slack / scale)[rows.mask] >= -1e-9)
    result = qp.solve(rng.normal(0, 10, (n, 2)), rows)
    assert result.feasible.all()


@pytest.mark.parametrize("speed", [0.5, 2.0, 5.0])
@pytest.mark.parametrize("gap", [0.55, 0.8, 2.0])
def test_section_3_squeeze(speed, gap):
    """A robot squeezed symmetrically has no input exactly when Lf_h + gamma h < 0 (28)."""
    p = np.array([[-gap, 0.0], [0.0, 0.0], [gap, 0.0]])
    v = np.array([[speed, 0.0], [0.0, 0.0], [-speed, 0.0]])
    p23, v23 = p[2] - p[1], v[2] - v[1]
    bound = cbf.lf_h(p23, v23, PARAMS) + PARAMS.gamma * cbf.h(p23, v23, PARAMS)
    sym = qp.solve(np.zeros((3, 2)), cbf.constraints(p, v, scheme="symmetric", params=PARAMS))
    asym = qp.solve(np.zeros((3, 2)), cbf.constraints(p, v, scheme="asymmetric", params=PARAMS))
    assert bool(sym.feasible[1]) == bool(bound >= 0)
    if bound < 0:  # least violation of the scaled rows: -bound / |a|
        assert sym.max_violation[1] == pytest.approx(-bound / (2 * PARAMS.t_c), rel=1e-9)
    assert asym.feasible.all()


def test_paper_1d_squeeze_happens():
    """Theorem 1: on the way in, Lf_h + gamma h of the centre robot becomes negative."""
    p = np.array([[-2.5, 0.0], [0.0, 0.0], [2.5, 0.0]])
    v = np.array([[4.3, 0.0], [0.0, 0.0], [-4.3, 0.0]])
    sym = qp.solve(np.zeros((3, 2)), cbf.constraints(p, v, scheme="symmetric", params=PARAMS))
    assert not sym.feasible[1] and sym.feasible[0] and sym.feasible[2]


def test_batch_axes_and_neighbor_radius():
    rng = np.random.default_rng(3)
    states = [random_state(rng, 7) for _ in range(4)]
    p = np.stack([s[0] for s in states])
    v = np.stack([s[1] for s in states])
    batched = cbf.constraints(p, v, scheme="asymmetric", params=PARAMS, neighbors=2.0)
    for e in range(4):
        single = cbf.constraints(p[e], v[e], scheme="asymmetric", params=PARAMS)
        dist = np.linalg.norm(p[e][None] - p[e][:, None], axis=-1)
        expect = (dist <= 2.0) & ~np.eye(7, dtype=bool)
        np.testing.assert_array_equal(batched.mask[e], expect)
        np.testing.assert_allclose(batched.b[e][expect], single.b[expect], rtol=1e-13)
    custom = np.zeros((7, 7), dtype=bool)
    custom[0, 1] = True
    rows = cbf.constraints(p[0], v[0], scheme="symmetric", params=PARAMS, neighbors=custom)
    assert rows.mask.sum() == 1 and rows.mask[0, 1]


def test_input_bounds_1d():
    p = np.array([[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    v = np.zeros((3, 2))
    rows = cbf.constraints(p, v, scheme="symmetric", params=PARAMS)
    lower, upper = cbf.input_bounds_1d(rows)
    # at rest Lf = 0, h = d - r_s; bound = gamma h / (2 T_c / m)
    assert upper[1] == pytest.approx(2.0 * 0.5 / 0.05) and lower[1] == pytest.approx(-2.0 * 0.5 / 0.05)
    assert lower[0] == -np.inf and upper[2] == np.inf


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"positions": np.zeros((3, 3))}, InvalidArgumentError, r"positions must have shape \(\.\.\., 2\)"),
        ({"positions": np.array([[0.0, 0.0], [np.nan, 1.0]])}, InvalidArgumentError, "positions must be finite"),
        ({"velocities": np.zeros((3, 2))}, InvalidArgumentError, "velocities must have the shape"),
        ({"positions": np.array([[0.0, 0.0], [0.0, 0.0]])}, UnsafeStateError, "robots coincide"),
        ({"scheme": "fancy"}, UnknownNameError, "scheme must be one of"),
        ({"positions": np.zeros((1, 2)), "velocities": np.zeros((1, 2))}, InvalidArgumentError, "at least 2 robots"),
        ({"params": {"gamma": 1}}, InvalidArgumentError, "params must be a CBFParams"),
        ({"neighbors": -1.0}, InvalidArgumentError, "sensing radius"),
        ({"neighbors": "all"}, InvalidArgumentError, "neighbors must be None"),
    ],
)
def test_bad_input(kwargs, error, match):
    args = {
        "positions": np.array([[0.0, 0.0], [1.0, 0.0]]),
        "velocities": np.zeros((2, 2)),
        "scheme": "asymmetric",
        "params": PARAMS,
    }
    args.update(kwargs)
    with pytest.raises(error, match=match):
        cbf.constraints(args.pop("positions"), args.pop("velocities"), **args)
    assert issubclass(error, ValueError)
