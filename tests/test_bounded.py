"""Bounded acceleration (Theorem 2-U): with ``u_max`` the speed rows keep every robot where the
brake input is inside the limit, so a brake-certified split always has a solution within it; and
no input the filter outputs, fallbacks included, ever leaves the limit."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cbf_marl import cbf
from cbf_marl.engine import RendezvousEngine, Sensed
from cbf_marl.errors import GuaranteeWarning, InfeasibleQPError, UnsafeStateError
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.params import CBFParams
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine
from cbf_marl.sources import InputLimit, Obstacles, RobotInputLimits, SpeedLimit


def _state(rng, n, r_s, top):
    """Robots at least ``r_s`` apart, velocities in the speed set (a third on its edge)."""
    spread = 0.12 * np.sqrt(n) + 0.2
    for _ in range(500):
        p = rng.uniform(-spread, spread, (n, 2))
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + 1e9 * np.eye(n)
        if d.min() >= r_s:
            break
    else:
        assume(False)
    angle = rng.uniform(0, 2 * np.pi, n)
    speed = top * np.where(rng.random(n) < 0.3, 1.0, rng.random(n))  # a third at the bound
    return p, speed[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 25),
    gamma=st.floats(0.3, 20.0),
    u_max=st.floats(0.2, 20.0),
    sampled=st.booleans(),
    scheme=st.sampled_from(["asymmetric", "need_share"]),
    aspect=st.one_of(st.none(), st.floats(0.1, 10.0)),
)
def test_theorem_2_u_the_brake_input_satisfies_every_row_within_the_limit(
    seed, n, gamma, u_max, sampled, scheme, aspect
):
    """In the set (pairs >= r_s, speeds in the speed set, off the obstacles), ``-K v`` satisfies
    every pair row, obstacle row, speed row and the limit (the 16-gon, or a box of ``aspect``),
    and every QP has a solution inside it."""
    rng = np.random.default_rng(seed)
    dt = 0.025 if sampled and gamma * 0.025 <= 1 else None
    params = CBFParams(gamma=gamma, t_c=0.025, r_s=0.08, dt=dt)
    limit = InputLimit(u_max) if aspect is None else InputLimit(box=(u_max, u_max * aspect))
    top = SpeedLimit(limit).top_speed(params)
    p, v = _state(rng, n, params.r_s, top)
    if dt is not None:  # Theorem 2-D's set: every pair's segment [p, p + T_c v] misses the disc, not only d >= r_s
        off = ~np.eye(n, dtype=bool)
        p_rel, v_rel = p[None, :] - p[:, None], v[None, :] - v[:, None]
        assume(bool((cbf.h_sampled(p_rel[off], v_rel[off], params) >= 0).all()))
    circles = np.column_stack([rng.uniform(-1, 1, (3, 2)), rng.uniform(0.02, 0.2, 3)])
    far = (np.linalg.norm(p[:, None] - circles[None, :, :2], axis=-1) - circles[:, 2] >= 0.05).all(axis=0)
    obstacles = Obstacles(circles=circles[far]) if far.any() else None
    shield = CBFShield(scheme, params, u_max=limit, sources=[obstacles] if obstacles else None, compute="numpy")
    sensed = Sensed(p[None], v[None], None, None, p[None])
    rows = shield.constraints(sensed)
    brake = -params.brake_gain * v[None]
    slack = rows.b - np.einsum("bnmk,bnk->bnm", rows.a, brake)
    scale = 1.0 + np.abs(rows.b)
    assert np.all(np.where(rows.mask, slack, np.inf) >= -1e-9 * scale)
    u_nom = rng.normal(0, 3 * u_max, (1, n, 2))
    out = shield(sensed, u_nom)
    assert out.result.feasible.all() and not out.fallback_used.any()
    assert limit.worst(out.u).max() <= 1 + 1e-9
    if aspect is not None:
        assert np.all(np.abs(out.u) <= np.array(limit.box) * (1 + 1e-9))


@pytest.mark.parametrize("on_infeasible", ["relax", "brake", "nominal"])
def test_no_fallback_leaves_the_limit(on_infeasible):
    """The symmetric split squeezed, with a tight limit and no speed rows: robots without a
    solution get their fallback scaled onto the limit, counted; ``"raise"`` raises instead."""
    scenario = make_scenario("paper_2d", gamma=5.0)
    batch_inputs = []
    engine = RendezvousEngine(scenario, 4)
    shield = CBFShield("symmetric", scenario.cbf.replace(dt=scenario.dt), u_max=1.0, speed_limit=False,
                       on_infeasible=on_infeasible)  # fmt: skip
    shielded = ShieldedEngine(engine, shield)
    shielded.reset([0, 1, 2, 3])
    for _ in range(150):
        result, out = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        batch_inputs.append(result.applied)
    applied = np.stack(batch_inputs)
    assert shielded.stats.fallback_count.sum() > 0
    assert np.linalg.norm(applied, axis=-1).max() <= 1.0 + 1e-9
    if on_infeasible != "nominal":  # relax and brake inputs here leave the limit: scaled, counted
        assert shielded.stats.clipped_count.sum() > 0
    assert shielded.stats.clipped_count.sum() <= shielded.stats.fallback_count.sum()


def test_raise_instead_of_a_fallback_outside_the_limit():
    scenario = make_scenario("paper_2d", gamma=5.0)
    with pytest.raises(InfeasibleQPError):
        run_episodes(scenario, "symmetric", seeds=[0], u_max=1.0, speed_limit=False, on_infeasible="raise",
                     cost_every=0, steps=300)  # fmt: skip


def test_the_speed_set_is_invariant_under_the_hold():
    """From a state in the speed set, the filtered input held over ``dt`` ends every robot in it
    again (the sampled speed rows are exact at the next sample)."""
    rng = np.random.default_rng(4)
    params = CBFParams(gamma=5.0, t_c=0.025, r_s=0.08, dt=0.025)
    limit = InputLimit(1.5)
    a, c = limit.rows()
    top = SpeedLimit(limit).top_speed(params)
    p, v = _state(rng, 12, params.r_s, top)
    out = CBFShield("asymmetric", params, u_max=1.5, compute="numpy")(
        Sensed(p[None], v[None], None, None, p[None]), rng.normal(0, 5, (1, 12, 2))
    )
    v_next = v + out.u[0] * params.dt / params.mass
    assert (v_next @ a.T).max() <= (c / params.brake_gain).max() * (1 + 1e-9)


def test_episodes_with_the_bound_never_lose_their_solution():
    """paper_2d at gamma 5 with ``u_max`` 2 and 1 (today 20 of 20 episodes collide at 1 without
    the speed rows): no no-solution step, no pair below r_s, every input within the limit."""
    scenario = make_scenario("paper_2d", gamma=5.0)
    for u_max in (2.0, 1.0):
        batch = run_episodes(scenario, "asymmetric", seeds=list(range(4)), u_max=u_max, cost_every=0, steps=200)
        assert batch.no_solution_episodes == 0
        assert batch.min_distance >= scenario.cbf.r_s - 1e-9
        assert batch.fallback_count.sum() == 0


def test_a_start_too_fast_for_the_bound_is_refused_naming_the_robot():
    scenario = make_scenario("paper_2d", gamma=5.0)
    with pytest.raises(UnsafeStateError, match=r"velocities: robot \d+ \(env 0\) starts at .* u_max = 0.5"):
        run_episodes(scenario, "asymmetric", seeds=[0], u_max=0.5, cost_every=0, steps=2)


def test_a_box_limit_is_kept_by_every_output_fallbacks_included():
    scenario = make_scenario("paper_2d", gamma=5.0)
    limit = InputLimit(box=(1.5, 0.5))
    engine = RendezvousEngine(scenario, 3)
    shielded = ShieldedEngine(engine, CBFShield("symmetric", scenario.cbf.replace(dt=scenario.dt), u_max=limit,
                                                speed_limit=False, on_infeasible="brake"))  # fmt: skip
    shielded.reset([0, 1, 2])
    for _ in range(100):
        result, _ = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        assert np.all(np.abs(result.applied) <= np.array([1.5, 0.5]) * (1 + 1e-9))
    assert shielded.stats.clipped_count.sum() > 0
    with pytest.raises(Exception, match="exactly one"):
        InputLimit(1.0, box=(1.0, 1.0))
    with pytest.raises(Exception, match=r"box\[1\] \(ay\)"):
        InputLimit(box=(1.0, -1.0))


def test_speed_limit_must_be_a_bool():
    with pytest.raises(Exception, match="speed_limit must be True or False"):
        CBFShield("asymmetric", CBFParams(gamma=1.0, t_c=0.025, r_s=0.08), u_max=1.0, speed_limit="yes")


@pytest.mark.skipif("numba" not in __import__("cbf_marl").backends.available(), reason="needs numba")
def test_the_speed_rows_are_the_same_on_both_back_ends():
    scenario = make_scenario("paper_2d", gamma=1.0)
    inputs = {}
    for compute in ("numpy", "numba"):
        engine = RendezvousEngine(scenario, 3, compute=compute)
        shielded = ShieldedEngine(engine, CBFShield("asymmetric", scenario.cbf.replace(dt=scenario.dt), u_max=2.0,
                                                    compute=compute))  # fmt: skip
        shielded.reset([0, 1, 2])
        seen = []
        for _ in range(60):
            result, _ = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
            seen.append(result.applied)
        inputs[compute] = np.stack(seen)
    np.testing.assert_allclose(inputs["numba"], inputs["numpy"], atol=1e-9)


def test_the_sensing_radius_of_theorem_2_r_against_its_formula_and_the_warning():
    params = CBFParams(gamma=5.0, t_c=0.025, r_s=0.08, dt=0.025)
    speed = SpeedLimit(InputLimit(5.0))
    v_max = 5.0 / params.brake_gain  # the 16-gon's vertices are on the circle of radius u_max
    assert speed.sensing_radius(params) == pytest.approx(0.08 + 2 * v_max * 0.05 + 5.0 * 0.025**2, rel=1e-12)
    box = SpeedLimit(InputLimit(box=(3.0, 4.0)))
    assert box.sensing_radius(params) == pytest.approx(0.08 + 2 * 5.0 / params.brake_gain * 0.05 + 5.0 * 0.025**2)
    needed = speed.sensing_radius(params)
    with pytest.warns(GuaranteeWarning, match=rf"0.09 m is below the {needed:.4g} m"):
        CBFShield("asymmetric", params, u_max=5.0, neighbors=0.09)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        CBFShield("asymmetric", params, u_max=5.0, neighbors=needed)
        CBFShield("asymmetric", params, neighbors=0.09)  # no speed rows: no condition to check


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 30), gamma=st.floats(0.3, 20.0), u_max=st.floats(0.5, 20.0))
def test_theorem_2_r_one_held_step_at_the_radius(seed, n, gamma, u_max):
    """From random states with every speed in the speed set and every pair in its safe set, the
    filter with the theorem's sensing radius has a solution for every robot, no pair comes within
    r_s over the held step (exact closest approach), and every pair within the radius after it
    is in its set."""
    from cbf_marl import backends

    rng = np.random.default_rng(seed)
    params = CBFParams(gamma=min(gamma, 40.0), t_c=0.025, r_s=0.08, dt=0.025)
    assume(params.gamma * 0.025 <= 1)
    limit = InputLimit(u_max)
    speed = SpeedLimit(limit)
    radius = speed.sensing_radius(params)
    v_max = u_max / params.brake_gain
    p, v = _state(rng, n, params.r_s + 2 * v_max * params.t_c, speed.top_speed(params))
    shield = CBFShield("asymmetric", params, u_max=u_max, neighbors=radius, compute="numpy")
    out = shield(Sensed(p[None], v[None], None, None, p[None]), rng.normal(0, 3 * u_max, (1, n, 2)))
    assert out.result.feasible.all()
    backend = backends.resolve("numpy")
    env, robot = np.zeros(n, dtype=np.intp), np.arange(n)
    closest = backend.held_closest(p[None], v[None], out.u, env, robot, limit=np.inf, mass=1.0, dt=params.dt)
    closest[robot, robot] = np.inf
    assert closest.min() >= params.r_s - 1e-9
    p2 = p + v * params.dt + 0.5 * out.u[0] * params.dt**2
    v2 = v + out.u[0] * params.dt
    d = np.linalg.norm(p2[:, None] - p2[None], axis=-1) + np.eye(n) * 1e9
    n_ij = (p2[None] - p2[:, None]) / d[..., None]
    d_dot = np.einsum("ijk,ijk->ij", v2[None] - v2[:, None], n_ij)
    inside = d <= radius
    assert np.all(((d - params.r_s) >= -1e-9)[inside])
    assert np.all(((d - params.r_s + params.t_c * d_dot) >= -1e-9)[inside])


def test_episodes_with_the_theorem_s_radius_never_collide():
    """paper_2d, u_max 5, the radius the theorem asks for (0.0998 m at gamma 5, 0.1014 at 1): no
    no-solution step and no pair below r_s; without u_max a 0.12 m radius collides."""
    for gamma in (1.0, 5.0):
        scenario = make_scenario("paper_2d", gamma=gamma)
        params = scenario.cbf.replace(dt=scenario.dt)
        radius = SpeedLimit(InputLimit(5.0)).sensing_radius(params)
        batch = run_episodes(scenario, "asymmetric", seeds=list(range(1000, 1006)), u_max=5.0, neighbors=radius,
                             cost_every=0)  # fmt: skip
        assert batch.no_solution_episodes == 0
        assert batch.min_distance >= scenario.cbf.r_s - 1e-9
    blind = run_episodes(scenario, "asymmetric", seeds=list(range(1000, 1006)), neighbors=0.12, cost_every=0)
    assert blind.collisions.sum() > 0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 20), gamma=st.floats(0.3, 20.0), sampled=st.booleans())
def test_theorem_2_u_robot_by_robot_with_one_limit_per_robot(seed, n, gamma, sampled):
    """A team of different robots (``u_max`` one per robot): each robot's brake input satisfies its
    own rows in the set, and each robot's filtered input stays inside its own limit."""
    rng = np.random.default_rng(seed)
    params = CBFParams(gamma=gamma, t_c=0.025, r_s=0.08, dt=0.025 if sampled and gamma * 0.025 <= 1 else None)
    u_max = rng.uniform(0.3, 10.0, n)
    limits = RobotInputLimits(u_max)
    speed = SpeedLimit(limits)
    _, c = limits.offsets(n)
    p, v = _state(rng, n, params.r_s, 1.0)
    v = v * (c.min(axis=1) / params.brake_gain)[:, None]  # each robot within its own speed set
    shield = CBFShield("asymmetric", params, u_max=u_max, compute="numpy")
    sensed = Sensed(p[None], v[None], None, None, p[None])
    rows = shield.constraints(sensed)
    slack = rows.b - np.einsum("bnmk,bnk->bnm", rows.a, -params.brake_gain * v[None])
    assert np.all(np.where(rows.mask, slack, np.inf) >= -1e-9 * (1.0 + np.abs(rows.b)))
    out = shield(sensed, rng.normal(0, 20, (1, n, 2)))
    assert out.result.feasible.all()
    assert np.all(np.linalg.norm(out.u[0], axis=-1) <= u_max * (1 + 1e-9))
    assert speed.top_speed(params) == pytest.approx(c.min() / params.brake_gain)


