"""Static obstacles (``cbf_marl.sources.Obstacles``): Theorem 2-O on random states, one held step
with the exact closest approach to every obstacle, whole episodes on both back ends, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar

from cbf_marl import backends, rendezvous_v0
from cbf_marl._formulas import held_squared_minimum
from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import InvalidArgumentError, UnsafeStateError
from cbf_marl.params import CBFParams
from cbf_marl.policies import PDPolicy
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield
from cbf_marl.sources import Obstacles
from cbf_marl.wrappers import SafetyFilter

COMPUTES = [c for c in ("numpy", "numba") if c in backends.available()]


def point_segment(p, a, b):
    """Distance from points ``p (..., 2)`` to the segment ``[a, b]`` (an independent reference)."""
    w = b - a
    ww = w @ w
    t = np.clip(((p - a) @ w) / ww, 0.0, 1.0) if ww > 0 else np.zeros(np.shape(p)[:-1])
    return np.linalg.norm(p - (a + t[..., None] * w), axis=-1)


def segment_segment(p0, p1, a, b, samples=201):
    """Distance between the segments ``[p0, p1]`` and ``[a, b]``: densely sampled, then refined
    (the distance from a point moving along a segment to a convex set is convex in its parameter)."""
    ts = np.linspace(0.0, 1.0, samples)
    along = point_segment(p0 + ts[:, None] * (p1 - p0), a, b)
    k = int(np.argmin(along))
    lo, hi = ts[max(k - 1, 0)], ts[min(k + 1, samples - 1)]
    fine = minimize_scalar(lambda t: point_segment(p0 + t * (p1 - p0), a, b), bounds=(lo, hi), method="bounded",
                           options={"xatol": 1e-14})  # fmt: skip
    return min(float(along[k]), float(fine.fun))


def set_margin(p, v, obstacles: Obstacles, params: CBFParams):
    """Each obstacle's room ``(rows,)`` in the safe set of a robot at ``p`` with velocity ``v``:
    the distance of the segment ``[p, p + T_c v]`` (in continuous time, of ``p``) to the obstacle,
    minus ``r_o``; written without the library's formulas."""
    r_o = obstacles.clearance(params)
    horizon = params.t_c if params.dt is not None else 0.0
    p1 = p + horizon * v
    out = []
    for x, y, radius in obstacles.circles:
        out.append(point_segment(np.array([x, y]), p, p1) - radius - r_o)
    for x0, y0, x1, y1 in obstacles.segments:
        out.append(segment_segment(p, p1, np.array([x0, y0]), np.array([x1, y1])) - r_o)
    if obstacles.box is not None:  # each wall: the nearer of the segment's ends
        x0, y0, x1, y1 = obstacles.box
        out += [min(f(p), f(p1)) - r_o for f in (
            lambda q: q[0] - x0, lambda q: q[1] - y0, lambda q: x1 - q[0], lambda q: y1 - q[1])]  # fmt: skip
    return np.array(out)


def random_world(seed: int):
    rng = np.random.default_rng(seed)
    circles = np.column_stack([rng.uniform(-1, 1, (4, 2)), rng.uniform(0.02, 0.3, 4)])
    starts = rng.uniform(-1, 1, (3, 2))
    segments = np.column_stack([starts, starts + rng.normal(0, 0.5, (3, 2))])
    return Obstacles(circles=circles, segments=segments, box=(-1.5, -1.5, 1.5, 1.5)), rng


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), gamma=st.floats(0.3, 20.0), sampled=st.booleans())
def test_theorem_2_o_the_brake_input_keeps_every_obstacle_row(seed, gamma, sampled):
    """Theorem 2-O: on random robots (crowded around the obstacles) in each obstacle's safe set,
    the brake input ``-brake_gain v`` satisfies every obstacle row, in continuous time and for the
    hold, for any gamma: ``b - a . u = gamma (d - r_o) + bend >= 0``."""
    obstacles, rng = random_world(seed)
    params = CBFParams(gamma=gamma, t_c=0.025, r_s=0.08, dt=0.025 if sampled and gamma * 0.025 <= 1 else None)
    p = rng.uniform(-1.6, 1.6, (1, 150, 2))
    v = rng.normal(0, 1.5, (1, 150, 2))
    a, b, _ = obstacles.rows(p, v, params)
    u = -params.brake_gain * v
    slack = b - np.einsum("bnkx,bnx->bnk", a, u)
    inside = np.array([set_margin(p[0, i], v[0, i], obstacles, params) >= 0 for i in range(150)])
    assert inside.sum() > 150  # robot-obstacle pairs in the set: many
    scale = 1.0 + np.abs(b[0])
    assert np.all(slack[0][inside] >= -1e-12 * scale[inside])


