"""Liveness methods: the registry, the right-hand rule against its formula, and the safety argument
(a method changes only the reference input, so Theorem 2's feasibility and (10) still hold)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import cbf, liveness, rendezvous_v0
from cbf_marl.backends import available
from cbf_marl.engine import Sensed
from cbf_marl.errors import InvalidArgumentError, UnknownNameError
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.params import CBFParams
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield
from cbf_marl.wrappers import SafetyFilter

PARAMS = CBFParams(gamma=1.0, t_c=0.025, r_s=0.08)


def _sensed(positions, velocities, goals=((5.0, 0.0), (-5.0, 0.0))):
    positions, velocities = np.asarray(positions, float)[None], np.asarray(velocities, float)[None]
    goals = np.broadcast_to(np.asarray(goals, float)[: positions.shape[1]], positions.shape)
    return Sensed(positions, velocities, None, None, goals)


def test_the_registry_and_its_errors():
    assert liveness.names()[:3] == ("none", "right_hand", "roundabout")
    with pytest.raises(UnknownNameError, match="liveness must be one of 'none', 'right_hand', 'roundabout'"):
        CBFShield("asymmetric", PARAMS, liveness="left_hand")
    with pytest.raises(InvalidArgumentError, match="needs a filter"):
        CBFShield("none", PARAMS, liveness="right_hand")
    with pytest.raises(UnknownNameError, match="already registered"):
        liveness.register("none", lambda *a: a[1], summary="", source="")
    with pytest.raises(InvalidArgumentError, match="RightHandRule.reach must be a finite number > 1"):
        liveness.RightHandRule(reach=1.0)


def test_right_hand_rule_against_its_formula():
    """Two robots at rest, head-on 0.2 m apart: each turns right of the other by
    gain |u| w(d), w(0.2) = (5 r_s - 0.2) / (4 r_s) = 0.625; a moving robot is left alone."""
    u = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    ref = liveness.RightHandRule()(_sensed([[-0.1, 0], [0.1, 0]], [[0, 0], [0, 0]]), u, PARAMS, None)
    np.testing.assert_allclose(ref[0], [[1.0, -2 * 0.625], [-1.0, 2 * 0.625]], rtol=1e-12)
    half = liveness.RightHandRule()(_sensed([[-0.1, 0], [0.1, 0]], [[0.05, 0], [0, 0]]), u, PARAMS, None)
    assert half[0, 0, 1] == pytest.approx(-2 * 0.625 * 0.5)  # half as slow: half the turn
    moving = liveness.RightHandRule()(_sensed([[-0.1, 0], [0.1, 0]], [[0.2, 0], [0, 0]]), u, PARAMS, None)
    np.testing.assert_array_equal(moving[0, 0], u[0, 0])
    beside = liveness.RightHandRule()(_sensed([[0, -0.1], [0, 0.1]], [[0, 0], [0, 0]]), u, PARAMS, None)
    np.testing.assert_array_equal(beside, u)  # a neighbour beside, not ahead: no turn
    outside = liveness.RightHandRule()(_sensed([[-0.1, 0], [0.1, 0]], [[0, 0], [0, 0]]), u, PARAMS, 0.1)
    np.testing.assert_array_equal(outside, u)  # beyond the sensing radius: not sensed
    home = _sensed([[-0.1, 0], [0.1, 0]], [[0, 0], [0, 0]], goals=((0.2, 0), (-0.2, 0)))
    np.testing.assert_array_equal(liveness.RightHandRule()(home, u, PARAMS, None), u)  # near its goal: settles


def test_the_filter_solves_the_same_qp_for_the_reference():
    """With a method the shield solves, over the same rows, the QP of the reference input; the
    correction is measured from the policy's action."""
    rng = np.random.default_rng(3)
    positions = np.stack(np.meshgrid(np.arange(4), np.arange(3)), -1).reshape(-1, 2) * 0.15
    sensed = _sensed(positions, rng.normal(0, 0.02, (12, 2)), goals=rng.uniform(-3, 3, (12, 2)))
    u_nom = rng.normal(0, 1, (1, 12, 2))
    u_ref = liveness.RightHandRule()(sensed, u_nom, PARAMS, None)
    assert not np.allclose(u_ref, u_nom)
    with_method = CBFShield("asymmetric", PARAMS, liveness="right_hand")(sensed, u_nom)
    of_reference = CBFShield("asymmetric", PARAMS)(sensed, u_ref)
    np.testing.assert_array_equal(with_method.u, of_reference.u)
    np.testing.assert_array_equal(with_method.u_reference, u_ref)
    np.testing.assert_allclose(with_method.correction, np.linalg.norm(with_method.u - u_nom, axis=-1))


