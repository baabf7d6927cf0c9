"""Stress, numerical edge cases and faults of the safety guarantee."""

import warnings

import numpy as np
import pytest
from helpers import least_violation_lp, random_problem
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import CBFParams, cbf, qp
from cbf_marl.cbf import Constraints
from cbf_marl.experiments import run_episodes
from cbf_marl.scenarios import make_scenario


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_rows=st.integers(1, 45))
def test_verdict_matches_an_lp(seed, n_rows):
    rng = np.random.default_rng(seed)
    a, b, u_nom = random_problem(rng, n_rows, degenerate=seed % 2 == 0)
    res = qp.solve(u_nom[None], Constraints(a[None], b[None], np.ones((1, n_rows), dtype=bool)))
    least = least_violation_lp(a, b)
    assert res.max_violation[0] == pytest.approx(max(least, 0.0), abs=1e-7)
    if abs(least - 1e-6) > 1e-7:
        assert bool(res.feasible[0]) == (least <= 1e-6)


STRESS_TOLERANCE = 1e-10  # m below r_s allowed between samples with the sampled-data rows (round-off)


def in_safe_set(p, v, params):
    """Every pair has h >= 0 (8): the set C that Theorem 2's invariance starts from."""
    p_rel, v_rel = cbf.relative_states(p, v)
    off = ~np.eye(p.shape[0], dtype=bool)
    return bool(np.all(cbf.h(p_rel[off], v_rel[off], params) >= 0))


def stress_states(rng, n_agents, count, scenario):
    """Initial states in the safe set C over random circle radius and perturbation size."""
    positions, velocities = [], []
    while len(positions) < count:
        cell = scenario.replace(
            radius=float(rng.uniform(0.5, 3.0)) * max(1.0, n_agents / 20),
            position_perturbation=float(rng.uniform(0.0, 0.03)),
            velocity_perturbation=float(rng.uniform(0.0, 0.3)),
        )
        p, v = cell.initial_state(rng)
        if in_safe_set(p, v, scenario.cbf):
            positions.append(p)
            velocities.append(v)
    return np.stack(positions), np.stack(velocities)


@pytest.mark.slow
def test_stress_1000_episodes_asymmetric_never_fails():
    """1,008 seeded paper_2d episodes over N, gamma, radius and perturbation."""
    rng = np.random.default_rng(2024)
    episodes, closest = 0, np.inf
    for n_agents in (3, 8, 20, 50):
        for gamma in (0.3, 1.0, 5.0, 20.0):
            scenario = make_scenario("paper_2d", n_agents=n_agents, gamma=gamma)
            states = stress_states(rng, n_agents, 63, scenario)
            batch = run_episodes(scenario, "asymmetric", seeds=np.arange(63), initial_states=states)
            assert batch.no_solution_steps.sum() == 0, (n_agents, gamma)
            assert batch.fallback_count.sum() == 0
            # the sampled-data condition (10-D) holds at every step, so no pair comes closer than r_s
            # between the samples either (the exact closest approach, docs/guarantees.md)
            assert batch.centralized_margin.min() >= -1e-9
            assert batch.min_distance >= scenario.cbf.r_s - STRESS_TOLERANCE
            closest = min(closest, batch.min_distance - scenario.cbf.r_s)
            episodes += batch.episodes
    assert episodes >= 1000
    print(
        f"stress: {episodes} asymmetric episodes (sampled-data rows), "
        f"closest approach between samples r_s {closest:+.3e} m"
    )


@pytest.mark.slow
def test_stress_symmetric_failures_are_counted_not_crashes():
    rng = np.random.default_rng(7)
    failures = 0
    for n_agents in (8, 30):
        scenario = make_scenario("paper_2d", n_agents=n_agents, gamma=5.0)
        states = stress_states(rng, n_agents, 20, scenario)
        for fallback in ("relax", "brake", "nominal"):
            batch = run_episodes(
                scenario, "symmetric", seeds=np.arange(20), initial_states=states, on_infeasible=fallback, steps=200
            )
            assert batch.fallback_count.sum() == batch.no_solution_steps.sum()
            assert np.isfinite(batch.min_distance_per_step).all()
            failures += batch.no_solution_episodes
    assert failures > 0


def _no_warnings(fn):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(all="raise"):
            return fn()