def test_the_library_and_the_reference_agree_on_the_safe_set():
    """The rows' distance is the obstacle's support along the witness: in the set it is at least
    the independent margin's distance (and equal to it up to round-off for discs and walls)."""
    obstacles, rng = random_world(7)
    params = CBFParams(gamma=5.0, t_c=0.025, r_s=0.08, dt=0.025)
    p = rng.uniform(-1.6, 1.6, (1, 300, 2))
    v = rng.normal(0, 1.5, (1, 300, 2))
    a, b, _ = obstacles.rows(p, v, params)
    u = -params.brake_gain * v
    slack = (b - np.einsum("bnkx,bnx->bnk", a, u))[0] / params.gamma  # d - r_o
    for i in range(300):
        margin = set_margin(p[0, i], v[0, i], obstacles, params)
        inside = margin >= 0
        assert np.all(slack[i][inside] >= margin[inside] - 1e-9)  # the support is at least the witness distance


@pytest.mark.parametrize("compute", COMPUTES)
def test_one_held_step_keeps_every_robot_off_every_obstacle(compute):
    """The lemma: from states in the set, the filtered input of an asymmetric QP asked for a
    random input keeps every robot at least ``r_o`` from every obstacle at every time of the held
    step (the exact closest approach), and it ends in the set again."""
    obstacles, rng = random_world(11)
    scenario = make_scenario("paper_2d", gamma=5.0)
    params = scenario.cbf.replace(dt=scenario.dt)
    r_o = obstacles.clearance(params)
    dt, checked = scenario.dt, 0
    for _ in range(6):
        grid = np.stack(np.meshgrid(np.linspace(-1.35, 1.35, 10), np.linspace(-1.35, 1.35, 10)), -1).reshape(-1, 2)
        p = (grid[rng.choice(100, 40, replace=False)] + rng.uniform(-0.05, 0.05, (40, 2)))[None]  # >= 0.2 m apart
        v = rng.normal(0, 1.0, (1, 40, 2))
        keep = np.array([np.all(set_margin(p[0, i], v[0, i], obstacles, params) >= 0) for i in range(40)])
        shield = CBFShield("asymmetric", params, sources=[obstacles], compute=compute, neighbors=1e-9)
        engine = RendezvousEngine(scenario.replace(n_agents=40), 1, compute=compute)
        engine.reset([0], positions=p[0], velocities=v[0])
        out = shield(engine.sense(), rng.normal(0, 8.0, (1, 40, 2)))
        assert out.result.feasible[0][keep].all()  # Theorem 2-O: a solution for every robot in the set
        u = out.u[0]
        for i in np.flatnonzero(keep):
            acc = u[i] / params.mass
            for x, y, radius in obstacles.circles:  # exact: the squared distance to the centre is a quartic
                rel = np.array([x, y]) - p[0, i]
                low = np.sqrt(held_squared_minimum(*rel, *(-v[0, i]), *(-acc), dt)) - radius
                assert low >= r_o - 1e-9
            ts = np.linspace(0.0, dt, 201)
            start, speed = p[0, i], v[0, i]
            path = start + ts[:, None] * speed + 0.5 * ts[:, None] ** 2 * acc
            for x0, y0, x1, y1 in obstacles.segments:  # the path's closest approach, refined
                a0, b0 = np.array([x0, y0]), np.array([x1, y1])
                k = int(np.argmin(point_segment(path, a0, b0)))

                def gap(t, p0=start, v0=speed, w=acc, a0=a0, b0=b0):
                    return point_segment(p0 + t * v0 + 0.5 * t * t * w, a0, b0)

                at = minimize_scalar(
                    gap,
                    bounds=(ts[max(k - 1, 0)], ts[min(k + 1, 200)]), method="bounded", options={"xatol": 1e-15},
                )  # fmt: skip
                assert min(at.fun, point_segment(path, a0, b0).min()) >= r_o - 1e-9
            x0, y0, x1, y1 = obstacles.box
            assert path[:, 0].min() >= x0 + r_o - 1e-9 and path[:, 0].max() <= x1 - r_o + 1e-9
            assert path[:, 1].min() >= y0 + r_o - 1e-9 and path[:, 1].max() <= y1 - r_o + 1e-9
            end_p, end_v = path[-1], v[0, i] + dt * acc
            assert np.all(set_margin(end_p, end_v, obstacles, params) >= -1e-9)
            checked += 1
    assert checked > 30


