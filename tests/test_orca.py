"""ORCA (the RVO2 library) side by side with the filters: the same episodes, measured the same way."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import rvo2  # the orca extra: the README's test command installs it

from cbf_marl.errors import MissingDependencyError
from cbf_marl.experiments import orca
from cbf_marl.experiments.benchmark import BenchmarkConfig, benchmark, benchmark_chunks
from cbf_marl.experiments.executors import run_chunk
from cbf_marl.experiments.runner import lone_robot, run_episodes
from cbf_marl.scenarios import make_scenario


def _native_orca(scenario, seed: int, steps: int, options: orca.OrcaOptions):
    """ORCA as RVO2 runs it by itself (its own float32 integration), from the engine's start."""
    from cbf_marl.engine import RendezvousEngine

    engine = RendezvousEngine(scenario, 1)
    engine.reset([seed])
    top = lone_robot(scenario).top_speed
    r_s = scenario.cbf.r_s
    sim = rvo2.PyRVOSimulator(
        scenario.dt, options.neighbor_distance * r_s, options.max_neighbors, options.time_horizon,
        options.time_horizon_obst, r_s / 2, top,
    )  # fmt: skip
    for p in engine.positions[0]:
        sim.addAgent(tuple(map(float, p)))
    goals = engine.goals[0]
    trace = [engine.positions[0].copy()]
    for _ in range(steps):
        p = np.array([sim.getAgentPosition(i) for i in range(scenario.n_agents)])
        w = orca.preferred_velocities(p, goals, top, scenario.dt)
        for i in range(scenario.n_agents):
            sim.setAgentPrefVelocity(i, tuple(map(float, w[i])))
        sim.doStep()
        trace.append(np.array([sim.getAgentPosition(i) for i in range(scenario.n_agents)]))
    return np.array(trace)


def _closest_between_samples(trace: np.ndarray) -> np.ndarray:
    """Each step's closest pair of agents moving in straight lines between the samples of
    ``trace (T + 1, N, 2)``: the minimum over ``s`` in [0, 1] of ``|d + s e|``, by hand."""
    d = trace[:-1, :, None] - trace[:-1, None]
    e = (trace[1:, :, None] - trace[1:, None]) - d
    s = np.clip(-(d * e).sum(-1) / np.maximum((e * e).sum(-1), 1e-300), 0.0, 1.0)
    gaps = np.linalg.norm(d + s[..., None] * e, axis=-1)
    n = trace.shape[1]
    gaps[:, np.arange(n), np.arange(n)] = np.inf
    return gaps.min(axis=(1, 2))


def test_orca_on_the_engine_is_rvo2s_own_trajectory():
    """The engine moves ORCA's agents as RVO2 itself does, and each step's closest approach it
    reports is the one along RVO2's own straight steps (to RVO2's float32 round-off)."""
    scenario = make_scenario("antipodal_swap", n_agents=8)
    steps = 120
    trace = _native_orca(scenario, 7, steps, orca.OrcaOptions())
    batch = orca.run_orca(scenario, seeds=[7], steps=steps)
    expected = _closest_between_samples(trace)
    assert expected.min() < scenario.cbf.r_s  # ORCA's pairs come closer than r_s here
    assert np.allclose(batch.min_distance_per_step[0], expected, atol=2e-4)


def test_a_lone_agent_goes_straight_at_the_top_speed_and_arrives():
    """With nobody within its neighbour distance, ORCA's velocity is the preferred one: the robot
    covers ``top_speed * dt`` a step toward the goal, so it arrives in distance / speed."""
    scenario = make_scenario("antipodal_swap", n_agents=2)
    top = lone_robot(scenario).top_speed
    batch = orca.run_orca(scenario, seeds=[0], options=orca.OrcaOptions(neighbor_distance=0.01))
    start, goal = scenario.nominal_state()[0], scenario.nominal_goals()
    distance = float(np.linalg.norm(goal - start, axis=-1).max())
    # arrives after ceil(distance / (top dt)) steps, success one step later (its speed drops to 0)
    expected = (math.ceil(distance / (top * scenario.dt) - 1e-6) + 1) * scenario.dt
    assert batch.success.all()
    assert batch.time_to_rendezvous[0] == pytest.approx(expected, abs=1.5 * scenario.dt)


