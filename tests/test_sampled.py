"""The sampled-data condition (10-D): rows for inputs held over dt, and the exact closest approach
between samples (docs/guarantees.md, "Discrete time")."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import cbf, centralized, qp, rendezvous_v0
from cbf_marl._formulas import frame, held_monotone_minimum, held_offset, held_squared_minimum, witness
from cbf_marl.backends import available, resolve
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.params import COLLISION_TOL, CBFParams, collision_limit
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, sampled_params
from cbf_marl.wrappers import SafetyFilter

COMPUTES = [c for c in ("numpy", "numba") if c in available()]


def closest_by_roots(p, v, a, dt):
    """The closest approach over [0, dt] of p + v t + a t^2/2 from numpy's cubic roots (independent
    of :func:`held_squared_minimum`'s bisection)."""
    coefficients = [0.5 * a @ a, 1.5 * v @ a, v @ v + p @ a, p @ v]
    while len(coefficients) > 1 and coefficients[0] == 0.0:
        coefficients = coefficients[1:]
    roots = np.roots(coefficients) if len(coefficients) > 1 else []
    times = [0.0, dt] + [r.real for r in roots if abs(r.imag) < 1e-9 and 0.0 <= r.real <= dt]
    return min(float(np.sum(np.array(held_offset(*p, *v, *a, t)) ** 2)) for t in times)


def test_held_minimum_is_the_exact_closest_approach():
    """The bisection on monotone pieces finds the minimum of the quartic that the cubic's roots give."""
    rng = np.random.default_rng(0)
    for scale in (0.0, 5.0, 50.0, 500.0):
        for _ in range(300):
            p, v, a = rng.normal(size=2) * 0.2, rng.normal(size=2) * 3.0, rng.normal(size=2) * scale
            exact = closest_by_roots(p, v, a, 0.025)
            assert float(held_squared_minimum(*p, *v, *a, 0.025)) == pytest.approx(exact, rel=1e-12, abs=1e-300)


def test_a_settled_monotone_pair_has_its_minimum_at_the_nearer_end():
    """held_monotone_minimum settles a pair only where the distance is monotone over the step (its
    slope keeps one sign on a fine grid of times), and then its value is the exact minimum that
    the cubic's roots give; it settles most random pairs, and not a pass within the step."""
    rng = np.random.default_rng(3)
    dt = 0.025
    times = np.linspace(0.0, dt, 2001)
    settled_count = 0
    for scale in (0.0, 5.0, 50.0, 500.0):
        for _ in range(300):
            p, v, a = rng.normal(size=2) * 0.2, rng.normal(size=2) * 3.0, rng.normal(size=2) * scale
            value, settled = held_monotone_minimum(*p, *v, *a, dt)
            if not settled:
                continue
            settled_count += 1
            qx, qy = held_offset(*p, *v, *a, times)
            slope = qx * (v[0] + times * a[0]) + qy * (v[1] + times * a[1])
            assert (slope >= 0).all() or (slope <= 0).all()
            assert float(value) == pytest.approx(closest_by_roots(p, v, a, dt), rel=1e-12, abs=1e-300)
    assert settled_count > 600  # of 1200: the cheap test is the common case
    pass_by = np.array([-0.05, 0.001]), np.array([4.0, 0.0]), np.zeros(2)
    assert not held_monotone_minimum(*pass_by[0], *pass_by[1], *pass_by[2], dt)[1]


def test_held_minimum_sees_a_pass_between_samples():
    """Two robots that pass through each other within one step are 0 apart between the samples,
    while both samples show them 0.1 m apart."""
    p, v, a = np.array([-0.05, 0.0]), np.array([4.0, 0.0]), np.zeros(2)
    assert np.hypot(*held_offset(*p, *v, *a, 0.025)) == pytest.approx(0.05)
    assert float(held_squared_minimum(*p, *v, *a, 0.025)) == pytest.approx(0.0, abs=1e-30)


def test_continuous_frame_is_the_paper_bit_for_bit():
    """With sampled = 0 the frame is (d, n, T_c cross^2/d^3), so the paper's rows are unchanged."""
    rng = np.random.default_rng(1)
    p, v = rng.normal(size=(100, 2)), rng.normal(size=(100, 2))
    d = np.hypot(p[:, 0], p[:, 1])
    nx, ny = p[:, 0] / d, p[:, 1] / d
    used, ex, ey, bend = frame(p[:, 0], p[:, 1], v[:, 0], v[:, 1], d, nx, ny, 0.025, 0.0)
    cross = ny * v[:, 0] - nx * v[:, 1]
    assert np.array_equal(used, d) and np.array_equal(ex, nx) and np.array_equal(ey, ny)
    assert np.array_equal(bend, 0.025 * cross * cross / d)