@pytest.mark.parametrize("compute", COMPUTES)
def test_an_episode_among_obstacles_never_loses_its_solution(compute):
    """paper_2d with a pillar at the rendezvous point, two more and a wall in the way, inside a
    box: the asymmetric filter has a solution at every step and no robot comes within ``r_o`` of
    an obstacle at a sample (between samples: the lemma, tested above)."""
    obstacles = Obstacles(
        circles=[(0.0, 0.0, 0.15), (0.5, 0.3, 0.1), (-0.4, 0.5, 0.08)],
        segments=[(-0.6, -0.5, -0.2, -0.6)],
        box=(-1.3, -1.3, 1.3, 1.3),
    )
    env = SafetyFilter(
        rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0, compute=compute),
        sources=[obstacles],
        compute=compute,
    )
    pd = PDPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    lowest = np.inf
    while env.agents:
        obs, _, _, _, infos = env.step({a: pd(obs[a]) for a in env.agents})
        lowest = min(lowest, obstacles.distances(env.unwrapped.engine.positions).min())
        assert all(info["cbf"]["feasible"] for info in infos.values())
    assert infos["robot_0"]["cbf"]["n_rows"] == 19 + obstacles.n_rows
    assert obstacles.clearance(env.unwrapped.shield.params) - 1e-12 <= lowest < 0.05  # pressed against the pillar
    assert env.stats.no_solution_steps.sum() == 0
    assert env.stats.min_distance[0] >= 0.08 - 1e-10


@pytest.mark.skipif("numba" not in backends.available(), reason="needs numba")
def test_obstacle_rows_are_the_same_on_both_back_ends():
    """Symmetric rows (so some robots have no solution) with random obstacles: the numpy path
    and the fused kernel give the same verdicts, row counts and, to round-off, inputs."""
    obstacles, rng = random_world(3)
    p = rng.uniform(-1.2, 1.2, (200, 2))
    p = p[(obstacles.distances(p) > 0.1).all(axis=-1)][:12]
    sc = make_scenario("paper_2d", gamma=5.0).replace(n_agents=len(p))
    u_nom = rng.normal(0, 5, (1, len(p), 2))
    results = []
    for compute in ("numpy", "numba"):
        engine = RendezvousEngine(sc, 1, compute=compute)
        engine.reset([0], positions=p, velocities=rng.normal(0, 0.5, (len(p), 2)) * 0 + 0.3)
        results.append(CBFShield("symmetric", sc.cbf, compute=compute, sources=[obstacles])(engine.sense(), u_nom))
    np.testing.assert_array_equal(results[0].result.feasible, results[1].result.feasible)
    np.testing.assert_array_equal(results[0].result.n_rows, results[1].result.n_rows)
    np.testing.assert_allclose(results[0].u, results[1].u, atol=1e-9)
    np.testing.assert_allclose(results[0].margin, results[1].margin, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"circles": [(0.0, np.nan, 0.1)]}, r"circles\[0\] must be finite, got \[0.0, nan, 0.1\]"),
        ({"circles": [(0.0, 0.0, 0.1), (1.0, 0.0, -0.2)]}, r"circles\[1\]: the radius must be > 0, got -0.2"),
        ({"segments": [(0.0, 0.0, 0.0, 0.0)]}, r"segments\[0\] must have a nonzero length"),
        ({"segments": [(0.0, 0.0, 1.0)]}, r"segments must be \(K, 4\) rows of \(x0, y0, x1, y1\), got shape \(1, 3\)"),
        ({"box": (1.0, 0.0, 0.0, 1.0)}, r"box must be \(x_min, y_min, x_max, y_max\) with min < max"),
        ({}, "at least one circle, segment or a box"),
        ({"circles": [(0.0, 0.0, 0.1)], "r_o": -1.0}, "r_o"),
    ],
)
def test_bad_obstacles_are_one_clear_error(kwargs, message):
    with pytest.raises(InvalidArgumentError, match=message):
        Obstacles(**kwargs)