def test_circles_are_given_to_orca_as_polygons_that_contain_them():
    """Every edge of a circle's polygon is at least the radius from its centre (ORCA sees a bigger
    obstacle, never a smaller one), and at most radius / cos(pi / sides)."""
    scenario = make_scenario("obstacle_field", n_agents=8)
    sides = 12
    polygons = orca.obstacle_polygons(scenario, sides)
    circles = scenario.obstacles.circles
    assert len(polygons) == len(circles) + len(scenario.obstacles.segments) + (scenario.obstacles.box is not None)
    for (x, y, r), polygon in zip(circles, polygons, strict=False):
        v = np.array(polygon) - [x, y]
        w = np.roll(v, -1, axis=0)
        # distance from the centre to each edge's line, and the polygon is counterclockwise
        cross = v[:, 0] * w[:, 1] - v[:, 1] * w[:, 0]
        edge = np.linalg.norm(w - v, axis=-1)
        assert np.all(cross > 0)
        assert np.all(cross / edge >= r * (1 - 1e-12))
        assert np.all(np.linalg.norm(v, axis=-1) <= r / math.cos(math.pi / sides) * (1 + 1e-12))


def test_a_squeezed_agent_is_counted_as_orcas_fallback():
    """An agent between two that close in on it at once has no velocity inside all its half-planes
    at a low top speed: the fallback is counted; two agents far apart never are."""
    sim = rvo2.PyRVOSimulator(0.1, 1.0, 10, 2.0, 2.0, 0.05, 0.05)
    for x, v in ((-0.11, 0.5), (0.0, 0.0), (0.11, -0.5)):
        i = sim.addAgent((x, 0.0))
        sim.setAgentVelocity(i, (v, 0.0))
        sim.setAgentPrefVelocity(i, (v, 0.0))
    sim.doStep()
    assert orca._fallback(sim, 1, sim.getAgentVelocity(1))
    far = rvo2.PyRVOSimulator(0.1, 1.0, 10, 2.0, 2.0, 0.05, 1.0)
    for x in (-5.0, 5.0):
        far.addAgent((x, 0.0))
    for i in range(2):
        far.setAgentPrefVelocity(i, (1.0 - 2 * i, 0.0))
    far.doStep()
    assert not any(orca._fallback(far, i, far.getAgentVelocity(i)) for i in range(2))


def test_the_benchmark_row_is_run_orca_on_the_filters_seeds():
    """``schemes=(..., "orca")``: the ORCA row is :func:`run_orca` on the same seeds as the
    filter's row, whose episodes have the same starts; the filter keeps every pair >= r_s, ORCA
    (a velocity method, half the avoidance each, no guarantee between samples) does not here."""
    config = BenchmarkConfig(
        scenario="antipodal_swap", n_agents=(8,), schemes=("asymmetric", "orca"), trials=3, max_cycles=150,
        cost_every=0, out=None,
    )  # fmt: skip
    chunks = benchmark_chunks(config)
    ours = next(c for c in chunks if c.scheme == "asymmetric")
    theirs = next(c for c in chunks if c.scheme == "orca")
    assert ours.seeds == theirs.seeds
    batch = run_chunk(theirs)
    scenario = make_scenario("antipodal_swap", n_agents=8, max_cycles=150)
    direct = orca.run_orca(scenario, seeds=list(theirs.seeds))
    assert np.array_equal(batch.collisions, direct.collisions)
    assert np.array_equal(batch.min_distance_per_step, direct.min_distance_per_step)
    filtered = run_episodes(scenario, "asymmetric", seeds=list(ours.seeds), cost_every=0)
    assert filtered.min_distance >= scenario.cbf.r_s - 1e-6
    assert direct.collisions.sum() > 0 and direct.min_distance < scenario.cbf.r_s


def test_the_benchmark_writes_the_orca_row(tmp_path):
    config = BenchmarkConfig(
        scenario="doorway", n_agents=(8,), schemes=("orca",), trials=2, max_cycles=60, cost_every=0, out=tmp_path
    )
    (row,) = benchmark(config, progress=False)
    assert row["scheme"] == "orca" and row["trials"] == 2
    assert "orca" in (tmp_path / "benchmark_doorway.md").read_text()
    assert np.isfinite(row["min_obstacle_distance"])


def test_without_rvo2_a_clear_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rvo2", None)  # import rvo2 raises ImportError
    assert not orca.available()
    with pytest.raises(MissingDependencyError, match=r"cbf-marl\[orca\]"):
        benchmark(BenchmarkConfig(n_agents=(8,), schemes=("orca",), trials=1), progress=False)
    with pytest.raises(MissingDependencyError, match="RVO2"):
        orca.run_orca(make_scenario("antipodal_swap", n_agents=2), seeds=[0])


def test_bad_orca_options_name_the_argument():
    with pytest.raises(Exception, match="time_horizon"):
        orca.OrcaOptions(time_horizon=0.0)
    with pytest.raises(Exception, match="circle_sides"):
        orca.OrcaOptions(circle_sides=2)