@settings(max_examples=120, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(3, 30),
    gamma=st.floats(0.3, 20.0),
    radius=st.one_of(st.none(), st.floats(0.15, 2.0)),
    scheme=st.sampled_from(["asymmetric", "need_share"]),
    method=st.sampled_from(liveness.names()[1:]),
)
def test_with_a_liveness_method_every_qp_has_a_solution_and_10_holds(seed, n, gamma, radius, scheme, method):
    """Safety by construction, on random states in the safe set (every distance >= r_s), random
    goals and a random sensing radius: no no-solution robot and (10) >= -1e-9 for every pair that
    has rows, with every registered method turning the references of the slow robots."""
    rng = np.random.default_rng(seed)
    params = PARAMS.replace(gamma=gamma)
    side = 0.12 * np.sqrt(n) + 0.2
    for _ in range(200):  # robots in a square, at least r_s apart (some exactly at r_s)
        positions = rng.uniform(-side, side, (n, 2))
        d = np.linalg.norm(positions[:, None] - positions[None], axis=-1) + np.eye(n) * 1e9
        if d.min() >= params.r_s:
            break
    else:
        return
    velocities = rng.normal(0, 0.08, (n, 2)) * (rng.random((n, 1)) < 0.7)  # many slow, some at rest
    goals = rng.uniform(-2 * side, 2 * side, (n, 2))
    sensed = Sensed(positions[None], velocities[None], None, None, goals[None])
    u_nom = make_scenario("antipodal_swap").nominal_input(positions, velocities, goals)[None]
    shield = CBFShield(scheme, params, neighbors=radius, liveness=method, compute="numpy")
    out = shield(sensed, u_nom)
    assert out.result.feasible.all() and not out.fallback_used.any()
    condition = cbf.centralized_condition(positions, velocities, out.u[0], params)
    with_rows = ~np.eye(n, dtype=bool) if radius is None else cbf.pairwise_distance(positions) <= radius
    assert condition[with_rows].min(initial=np.inf) >= -1e-9 * (1 + np.abs(condition[with_rows]).max(initial=0))


def test_the_right_hand_rule_resolves_the_antipodal_deadlock():
    """antipodal_swap, N = 8: behind (42) every robot stops in the middle; with the right-hand
    rule every robot reaches its goal, with no no-solution step and no collision."""
    scenario = make_scenario("antipodal_swap", n_agents=8)
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario=scenario), scheme="asymmetric", liveness="right_hand")
    assert env.shield.liveness == "right_hand"
    plain = run_episodes(scenario, "asymmetric", seeds=[0, 1])
    live = run_episodes(scenario, "asymmetric", seeds=[0, 1], liveness="right_hand")
    assert not plain.success.any() and plain.deadlocked.min() > 0
    assert live.success.all() and live.deadlocked.max() == 0
    assert live.no_solution_episodes == 0 and int(live.collisions.sum()) == 0