def test_a_start_inside_an_obstacle_is_refused_naming_both():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d"), sources=[Obstacles(circles=[(1.0, 0.0, 0.05)])])
    with pytest.raises(
        UnsafeStateError, match=r"robot 0 \(env 0\) starts .* from circle 0 \(centre \(1, 0\), radius 0.05\)"
    ):
        env.reset(seed=0)


def test_the_closest_approach_to_every_obstacle_is_exact_between_samples():
    """``Obstacles.held_distances`` against a dense sampling of each held step (20,001 points):
    never above it, and within its resolution (a path that crosses a wall: 0, the samples about
    1e-5)."""
    obstacles = Obstacles(circles=[(0.3, 0.1, 0.1)], segments=[(-0.5, 0.2, 0.4, 0.6), (0.1, -0.4, 0.1, -0.1)],
                          box=(-1, -1, 1, 1))  # fmt: skip
    rng = np.random.default_rng(0)
    dt = 0.05
    ts = np.linspace(0, dt, 20001)
    for _ in range(150):
        p, v, u = rng.uniform(-0.9, 0.9, (1, 1, 2)), rng.normal(0, 3, (1, 1, 2)), rng.normal(0, 60, (1, 1, 2))
        exact = obstacles.held_distances(p, v, u, 1.0, dt)[0, 0]
        path = p[0, 0] + ts[:, None] * v[0, 0] + 0.5 * ts[:, None] ** 2 * u[0, 0]
        sampled = obstacles.distances(path[:, None, :]).min(axis=0)[0]
        assert np.all(exact <= sampled + 1e-12)
        assert np.all(sampled - exact < 2e-5)


@pytest.mark.parametrize("name", ["doorway", "obstacle_field", "arena"])
def test_the_obstacle_scenarios_pass_pettingzoo_and_keep_their_robots_safe(name):
    """Each scenario with obstacles: PettingZoo's API test behind the filter (which picks up the
    scenario's obstacles), the obstacle keys in infos, and seeded asymmetric episodes with no
    no-solution step, no pair below ``r_s`` and no robot within ``r_o`` of an obstacle (exact)."""
    from pettingzoo.test import parallel_api_test

    from cbf_marl.experiments import run_episodes

    env = SafetyFilter(rendezvous_v0.parallel_env(scenario=name, n_agents=8))
    parallel_api_test(env, num_cycles=30)
    _, infos = env.reset(seed=1)
    assert {"obstacle_distance", "obstacle_collision"} <= set(infos["robot_0"])
    sc = make_scenario(name, n_agents=8, gamma=5.0)
    assert infos["robot_0"]["cbf"]["n_rows"] == 0  # (the report before the first step)
    batch = run_episodes(sc, "asymmetric", seeds=[0, 1, 2], steps=300)
    assert batch.no_solution_episodes == 0
    assert batch.collisions.sum() == 0 and batch.obstacle_collisions.sum() == 0
    assert batch.min_obstacle_distance.min() >= sc.obstacles.clearance(sc.cbf) * (1 - 1e-10)
    assert batch.min_distance >= sc.cbf.r_s * (1 - 1e-10)