@pytest.mark.parametrize("scheme", ["symmetric", "speed_ratio", "asymmetric"])
def test_numerical_edge_cases(scheme):
    params = CBFParams(gamma=1.0, t_c=0.025, r_s=0.5)
    cases = {
        "exactly at r_s": (np.array([[0.0, 0.0], [0.5, 0.0], [0.25, 0.25 * np.sqrt(3)]]), np.zeros((3, 2))),
        "equal velocities": (np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), np.ones((3, 2))),
        "speeds of 1e6": (np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
                          np.array([[1e6, 0.0], [-1e6, 0.0], [0.0, -1e6]])),
        "at rest": (np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), np.zeros((3, 2))),
    }  # fmt: skip
    for name, (p, v) in cases.items():
        rows = _no_warnings(lambda p=p, v=v: cbf.constraints(p, v, scheme=scheme, params=params))
        res = _no_warnings(lambda rows=rows: qp.solve(np.zeros((3, 2)), rows))
        assert np.isfinite(res.u).all() and np.isfinite(res.max_violation).all(), name
        if scheme == "asymmetric":
            assert res.feasible.all(), name
    tiny = CBFParams(gamma=1.0, t_c=1e-9, r_s=0.5)
    p, v = cases["speeds of 1e6"]
    rows = _no_warnings(lambda: cbf.constraints(p, v, scheme=scheme, params=tiny))
    res = _no_warnings(lambda: qp.solve(np.zeros((3, 2)), rows))
    assert np.isfinite(res.u).all()


def test_a_1000_robot_swarm_step():
    """A dense 1,000-robot grid (spacing 1.25 r_s) all heading for its centre, sensing radius."""
    from cbf_marl.scenarios import CustomScenario

    xs = (np.arange(1000) % 40) * 0.1
    ys = (np.arange(1000) // 40) * 0.1
    p = np.stack([xs - xs.mean(), ys - ys.mean()], axis=-1)
    scenario = CustomScenario(
        positions=tuple(map(tuple, p)),
        velocities=tuple(map(tuple, -0.5 * p)),
        cbf=CBFParams(gamma=5.0, t_c=0.025, r_s=0.08),
    )
    batch = _no_warnings(lambda: run_episodes(scenario, "asymmetric", seeds=[0], steps=3, neighbors=0.3))
    assert batch.no_solution_steps.sum() == 0 and np.isfinite(batch.min_distance_per_step).all()
    assert batch.mean_correction[0] > 0  # the filter was active


def test_many_rows_use_the_lp_path_and_agree():
    rng = np.random.default_rng(3)
    problems = [random_problem(rng, 60) for _ in range(20)]
    a = np.stack([p[0] for p in problems])[:, None]
    b = np.stack([p[1] for p in problems])[:, None]
    u = np.stack([p[2] for p in problems])[:, None]
    res = qp.solve(u, Constraints(a, b, np.ones(b.shape, dtype=bool)))
    for i, (ai, bi, _) in enumerate(problems):
        assert res.max_violation[i, 0] == pytest.approx(max(least_violation_lp(ai, bi), 0.0), abs=1e-8)


@pytest.mark.parametrize("compute", ["numpy", "numba"])
def test_colliding_pairs_equal_every_pair_checked(compute):
    """The runner's collision count looks only at robots whose closest approach over the step is
    below the limit: on random crowded states it finds exactly the pairs a check of every pair's
    closest approach between the samples finds, including pairs apart at both samples (on each
    back end's ``held_closest``)."""
    from cbf_marl._formulas import held_squared_minimum
    from cbf_marl.backends import available, resolve
    from cbf_marl.experiments.runner import _colliding_pairs

    if compute not in available():
        pytest.skip("numba is not installed")

    rng = np.random.default_rng(3)
    found = between = 0
    dt, mass, limit = 0.025, 1.0, 0.08
    for n_agents in (2, 7, 40):
        positions = rng.uniform(0.0, 0.15 * np.sqrt(n_agents), size=(5, n_agents, 2))
        velocities = rng.normal(0.0, 3.0, size=(5, n_agents, 2))
        inputs = rng.normal(0.0, 10.0, size=(5, n_agents, 2))
        after = positions + velocities * dt + inputs * dt * dt / 2
        nearest = resolve("numpy").nearest_held(positions, velocities, inputs, after, mass=mass, dt=dt)
        pairs = _colliding_pairs((positions, velocities), inputs, nearest < limit, limit, mass, dt, resolve(compute))
        p = positions[:, None] - positions[:, :, None]
        v = velocities[:, None] - velocities[:, :, None]
        a = (inputs[:, None] - inputs[:, :, None]) / mass
        closest = np.sqrt(held_squared_minimum(p[..., 0], p[..., 1], v[..., 0], v[..., 1], a[..., 0], a[..., 1], dt))
        env, i, j = np.nonzero(closest < limit)
        assert pairs == {(e, x, y) for e, x, y in zip(env.tolist(), i.tolist(), j.tolist(), strict=True) if x < y}
        found += len(pairs)
        ends = np.linalg.norm(p, axis=-1), np.linalg.norm(after[:, None] - after[:, :, None], axis=-1)
        between += int(((closest < limit) & (ends[0] >= limit) & (ends[1] >= limit)).sum())
    assert found > 0 and between > 0


def test_without_a_filter_every_pair_meets():
    """With ``scheme="none"`` the 20 PD robots of paper_2d all reach the goal: every one of the
    190 pairs collides once, counted once."""
    batch = run_episodes(make_scenario("paper_2d"), "none", seeds=[0, 1])
    np.testing.assert_array_equal(batch.collisions, [190, 190])
