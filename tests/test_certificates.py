"""Splits around a shared certificate (docs/liveness.md, "A shared certificate" and "One round of
messages"): Theorem 2's argument with a joint input every robot computes instead of its own brake,
the cruise limit gone, the information horizon that bounds any split without a shared view."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import centralized, qp
from cbf_marl.engine import Sensed
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.params import CBFParams
from cbf_marl.shield import BROADCAST_CERTIFICATE, SHARED_CERTIFICATE, CBFShield
from cbf_marl.sources import Obstacles
from tests.test_sampled import random_sampled_safe_state

PARAMS = CBFParams(1.0, 0.025, 0.08, dt=0.025)
SCHEMES = (SHARED_CERTIFICATE, BROADCAST_CERTIFICATE)


def sensed(p, v):
    p, v = np.asarray(p, dtype=float)[None], np.asarray(v, dtype=float)[None]
    return Sensed(p, v, None, None, p + 5.0)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 9), scheme=st.sampled_from(SCHEMES))
def test_theorem_2_around_a_shared_certificate(seed, n, scheme):
    """On random states of the sampled-data safe set: the joint QP the certificate comes from has a
    solution (the brake is one, Theorem 2-D); the certificate meets every row of every robot, so every
    robot's QP has a solution for any reference; each pair's two rows add up to the same twice (10-D)
    as (42)'s, so any inputs that meet each robot's rows meet every pair's (10-D); the certificate is
    the centralized QP's solution for zero inputs (shared) or for the broadcast references, and with
    the broadcast references every robot's QP returns its part of the centralized QP's solution."""
    rng = np.random.default_rng(seed)
    p, v = random_sampled_safe_state(rng, n, PARAMS.r_s, PARAMS.t_c)
    reference = rng.normal(0.0, 10.0, (1, n, 2))
    shield = CBFShield(scheme, PARAMS, compute="numpy")
    rows = shield.constraints(sensed(p, v), reference)
    nominal = reference if scheme == BROADCAST_CERTIFICATE else np.zeros((1, n, 2))
    joint = centralized.solve(nominal, p[None], v[None], PARAMS, compute="numpy")
    assert joint.feasible.all()
    np.testing.assert_allclose(rows.brake, joint.u, atol=1e-12)
    slack = rows.b[0] - np.einsum("ijk,ik->ij", rows.a[0], rows.brake[0])
    assert np.all((slack / (1 + np.abs(rows.b[0])))[rows.mask[0]] >= -1e-9)
    assert qp.solve(reference, rows).feasible.all()
    split = CBFShield("asymmetric", PARAMS, compute="numpy").constraints(sensed(p, v))
    mask = rows.mask[0]
    np.testing.assert_allclose((rows.b[0] + rows.b[0].T)[mask], (split.b[0] + split.b[0].T)[mask], atol=1e-9)
    np.testing.assert_array_equal(rows.a, split.a)
    out = shield(sensed(p, v), reference)
    pairs = centralized.pair_rows(p, v, PARAMS).value(out.u[0])
    assert pairs.min() >= -1e-9 * (1 + np.abs(pairs).max())
    if scheme == BROADCAST_CERTIFICATE:  # each robot's optimum is its part of the centralized QP's (KKT)
        np.testing.assert_allclose(out.u, joint.u, atol=1e-7 * (1 + np.abs(joint.u).max()))


@pytest.mark.parametrize("scheme", SCHEMES)
def test_a_file_coasts_at_any_common_speed(scheme):
    """Six robots in file at 1 m/s, 3 r_s apart, gamma 1: (42) and need_share make every follower
    brake (their cruise limit is 0.078 / 0.156 m/s); around the shared certificate the whole file
    coasts, as under the centralized QP."""
    n, gap, speed = 6, 0.24, 1.0
    p = np.stack([gap * np.arange(n), np.zeros(n)], axis=-1)
    v = np.tile([speed, 0.0], (n, 1))
    for split in ("asymmetric", "need_share"):
        assert CBFShield(split, PARAMS, compute="numpy")(sensed(p, v), np.zeros((1, n, 2))).u[0, 0, 0] < -10.0
    out = CBFShield(scheme, PARAMS, compute="numpy")(sensed(p, v), np.zeros((1, n, 2)))
    np.testing.assert_allclose(out.u, 0.0, atol=1e-12)
    assert out.result.feasible.all() and out.certified.all()


def test_the_squeeze_that_leaves_the_symmetric_split_without_a_solution_has_one():
    """The paper's squeeze (Theorem 1, continuous time): the middle robot's symmetric rows are
    empty; the rows around the shared certificate are not, and the certificate meets them."""
    params = CBFParams(1.0, 0.5, 0.5)
    p = np.array([[-2.5, 0.0], [0.0, 0.0], [2.5, 0.0]])
    v = np.array([[4.3, 0.0], [0.0, 0.0], [-4.3, 0.0]])
    symmetric = CBFShield("symmetric", params, compute="numpy")(sensed(p, v), np.zeros((1, 3, 2)))
    assert not symmetric.result.feasible[0, 1]
    out = CBFShield(SHARED_CERTIFICATE, params, compute="numpy")(sensed(p, v), np.zeros((1, 3, 2)))
    assert out.result.feasible.all() and out.certified.all()


def test_obstacles_keep_their_rows_and_the_certificate_meets_them():
    """With a round obstacle beside the pair rows, the certificate (the joint QP with the
    obstacle's rows) meets both kinds, and each robot's QP keeps the obstacle's row unshifted."""
    p = np.array([[0.0, 0.0], [0.3, 0.0]])
    v = np.array([[1.0, 0.0], [0.0, 0.0]])
    obstacles = Obstacles(circles=[(0.15, 0.25, 0.05)])
    shield = CBFShield(SHARED_CERTIFICATE, PARAMS, sources=[obstacles], compute="numpy")
    rows = shield.constraints(sensed(p, v))
    plain = CBFShield("symmetric", PARAMS, sources=[obstacles], compute="numpy").constraints(sensed(p, v))
    np.testing.assert_array_equal(rows.b[0, :, 2:], plain.b[0, :, 2:])  # the obstacle's row, as it was
    slack = rows.b[0] - np.einsum("ijk,ik->ij", rows.a[0], rows.brake[0])
    assert np.all(slack[rows.mask[0]] >= -1e-9)


def test_shared_certificates_refuse_what_breaks_a_common_view():
    for options in ({"neighbors": 1.0}, {"field_of_view": 240.0}, {"u_max": 5.0},
                    {"noise_bound": (0.001, 0.001)}):  # fmt: skip
        name = next(iter(options))
        with pytest.raises(InvalidArgumentError, match=f"shared_certificate': not with {name}"):
            CBFShield(SHARED_CERTIFICATE, PARAMS, **options)
    p, v = np.zeros((1, 2, 2)), np.zeros((1, 2, 2))
    p[0, 1, 0] = 0.3
    noisy = Sensed(p, v, np.zeros((1, 2, 2, 2)), np.zeros((1, 2, 2, 2)), p)
    with pytest.raises(InvalidArgumentError, match="same exact state"):
        CBFShield(SHARED_CERTIFICATE, PARAMS)(noisy, np.zeros((1, 2, 2)))
    with pytest.raises(InvalidArgumentError, match="reference inputs the robots broadcast"):
        CBFShield(BROADCAST_CERTIFICATE, PARAMS).constraints(Sensed(p, v, None, None, p))


@pytest.mark.parametrize("scheme", SCHEMES)
def test_the_shield_holds_behind_the_filter_in_crossing_flows(scheme):
    """Through the PettingZoo filter, crossing_flows with 8 robots under PD: no step without a
    solution, every pair at least r_s apart between the samples (the engine's exact closest
    approach)."""
    from cbf_marl.experiments.evaluation import evaluate

    (row,) = evaluate(["pd"], [scheme], episodes=2, scenario="crossing_flows", n_agents=8)
    assert row["no_solution_episodes"] == 0 and row["infeasible_step_fraction"] == 0.0
    assert row["collision_episodes"] == 0
    assert row["min_distance"] >= PARAMS.r_s - 1e-6


# ----------------------------------------------------------------------------- the information horizon


def head_on(speed, gap, depth, params):
    """Two files of ``depth`` meeting head on along x, fronts at the sampled set's boundary."""
    front = params.r_s + 2.0 * speed * params.t_c + 1e-9
    x = front / 2.0 + gap * np.arange(depth)
    p = np.stack([np.concatenate([-x, x]), np.zeros(2 * depth)], axis=-1)
    v = np.stack([np.repeat([speed, -speed], depth), np.zeros(2 * depth)], axis=-1)
    return p, v


@pytest.mark.parametrize("gamma", [1.0, 5.0])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_no_split_lets_the_kth_robot_coast_above_k_gamma_y(gamma, k):
    """Two files head on, gaps d, fronts at their sampled boundary: some input of every robot meets
    every pair's (10-D) with the k-th robot of each file coasting exactly up to the closed form
    V = k gamma (d - r_s) (docs/liveness.md, "One round of messages"). A robot that cannot know the
    other file sees what it sees in a file with nothing ahead, so no decentralized split lets such
    a file coast above it: k = 1 without messages, 2 with one round."""
    params = PARAMS.replace(gamma=gamma)
    gap, depth = 0.24, 6
    closed = k * gamma * (gap - params.r_s)
    coasting = {k: (0.0, 0.0), depth + k: (0.0, 0.0)}
    below, above = head_on(0.99 * closed, gap, depth, params), head_on(1.01 * closed, gap, depth, params)
    assert centralized.inputs_exist(*below, params, coasting)
    assert not centralized.inputs_exist(*above, params, coasting)
    assert centralized.inputs_exist(*above, params)  # without the coasting robots: the brake (Theorem 2-D)


def test_inputs_exist_names_a_bad_fixed_robot():
    p, v = head_on(0.5, 0.24, 2, PARAMS)
    with pytest.raises(InvalidArgumentError, match="fixed must map robots 0..3"):
        centralized.inputs_exist(p, v, PARAMS, {7: (0.0, 0.0)})