def test_one_limit_per_robot_is_checked_against_the_robots():
    scenario = make_scenario("paper_2d", gamma=5.0)
    with pytest.raises(Exception, match=r"u_max: one value per robot must have 20 entries for 20 robots, got 3"):
        run_episodes(scenario, "asymmetric", seeds=[0], u_max=[2.0, 3.0, 4.0], cost_every=0, steps=2)
    with pytest.raises(Exception, match=r"u_max\[1\] must be a finite number > 0"):
        CBFShield("asymmetric", scenario.cbf, u_max=[2.0, -1.0])


def test_a_limit_given_as_a_source_is_kept_by_the_fallbacks_as_u_max_is():
    """``sources=[InputLimit(1)]`` is ``u_max=1, speed_limit=False``: the same inputs, fallbacks
    scaled onto the limit and counted."""
    scenario = make_scenario("paper_2d", gamma=5.0)
    runs = []
    for options in ({"sources": [InputLimit(1.0)]}, {"u_max": 1.0, "speed_limit": False}):
        engine = RendezvousEngine(scenario, 2)
        shielded = ShieldedEngine(engine, CBFShield("symmetric", scenario.cbf.replace(dt=scenario.dt),
                                                    on_infeasible="brake", **options))  # fmt: skip
        shielded.reset([0, 1])
        applied = [shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))[0].applied
                   for _ in range(120)]  # fmt: skip
        runs.append((np.stack(applied), int(shielded.stats.clipped_count.sum())))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1] > 0
    assert np.linalg.norm(runs[0][0], axis=-1).max() <= 1.0 + 1e-9