def test_witness_is_the_nearest_point_of_the_predicted_segment():
    rng = np.random.default_rng(2)
    for _ in range(200):
        p, v = rng.normal(size=2), rng.normal(size=2)
        q = np.array(witness(*p, *v, 0.3, 1.0))
        samples = p[None] + np.linspace(0, 1, 20001)[:, None] * 0.3 * v[None]
        assert np.hypot(*q) <= np.hypot(samples[:, 0], samples[:, 1]).min() + 1e-12
        assert np.hypot(*q) >= np.hypot(samples[:, 0], samples[:, 1]).min() - 1e-4


def random_sampled_safe_state(rng, n, r_s, t_c):
    """Random states with every pair in the sampled-data safe set (h_sampled >= 0), some on its edge."""
    while True:
        p = rng.uniform(-r_s * n, r_s * n, (n, 2))
        v = rng.normal(0.0, 2.0, (n, 2)) * r_s / t_c / 4
        p_rel, v_rel = cbf.relative_states(p, v)
        off = ~np.eye(n, dtype=bool)
        if np.all(cbf.h_sampled(p_rel[off], v_rel[off], CBFParams(1.0, t_c, r_s))[...] >= 0):
            return p, v


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 10),
    gamma=st.floats(0.05, 20),
    t_c=st.floats(0.01, 0.5),
    dt_fraction=st.floats(0.01, 1.0),
    r_s=st.floats(0.05, 1.0),
    mass=st.floats(0.2, 5.0),
    scheme=st.sampled_from(["asymmetric", "need_share"]),
)
def test_theorem_2_in_discrete_time(seed, n, gamma, t_c, dt_fraction, r_s, mass, scheme):
    """Theorem 2 with the sampled-data rows: u_i = -m (1 + gamma T_c)/(T_c + dt/2) v_i satisfies every
    row of every robot whenever every pair is in the sampled-data safe set, for any dt."""
    rng = np.random.default_rng(seed)
    dt = min(dt_fraction * t_c, 1.0 / gamma)
    params = CBFParams(gamma, t_c, r_s, mass, dt=dt)
    p, v = random_sampled_safe_state(rng, n, r_s, t_c)
    rows = cbf.constraints(p, v, scheme=scheme, params=params)
    brake = cbf.brake_input(v, params)
    slack = rows.b - np.einsum("ijk,ik->ij", rows.a, brake)
    assert np.all((slack / (1 + np.abs(rows.b)))[rows.mask] >= -1e-9)
    assert qp.solve(rng.normal(0, 10, (n, 2)), rows).feasible.all()


def step_is_safe(p, v, u, params, dt):
    """Every pair's exact closest approach over the held step >= r_s, and the next state in the set."""
    n = p.shape[0]
    i, j = np.triu_indices(n, 1)
    a = (u[j] - u[i]) / params.mass
    pr, vr = p[j] - p[i], v[j] - v[i]
    closest = np.sqrt(held_squared_minimum(pr[:, 0], pr[:, 1], vr[:, 0], vr[:, 1], a[:, 0], a[:, 1], dt))
    p1, v1 = p + v * dt + u / params.mass * dt * dt / 2, v + u / params.mass * dt
    after = cbf.h_sampled(p1[j] - p1[i], v1[j] - v1[i], params)
    return closest.min() - params.r_s, after.min()


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 10),
    gamma=st.floats(0.3, 20),
    t_c=st.floats(0.01, 0.2),
    dt_fraction=st.floats(0.05, 1.0),
    scheme=st.sampled_from(["asymmetric", "need_share", "symmetric"]),
)
def test_one_held_step_keeps_every_pair_apart_and_in_the_set(seed, n, gamma, t_c, dt_fraction, scheme):
    """The invariance lemma: from the sampled-data safe set, inputs that satisfy every robot's rows
    keep every pair >= r_s over the whole held step and end in the set again (symmetric: on the
    robots whose QP has a solution, i.e. when all have)."""
    rng = np.random.default_rng(seed)
    r_s, dt = 0.2, min(dt_fraction * t_c, 1.0 / gamma)
    params = CBFParams(gamma, t_c, r_s, dt=dt)
    p, v = random_sampled_safe_state(rng, n, r_s, t_c)
    result = qp.solve(rng.normal(0, 20, (n, 2)), cbf.constraints(p, v, scheme=scheme, params=params))
    if not result.feasible.all():
        assert scheme == "symmetric"
        return
    dip, after = step_is_safe(p, v, result.u, params, dt)
    assert dip >= -COLLISION_TOL * r_s
    assert after >= -1e-9 * r_s


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 8), gamma=st.floats(0.3, 20))
def test_centralized_qp_with_sampled_rows_keeps_pairs_apart(seed, n, gamma):
    rng = np.random.default_rng(seed)
    t_c, r_s = 0.05, 0.2
    dt = min(t_c, 1.0 / gamma)
    params = CBFParams(gamma, t_c, r_s, dt=dt)
    p, v = random_sampled_safe_state(rng, n, r_s, t_c)
    result = centralized.solve(rng.normal(0, 20, (1, n, 2)), p[None], v[None], params)
    assert result.feasible.all()
    dip, after = step_is_safe(p, v, result.u[0], params, dt)
    assert dip >= -1e-9 * r_s
    assert after >= -1e-7 * r_s