def test_the_roundabout_against_its_formula():
    """The roundabout turns as the right-hand rule (gain 4) but counts progress toward the goal,
    not speed, and only neighbours that stand or come toward the robot."""
    u = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    rule = liveness.Roundabout()
    at_rest = rule(_sensed([[-0.1, 0], [0.1, 0]], [[0, 0], [0, 0]]), u, PARAMS, None)
    np.testing.assert_allclose(at_rest[0], [[1.0, -4 * 0.625], [-1.0, 4 * 0.625]], rtol=1e-12)
    # sliding sideways at 0.5 m/s (no progress toward +x): still turns, unlike the right-hand rule
    sliding = _sensed([[-0.1, 0], [0.1, 0]], [[0, -0.5], [0, 0]])
    assert rule(sliding, u, PARAMS, None)[0, 0, 1] == pytest.approx(-4 * 0.625)
    np.testing.assert_array_equal(liveness.RightHandRule()(sliding, u, PARAMS, None)[0, 0], u[0, 0])
    # a neighbour moving across at 0.5 m/s does not block; one coming at 0.05 m/s (and moving, so
    # not standing) blocks by half
    across = _sensed([[-0.1, 0], [0.1, 0]], [[0, 0], [0, 0.5]])
    np.testing.assert_array_equal(rule(across, u, PARAMS, None)[0, 0], u[0, 0])
    coming = _sensed([[-0.1, 0], [0.1, 0]], [[0, 0], [-0.05, 0.3]])
    assert rule(coming, u, PARAMS, None)[0, 0, 1] == pytest.approx(-4 * 0.625 * 0.5)
    home = _sensed([[-0.1, 0], [0.1, 0]], [[0, 0], [0, 0]], goals=((0.2, 0), (-0.2, 0)))
    np.testing.assert_array_equal(rule(home, u, PARAMS, None), u)
    with pytest.raises(InvalidArgumentError, match="Roundabout.move_speed"):
        liveness.Roundabout(move_speed=0.0)


@pytest.mark.parametrize("scheme, share", [("asymmetric", 0.5), ("need_share", 1.0)])
def test_a_follower_cruises_at_most_the_splits_share_of_the_pair_slack(scheme, share):
    """Two robots in file, both moving at V along the line (the leader ahead at d): the pair
    condition (10) leaves them free (no relative velocity), but the follower's own row keeps it
    from coasting once V > share S / (1 + gamma T_c), S = gamma (d - r_s): a brake-certified
    split (sigma_ij >= 0) bounds a robot's own speed toward a neighbour, whatever the neighbour
    does. Checked on both sides of the bound, with the shield's rows."""
    d = 0.24
    bound = share * PARAMS.gamma * (d - PARAMS.r_s) / (1 + PARAMS.gamma * PARAMS.t_c)
    shield = CBFShield(scheme, PARAMS, compute="numpy")
    for speed, brakes in ((0.98 * bound, False), (1.02 * bound, True)):
        sensed = _sensed([[0.0, 0.0], [d, 0.0]], [[speed, 0.0], [speed, 0.0]], goals=((5.0, 0.0), (5.24, 0.0)))
        out = shield(sensed, np.zeros((1, 2, 2)))  # ask both to coast
        assert (out.u[0, 0, 0] < -1e-9) == brakes
        np.testing.assert_array_equal(out.u[0, 1], [0.0, 0.0])  # the leader is free
        assert cbf.centralized_condition(sensed.positions[0], sensed.velocities[0], np.zeros((2, 2)), PARAMS).min() > 0


def test_the_grid_finds_every_robot_within_the_cutoff():
    from cbf_marl.liveness import near_candidates

    rng = np.random.default_rng(3)
    positions = rng.uniform(-2, 2, (3, 300, 2))
    env, robot = np.repeat(np.arange(3), 50), np.tile(np.arange(0, 300, 6), 3)
    cand, valid = near_candidates(positions, env, robot, 0.35)
    for r in range(env.size):
        d = np.linalg.norm(positions[env[r]] - positions[env[r], robot[r]], axis=-1)
        found = set(cand[r][valid[r]].tolist())
        assert found == set(np.flatnonzero(d <= 0.35).tolist()) - {robot[r]}
        assert len(found) == valid[r].sum()  # each robot once