def test_a_scenario_refuses_starts_and_goals_too_close_to_an_obstacle():
    pillar = Obstacles(circles=[(0.0, 0.0, 0.15)])
    sc = make_scenario("paper_2d", obstacles=pillar)  # its rendezvous point is inside the pillar
    with pytest.raises(UnsafeStateError, match=r"goals: robot 0 \(env 0\) has its goal .* circle 0"):
        RendezvousEngine(sc, 1).reset([0])
    with pytest.raises(InvalidArgumentError, match="obstacles must be a cbf_marl.sources.Obstacles or None"):
        make_scenario("paper_2d", obstacles=[(0.0, 0.0, 0.1)])
    with pytest.raises(InvalidArgumentError, match="fewer than 20 free places"):
        make_scenario("obstacle_field", n_circles=40, radius=0.8)
    with pytest.raises(InvalidArgumentError, match="radius must be < side / 2"):
        make_scenario("obstacle_field", radius=2.0)


def test_the_benchmark_of_an_obstacle_scenario_has_obstacle_columns(tmp_path):
    import csv

    from cbf_marl.experiments.benchmark import OBSTACLE_COLUMNS, BenchmarkConfig, benchmark

    config = BenchmarkConfig(scenario="doorway", n_agents=(4,), schemes=("asymmetric",), trials=2, max_cycles=150,
                             out=str(tmp_path))  # fmt: skip
    benchmark(config, progress=False)
    with (tmp_path / "benchmark_doorway.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert set(OBSTACLE_COLUMNS) <= set(rows[0]) and int(rows[0]["obstacle_collisions"]) == 0
    assert float(rows[0]["min_obstacle_distance"]) >= 0.04 * (1 - 1e-10)
    assert "obstacle_collisions" in (tmp_path / "benchmark_doorway.md").read_text()


@pytest.mark.skipif("numba" not in backends.available(), reason="needs numba")
def test_the_compiled_obstacle_kernels_equal_numpy():
    """Rows and closest approaches on both back ends: the rows and every per-obstacle distance
    bit for bit; the screened nearest-obstacle kernel (which skips obstacles that cannot hold the
    minimum) gives exactly the minimum of them."""
    obstacles, rng = random_world(5)
    params = CBFParams(gamma=5.0, t_c=0.025, r_s=0.08, dt=0.025)
    p = rng.uniform(-1.4, 1.4, (6, 50, 2))
    v = rng.normal(0, 1.5, (6, 50, 2))
    u = rng.normal(0, 20, (6, 50, 2))
    end = p + v * 0.025 + 0.5 * u * 0.025**2
    arrays = obstacles._arrays()
    fast, ref = backends.resolve("numba"), backends.resolve("numpy")
    rows = [backend.obstacle_rows(p, v, *arrays, params, 0.04) for backend in (fast, ref)]
    for one, other in zip(*rows, strict=True):
        np.testing.assert_array_equal(one, other)
    each = ref.obstacle_held(p, v, u, 1.0, 0.025, *arrays)
    np.testing.assert_array_equal(fast.obstacle_held(p, v, u, 1.0, 0.025, *arrays), each)
    np.testing.assert_array_equal(fast.obstacle_held_nearest(p, v, u, end, 1.0, 0.025, *arrays), each.min(axis=-1))


def test_observations_and_the_state_show_the_obstacles():
    """In a scenario with obstacles each observation ends with the nearest three obstacles' nearest
    points relative to the robot (nearest first, each with a 1), computed here independently, and
    ``state()`` ends with the obstacles; the spaces say so."""
    env = rendezvous_v0.parallel_env(scenario="arena", n_agents=8)
    obs, _ = env.reset(seed=3)
    engine, obstacles = env.unwrapped.engine, env.unwrapped.scenario.obstacles
    assert env.observation_space("robot_0").shape == (4 + 5 * engine.k_neighbors + 9,)
    for i, agent in enumerate(env.agents):
        p = engine.positions[0, i]
        distance = obstacles.distances(p[None])[0]
        nearest = np.argsort(distance, kind="stable")[:3]
        block = obs[agent][-9:].reshape(3, 3)
        np.testing.assert_allclose(np.linalg.norm(block[:, :2], axis=-1), distance[nearest], rtol=1e-6)
        np.testing.assert_array_equal(block[:, 2], 1.0)
    state = env.state()
    assert state.shape == env.state_space.shape
    np.testing.assert_array_equal(state[-obstacles.state().size :], obstacles.state())