@pytest.mark.parametrize(
    ("changes", "names"),
    [({"dt": 0.05, "t_c": 0.025}, ("dt", "t_c")), ({"dt": 0.025, "gamma": 50.0}, ("gamma", "dt"))],
)
def test_sampling_outside_the_proof_is_refused(changes, names):
    base = {"gamma": 1.0, "t_c": 0.025, "r_s": 0.08}
    with pytest.raises(InvalidArgumentError) as error:
        CBFParams(**{**base, **changes})
    assert all(f"{name}=" in str(error.value) for name in names)
    sc = make_scenario("paper_2d", gamma=changes.get("gamma", 1.0), t_c=changes.get("t_c", 0.025))
    with pytest.raises(InvalidArgumentError, match="discrete_time=False"):
        sampled_params(sc.cbf, changes["dt"], True)


def test_filter_defaults_to_the_sampled_rows_and_can_take_the_papers():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d"))
    assert env.shield.dt == env.unwrapped.scenario.dt
    paper = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d"), discrete_time=False)
    assert paper.shield.dt is None
    with pytest.raises(InvalidArgumentError, match="discrete_time"):
        SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d"), discrete_time="yes")
    assert CBFShield("asymmetric", CBFParams(1.0, 0.025, 0.08), dt=0.025).params.t_gain == pytest.approx(0.0375)


@pytest.mark.parametrize("compute", COMPUTES)
def test_paper_rows_dip_between_samples_and_sampled_rows_do_not(compute):
    """paper_2d at gamma 5: the continuous-time rows let pairs dip below r_s by the hold (measured
    between the samples, so they count as collisions); the sampled-data rows do not."""
    sc = make_scenario("paper_2d", gamma=5.0)
    seeds = list(range(6))
    paper = run_episodes(sc, "asymmetric", seeds=seeds, compute=compute, discrete_time=False)
    sampled = run_episodes(sc, "asymmetric", seeds=seeds, compute=compute)
    assert paper.min_distance < sc.cbf.r_s - 1e-9 and paper.collisions.sum() > 0
    assert sampled.min_distance >= collision_limit(sc.cbf.r_s)
    assert sampled.collisions.sum() == 0 and sampled.no_solution_steps.sum() == 0