@pytest.mark.parametrize("compute", ["numpy", "numba"])
@pytest.mark.parametrize("name", ["right_hand", "roundabout", "detour"])
@pytest.mark.parametrize("radius", [None, 0.3])
def test_a_large_swarm_s_rule_on_the_grid_is_the_dense_rule(name, radius, compute, monkeypatch):
    """Above DENSE_MAX robots the rule looks only at the grid's candidates (numpy's candidate
    lists, or the compiled back end's kernel over the grid); the neighbours it leaves out weigh
    0, so the reference is the dense numpy one (to the order of the sums)."""
    from cbf_marl import liveness
    from cbf_marl.engine import Sensed

    if compute not in available():
        pytest.skip(f"{compute} not installed")

    rng = np.random.default_rng(7)
    side = 20
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2) * 0.1
    p = (grid + rng.uniform(-0.03, 0.03, grid.shape))[None]
    sensed = Sensed(p, rng.normal(0, 0.03, p.shape), None, None, p + rng.normal(0, 3, p.shape))
    params = CBFParams(gamma=1.0, t_c=0.025, r_s=0.08)
    u = rng.normal(0, 1, p.shape)
    monkeypatch.setattr(liveness, "DENSE_MAX", 100)
    on_grid = liveness.reference(name, sensed, u, params, radius, compute)
    monkeypatch.setattr(liveness, "DENSE_MAX", 10**9)
    dense = liveness.reference(name, sensed, u, params, radius, "numpy")
    np.testing.assert_allclose(on_grid, dense, rtol=0, atol=1e-12)
    assert np.abs(dense - u).max() > 0.1  # the rule acts on these robots


def test_the_turn_and_the_qp_correction_are_recorded_apart():
    """``mean_turn`` (the liveness method's ``|u_ref - u_nom|``) and ``mean_qp_correction`` (the
    QP's ``|u - u_ref|``) against a hand loop over the same episodes; without a method the turn is
    0 and the QP's part is the whole correction; with one the whole is at most the two parts."""
    from cbf_marl.engine import RendezvousEngine
    from cbf_marl.shield import ShieldedEngine, sampled_params

    scenario = make_scenario("crossing_flows", n_agents=8, max_cycles=120)
    seeds = [3, 4]
    batch = run_episodes(scenario, "need_share", seeds=seeds, liveness="roundabout")
    params = sampled_params(scenario.cbf, scenario.dt, True)
    shielded = ShieldedEngine(RendezvousEngine(scenario, 2), CBFShield("need_share", params, liveness="roundabout"))
    shielded.reset(seeds)
    turn, qp_part = np.zeros(2), np.zeros(2)
    for _ in range(scenario.max_cycles):
        engine = shielded.engine
        u_nom = scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
        _, out = shielded.step(u_nom)
        u_ref = u_nom if out.u_reference is None else out.u_reference
        turn += np.linalg.norm(u_ref - u_nom, axis=-1).mean(axis=-1)
        qp_part += np.linalg.norm(out.u - u_ref, axis=-1).mean(axis=-1)
    np.testing.assert_allclose(batch.mean_turn, turn / scenario.max_cycles, rtol=1e-12)
    np.testing.assert_allclose(batch.mean_qp_correction, qp_part / scenario.max_cycles, rtol=1e-12)
    assert np.all(batch.mean_turn > 0)
    assert np.all(batch.mean_correction <= batch.mean_turn + batch.mean_qp_correction + 1e-12)
    plain = run_episodes(scenario, "need_share", seeds=seeds)
    np.testing.assert_array_equal(plain.mean_turn, 0.0)
    np.testing.assert_allclose(plain.mean_qp_correction, plain.mean_correction, rtol=1e-12)
