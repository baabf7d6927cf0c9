"""Damped robots (MPE's and VMAS's integrators): the rows (10-D) on their step, Theorem 2-D
with damping, and the one-step lemma, against steps simulated here the way those envs integrate
(docs/guarantees.md, "Damped robots")."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import cbf, qp
from cbf_marl._formulas import witness
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.params import CBFParams
from cbf_marl.sources import InputLimit, SpeedLimit
from tests.test_sampled import random_sampled_safe_state

INTEGRATORS = [("euler", 1), ("semi_implicit", 1), ("semi_implicit", 2), ("semi_implicit", 3)]


def simulate(p, v, u, params):
    """One step of the env's integrator, written here from MPE's ``integrate_state`` and VMAS's
    ``_integrate_state``: the positions at every substep (the path between them is straight) and
    the velocity at the end."""
    keep, dt = 1.0 - params.damping, params.dt
    if params.integrator == "euler":
        return [p, p + v * dt], keep * v + u / params.mass * dt
    points, h = [p], dt / params.substeps
    v = keep * v
    for _ in range(params.substeps):
        v = v + u / params.mass * h
        p = p + v * h
        points.append(p)
    return points, v


def path_nearest(points):
    """Every pair's closest approach along the straight pieces between ``points`` ((N, 2) each)."""
    n = points[0].shape[0]
    i, j = np.triu_indices(n, 1)
    best = np.inf
    for start, end in zip(points[:-1], points[1:], strict=True):
        r0, r1 = start[j] - start[i], end[j] - end[i]
        d = r1 - r0
        t = np.clip(-np.einsum("pk,pk->p", r0, d) / np.maximum(np.einsum("pk,pk->p", d, d), 1e-300), 0.0, 1.0)
        best = min(best, np.hypot(*(r0 + t[:, None] * d).T).min())
    return best


def damped(gamma, t_c, r_s, dt, damping, integrator, substeps, mass=1.0):
    return CBFParams(gamma, t_c, r_s, mass, dt=dt, damping=damping, integrator=integrator, substeps=substeps)


def draw_params(gamma, dt, t_c_fraction, damping, integrator, substeps, r_s=0.2, mass=1.0):
    """Parameters inside the proof's conditions: gamma dt <= 1, carry dt <= T_c and the velocity's
    weight A = carry - damping T_c / dt > 0 (carry: 1 - damping for semi_implicit, else 1)."""
    dt = min(dt, 1.0 / gamma)
    carry = 1.0 - damping if integrator == "semi_implicit" else 1.0
    low, high = carry * dt, min(0.99 * carry * dt / damping, 0.5) if damping else 0.5
    t_c = low + t_c_fraction * max(high - low, 0.0)
    return damped(gamma, t_c, r_s, dt, damping, integrator, substeps, mass)


model = st.sampled_from(INTEGRATORS)


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 8),
    gamma=st.floats(0.1, 10),
    dt=st.floats(0.01, 0.2),
    t_c_fraction=st.floats(0.0, 1.0),
    damping=st.floats(0.0, 0.9),
    which=model,
    mass=st.floats(0.3, 3.0),
    scheme=st.sampled_from(["asymmetric", "need_share"]),
)
def test_theorem_2_with_damping(seed, n, gamma, dt, t_c_fraction, damping, which, mass, scheme):
    """The brake input -m (A + gamma T_c)/(T_c + kappa) v satisfies every row of every robot in the
    sampled-data safe set, on every damped integrator."""
    params = draw_params(gamma, dt, t_c_fraction, damping, *which, mass=mass)
    rng = np.random.default_rng(seed)
    p, v = random_sampled_safe_state(rng, n, params.r_s, params.t_c)
    rows = cbf.constraints(p, v, scheme=scheme, params=params)
    slack = rows.b - np.einsum("ijk,ik->ij", rows.a, cbf.brake_input(v, params))
    assert np.all((slack / (1 + np.abs(rows.b)))[rows.mask] >= -1e-9)
    expected = mass * (params.drift + gamma * params.t_c) / (params.t_c + params.input_lag)
    assert params.brake_gain == pytest.approx(expected, rel=1e-12)


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 8),
    gamma=st.floats(0.3, 10),
    dt=st.floats(0.01, 0.2),
    t_c_fraction=st.floats(0.0, 1.0),
    damping=st.floats(0.0, 0.9),
    which=model,
    scheme=st.sampled_from(["asymmetric", "need_share", "symmetric"]),
)
def test_one_damped_step_keeps_pairs_apart_and_in_the_set(seed, n, gamma, dt, t_c_fraction, damping, which, scheme):
    """The lemma on the env's own step: inputs that satisfy every robot's rows keep every pair
    >= r_s at every substep and on the straight path between, and end in the set again."""
    params = draw_params(gamma, dt, t_c_fraction, damping, *which)
    rng = np.random.default_rng(seed)
    p, v = random_sampled_safe_state(rng, n, params.r_s, params.t_c)
    result = qp.solve(rng.normal(0, 20, (n, 2)), cbf.constraints(p, v, scheme=scheme, params=params))
    if not result.feasible.all():
        assert scheme == "symmetric"
        return
    points, v1 = simulate(p, v, result.u, params)
    assert path_nearest(points) >= params.r_s * (1 - 1e-10)
    i, j = np.triu_indices(n, 1)
    p1 = points[-1]
    assert cbf.h_sampled(p1[j] - p1[i], v1[j] - v1[i], params).min() >= -1e-9 * params.r_s