@pytest.mark.parametrize("n_agents, crowd, fast", [(12, 0, 0), (80, 0, 0), (120, 100, 0), (400, 0, 3), (300, 250, 5)])
def test_back_ends_agree_on_the_closest_approach_between_samples(n_agents, crowd, fast):
    """numpy (dense, pruned by the chord bound) and numba (per env below 64 robots, a grid above,
    its cells sized for the whole swarm: with ``crowd`` robots packed 20x closer than the rest,
    each of them has the whole crowd in its cells and screens it by end distance; ``fast``
    robots per env 100x faster than the rest, which the grid checks apart)."""
    if "numba" not in available():
        pytest.skip("numba not installed")
    rng = np.random.default_rng(n_agents)
    p = rng.uniform(-1, 1, (3, n_agents, 2)) * np.sqrt(n_agents) * 0.1
    p[:, :crowd] *= 0.05
    v = rng.normal(0, 1.0, (3, n_agents, 2))
    u = rng.normal(0, 30.0, (3, n_agents, 2))
    v[:, n_agents - fast :] *= 100.0
    u[:, n_agents - fast :] *= 100.0
    dt, mass = 0.025, 1.3
    q = p + v * dt + u / mass * dt * dt / 2
    numpy_value = resolve("numpy").nearest_held(p, v, u, q, mass=mass, dt=dt)
    numba_value = resolve("numba").nearest_held(p, v, u, q, mass=mass, dt=dt)
    np.testing.assert_allclose(numba_value, numpy_value, rtol=1e-12)
    # and against the dense minimum over every pair, no pruning
    i, j = np.triu_indices(n_agents, 1)
    for e in range(3):
        pr, vr, ar = p[e, j] - p[e, i], v[e, j] - v[e, i], (u[e, j] - u[e, i]) / mass
        pair = np.sqrt(held_squared_minimum(pr[:, 0], pr[:, 1], vr[:, 0], vr[:, 1], ar[:, 0], ar[:, 1], dt))
        full = np.full((n_agents, n_agents), np.inf)
        full[i, j] = full[j, i] = pair
        np.testing.assert_allclose(numpy_value[e], full.min(axis=1), rtol=1e-12)
    assert np.all(numpy_value <= np.sort(np.linalg.norm(q[:, :, None] - q[:, None], axis=-1), axis=-1)[..., 1] + 1e-15)


@pytest.mark.parametrize("compute", COMPUTES)
def test_a_pass_between_samples_is_a_collision_in_the_env(compute):
    """Two robots that swap places within one step are 0.2 m apart at both samples; the env's
    infos report the closest approach between them (0) and a collision, as the counts do."""
    env = rendezvous_v0.parallel_env(scenario="paper_2d", n_agents=2, k_neighbors=1, compute=compute)
    p = np.array([[-0.1, 0.0], [0.1, 0.0]])
    v = np.array([[8.0, 0.0], [-8.0, 0.0]])
    env.reset(seed=0, options={"positions": p, "velocities": v})
    _, rewards, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    positions = env.unwrapped.engine.positions[0]
    assert np.linalg.norm(positions[1] - positions[0]) == pytest.approx(0.2)
    assert infos["robot_0"]["nearest_distance"] == pytest.approx(0.0, abs=1e-12)
    assert infos["robot_0"]["collision"] and infos["robot_1"]["cost"] == 1.0
    batch = run_episodes(make_scenario("paper_2d", n_agents=2), "none", seeds=[0], initial_states=(p[None], v[None]),
                         steps=1, compute=compute)  # fmt: skip
    assert batch.collisions.tolist() == [1] and batch.min_distance == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("n_agents, crowd, spread", [(12, 0, 0.1), (40, 30, 0.1), (60, 0, 0.02), (63, 40, 0.5)])
def test_the_fused_advance_gives_the_exact_closest_approach_between_samples(n_agents, crowd, spread):
    """The compiled advance screens pairs by each robot's nearest end distance plus how far the two
    stray in the step (held_stray) before the exact minimum; the result is the dense exact
    minimum over every pair (numpy's reference), on random states with fast robots, a crowd
    packed 20x closer than the rest, and states where most pairs are near."""
    if "numba" not in available():
        pytest.skip("numba not installed")
    rng = np.random.default_rng(n_agents + crowd)
    p = rng.uniform(-1, 1, (4, n_agents, 2)) * np.sqrt(n_agents) * spread
    p[:, :crowd] *= 0.05
    v = rng.normal(0, 1.0, (4, n_agents, 2))
    u = rng.normal(0, 30.0, (4, n_agents, 2))
    goals = np.zeros_like(p)
    dt, mass = 0.025, 1.3
    after = resolve("numba").advance(p, v, u, goals, mass=mass, dt=dt, goal_radius=0.1, success_speed=0.05)
    reference = resolve("numpy").nearest_held(p, v, u, after.positions, mass=mass, dt=dt)
    np.testing.assert_allclose(after.nearest, reference, rtol=1e-12)
    ends = np.sort(np.linalg.norm(after.positions[:, :, None] - after.positions[:, None], axis=-1), axis=-1)[..., 1]
    assert (after.nearest < ends * (1 - 1e-9)).any()  # some pairs come closer between the samples than at them