def test_after_scaling_the_margins_are_those_of_the_applied_inputs():
    """A scaled fallback changes the input: the robot's decentralized margin and its env's (10)
    reported with it are recomputed for the applied input (against the full rows and
    :func:`cbf_marl.cbf.centralized_margin`)."""
    from cbf_marl import cbf

    scenario = make_scenario("paper_2d", gamma=5.0)
    params = scenario.cbf.replace(dt=scenario.dt)
    engine = RendezvousEngine(scenario, 3)
    engine.reset([0, 1, 2])
    shield = CBFShield("symmetric", params, u_max=1.0, speed_limit=False, on_infeasible="brake")
    checked = 0
    for _ in range(150):
        sensed = engine.sense()
        out = shield(sensed, scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        if out.clipped is not None:
            rows = shield.constraints(sensed)
            slack = rows.b - np.einsum("bnmk,bnk->bnm", rows.a, out.u)
            np.testing.assert_allclose(out.margin, np.where(rows.mask, slack, np.inf).min(axis=-1), atol=1e-9)
            if out.centralized_margin is not None:
                want = cbf.centralized_margin(sensed.positions, sensed.velocities, out.u, params)
                np.testing.assert_allclose(out.centralized_margin, want, atol=1e-9)
            checked += 1
        engine.step(out.u)
    assert checked > 0