@pytest.mark.parametrize(("integrator", "substeps"), INTEGRATORS)
def test_a_pairs_rows_add_up_to_the_discrete_condition_of_its_step(integrator, substeps):
    """Twice the step's condition z+ - (1 - gamma dt) z along the witness e, computed from the
    simulated step, equals dt A / 2 times the two robots' slacks added (both schemes)."""
    params = damped(2.0, 0.1, 0.3, 0.1, 0.25, integrator, substeps)
    rng = np.random.default_rng(5)
    for scheme in ("asymmetric", "symmetric", "need_share"):
        for _ in range(50):
            p, v = random_sampled_safe_state(rng, 2, params.r_s, params.t_c)
            u = rng.normal(0, 3, (2, 2))
            rows = cbf.constraints(p, v, scheme=scheme, params=params)
            slack = rows.b[0, 1] - rows.a[0, 1] @ u[0] + rows.b[1, 0] - rows.a[1, 0] @ u[1]
            pr, vr = p[1] - p[0], v[1] - v[0]
            e = np.array(witness(*pr, *vr, params.t_c, 1.0))
            e /= np.hypot(*e)
            points, v1 = simulate(p, v, u, params)
            z = e @ pr - params.r_s + params.t_c * (e @ vr)
            z1 = e @ (points[-1][1] - points[-1][0]) - params.r_s + params.t_c * (e @ (v1[1] - v1[0]))
            assert z1 - (1 - params.gamma * params.dt) * z == pytest.approx(
                params.dt * params.drift * slack / 2, rel=1e-9, abs=1e-12
            )


@pytest.mark.parametrize(("integrator", "substeps"), INTEGRATORS)
def test_speed_rows_keep_the_damped_speed_set(integrator, substeps):
    """With damping the speed rows say n . v+ <= c / K at the next sample, and the brake input
    satisfies them everywhere in the speed set (|1 - damping - K dt / m| <= 1)."""
    params = damped(5.0, 0.1, 0.3, 0.1, 0.25, integrator, substeps)
    source = SpeedLimit(InputLimit(box=(5.0, 5.0)))
    a, c = source.limit.offsets()
    rng = np.random.default_rng(6)
    for _ in range(200):
        v = rng.uniform(-1, 1, (1, 3, 2)) * (c[0] / params.brake_gain)  # inside the box's speed set
        normals, b, _ = source.rows(np.zeros_like(v), v, params)
        u = rng.normal(0, 3, (1, 3, 2))
        slack = b - np.einsum("bnkx,bnx->bnk", normals, u)
        _, v1 = simulate(np.zeros((3, 2)), v[0], u[0], params)
        assert np.allclose(slack[0] * params.dt, c / params.brake_gain - v1 @ a.T, atol=1e-12)
        brake = cbf.brake_input(v, params)
        assert (b - np.einsum("bnkx,bnx->bnk", normals, brake) >= -1e-12).all()


def test_without_damping_the_rows_are_the_holds_bit_for_bit():
    """damping=0 with the hold is the library's sampled-data rows, unchanged."""
    plain, same = CBFParams(2.0, 0.1, 0.3, dt=0.05), CBFParams(2.0, 0.1, 0.3, dt=0.05, damping=0.0)
    assert plain.terms() == same.terms() and plain.brake_gain == same.brake_gain
    assert plain.t_gain == 0.1 + 0.5 * 0.05 and plain.gamma_rows == 2.0


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        ({"damping": 0.25}, ("damping=0.25", "'euler'")),
        ({"damping": 1.0, "integrator": "euler"}, ("damping", "[0, 1)")),
        ({"damping": -0.1, "integrator": "euler"}, ("damping", "[0, 1)")),
        ({"integrator": "rk4"}, ("integrator", "'semi_implicit'")),
        ({"integrator": "semi_implicit", "substeps": 0}, ("substeps", ">= 1")),
        ({"damping": 0.25, "integrator": "euler", "t_c": 0.5}, ("t_c < 0.4",)),
        ({"damping": 0.25, "integrator": "euler", "dt": None}, ("needs dt",)),
    ],
)
def test_bad_damped_parameters_are_refused_by_name(changes, words):
    base = {"gamma": 1.0, "t_c": 0.1, "r_s": 0.3, "dt": 0.1}
    with pytest.raises(InvalidArgumentError) as error:
        CBFParams(**{**base, **changes})
    assert all(word in str(error.value) for word in words)
