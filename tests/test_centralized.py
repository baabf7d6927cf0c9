"""The centralized CBF-QP and the cost of decentralization, against independent computations."""

import itertools

import numpy as np
import pytest

from cbf_marl import CBFParams, InvalidArgumentError, UnknownNameError, centralized, rendezvous_v0
from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import InfeasibleQPError
from cbf_marl.experiments import run_episodes
from cbf_marl.qp import Status
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine
from cbf_marl.sources import InputLimit
from cbf_marl.wrappers import SafetyFilter

PARAMS = CBFParams(gamma=1.0, t_c=0.025, r_s=0.08)


def pair_condition_direct(p, v, u, params):
    """(10) of every pair i < j written out from the paper: ``(P,)``."""
    values = []
    for i, j in itertools.combinations(range(len(p)), 2):
        p_ij, v_ij = p[j] - p[i], v[j] - v[i]
        d = np.linalg.norm(p_ij)
        n = p_ij / d
        cross = p_ij[1] * v_ij[0] - p_ij[0] * v_ij[1]
        lf = v_ij @ n + params.t_c * cross**2 / d**3
        h = d + params.t_c * (v_ij @ n) - params.r_s
        values.append(lf + params.t_c / params.mass * n @ (u[j] - u[i]) + params.gamma * h)
    return np.array(values)


def kkt_by_enumeration(p, v, u_nom, params):
    """The centralized QP by brute force: every active set of the pair rows, the equality-
    constrained QP's dense KKT solve, keep the primal and dual feasible one (exact for small N)."""
    n = len(p)
    pairs = list(itertools.combinations(range(n), 2))
    G = np.zeros((len(pairs), 2 * n))
    h = np.zeros(len(pairs))
    for k, (i, j) in enumerate(pairs):  # (10) as G x <= h in x = u.ravel()
        p_ij = p[j] - p[i]
        n_ij = p_ij / np.linalg.norm(p_ij)
        g = params.t_c / params.mass * n_ij
        G[k, 2 * i : 2 * i + 2], G[k, 2 * j : 2 * j + 2] = g, -g
        h[k] = pair_condition_direct(p[[i, j]], v[[i, j]], np.zeros((2, 2)), params)[0]
    x0 = u_nom.ravel()
    best = None
    for size in range(len(pairs) + 1):
        for active in itertools.combinations(range(len(pairs)), size):
            active = list(active)
            if active:
                A = G[active]
                lam = np.linalg.lstsq(A @ A.T, A @ x0 - h[active], rcond=None)[0]
                x = x0 - A.T @ lam
                if np.any(lam < -1e-10):
                    continue
            else:
                x = x0
            if np.all(G @ x - h <= 1e-10):
                cost = np.sum((x - x0) ** 2)
                if best is None or cost < best[0] - 1e-12:
                    best = (cost, x)
    assert best is not None
    return best[1].reshape(n, 2)


def random_safe_state(rng, n, spread=0.4):
    while True:
        p = rng.uniform(-spread, spread, (n, 2))
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(n) * 9
        if d.min() > PARAMS.r_s * 1.05:
            return p, rng.normal(0, 0.5, (n, 2))


@pytest.mark.parametrize("n_agents", [2, 3, 4])
def test_matches_an_independent_kkt_solve(n_agents):
    rng = np.random.default_rng(n_agents)
    active_seen = 0
    for _ in range(25):
        p, v = random_safe_state(rng, n_agents, spread=0.12)
        u_nom = -40.0 * p + rng.normal(0, 5, (n_agents, 2))  # push everyone together: rows bind
        result = centralized.solve(u_nom[None], p[None], v[None], PARAMS)
        expected = kkt_by_enumeration(p, v, u_nom, PARAMS)
        assert bool(result.feasible[0]) and result.status[0] == Status.OPTIMAL
        np.testing.assert_allclose(result.u[0], expected, atol=1e-9)  # polished: exact, not 1e-6
        assert result.correction[0] == pytest.approx(np.sum((expected - u_nom) ** 2), rel=1e-6, abs=1e-9)
        assert pair_condition_direct(p, v, result.u[0], PARAMS).min() >= -1e-6
        active_seen += int(result.n_active[0].sum() > 0)
    assert active_seen >= 10  # the comparison is not only of unconstrained problems


def test_pair_rows_are_the_pair_condition():
    rng = np.random.default_rng(3)
    p, v = random_safe_state(rng, 6)
    u = rng.normal(0, 3, (6, 2))
    rows = centralized.pair_rows(p, v, PARAMS)
    np.testing.assert_allclose(rows.value(u), pair_condition_direct(p, v, u, PARAMS), rtol=1e-12, atol=1e-12)
    near = centralized.pair_rows(p, v, PARAMS, radius=0.3)
    d = np.linalg.norm(p[near.second] - p[near.first], axis=-1)
    all_d = np.linalg.norm(p[rows.second] - p[rows.first], axis=-1)
    assert np.all(d <= 0.3) and near.bound.size == int((all_d <= 0.3).sum())


def test_feasible_wherever_asymmetric_is_and_the_brake_satisfies_every_pair():
    """Theorem 2: the brake input satisfies every asymmetric row; the rows of a pair add up to
    twice (10), so it satisfies (10): the centralized QP is never empty on a safe state."""
    rng = np.random.default_rng(5)
    for gamma in (0.3, 1.0, 5.0, 20.0):
        params = PARAMS.replace(gamma=gamma)
        states = [random_safe_state(rng, int(rng.integers(2, 12)), spread=0.3) for _ in range(40)]
        for p, v in states:
            brake = -params.mass * (params.gamma + 1.0 / params.t_c) * v
            assert centralized.pair_rows(p, v, params).value(brake).min() >= -1e-9
            u_nom = rng.normal(0, 50, p.shape)
            result = centralized.solve(u_nom[None], p[None], v[None], params)
            assert bool(result.feasible[0]), result.solver_status


def test_asymmetric_inputs_keep_every_pair_and_never_beat_the_optimum():
    """Feasible asymmetric inputs satisfy (10) for every pair, so their total correction is at
    least the centralized optimum's: the cost of decentralization is >= 1."""
    scenario = make_scenario("paper_2d", n_agents=12, gamma=5.0)
    batch = run_episodes(scenario, "asymmetric", seeds=range(6), cost_every=3, steps=240)
    assert batch.no_solution_steps.sum() == 0 and batch.pair_violation_steps.sum() == 0
    ratios = batch.cost_ratio[np.isfinite(batch.cost_ratio)]
    assert ratios.size > 100 and ratios.min() >= 1.0 - 1e-6
    assert batch.cost_steps.tolist() == [80] * 6
    symmetric = run_episodes(scenario, "symmetric", seeds=range(6), cost_every=3, steps=240)
    assert symmetric.pair_violation_steps.sum() > 0  # its relaxed inputs break (10): the count sees it


def test_centralized_scheme_applies_the_qp_and_maps_feasibility_to_every_robot():
    scenario = make_scenario("paper_2d", n_agents=10, gamma=1.0)
    engine = RendezvousEngine(scenario, 3)
    shield = CBFShield("centralized", scenario.cbf, cost_every=1)
    shielded = ShieldedEngine(engine, shield)
    shielded.reset([0, 1, 2])
    for _ in range(150):
        u_nom = scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
        positions, velocities = engine.positions, engine.velocities
        _, out = shielded.step(u_nom)
        direct = centralized.solve(u_nom, positions, velocities, scenario.cbf)
        np.testing.assert_allclose(out.u, direct.u, rtol=0, atol=1e-10)  # warm-started: to round-off
        assert out.result.feasible.shape == (3, 10) and out.result.feasible.all()
        assert np.all((shielded.last_cost_ratio == 1.0) | np.isnan(shielded.last_cost_ratio))
    assert shielded.stats.pair_violation_steps.sum() == 0


def test_input_limits_and_infeasible_envs_are_reported_and_fall_back():
    """Two robots closing at 4 m/s, 0.1 m apart, with |u| <= 0.5: no input keeps (10)."""
    p = np.array([[[-0.05, 0.0], [0.05, 0.0]]])
    v = np.array([[[2.0, 0.0], [-2.0, 0.0]]])
    u_nom = np.zeros((1, 2, 2))
    rows = InputLimit(0.5).rows()
    for fallback in ("relax", "brake", "nominal"):
        result = centralized.solve(u_nom, p, v, PARAMS, limit_rows=rows, on_infeasible=fallback)
        assert not result.feasible[0] and result.status[0] == Status.INFEASIBLE
        assert result.fallback == fallback and result.n_fallback == 1 and result.max_violation[0] > 1e-6
    relaxed = centralized.solve(u_nom, p, v, PARAMS, limit_rows=rows)
    assert relaxed.u[0, 0, 0] < 0 < relaxed.u[0, 1, 0]  # the least violation brakes both robots
    with pytest.raises(InfeasibleQPError, match="centralized QP of 1 env"):
        centralized.solve(u_nom, p, v, PARAMS, limit_rows=rows, on_infeasible="raise")
    limited = centralized.solve(np.full((1, 2, 2), 3.0), 10 * p, 0 * v, PARAMS, limit_rows=rows)
    assert limited.feasible[0] and np.linalg.norm(limited.u[0], axis=-1).max() <= 0.5 + 1e-7


def test_mistakes_name_the_argument():
    expected = r"solver: the centralized QP takes 'exact' .* sparse qpsolvers back end, one of .*; got 'daqp'"
    with pytest.raises(UnknownNameError, match=expected):
        CBFShield("centralized", PARAMS, solver="daqp")
    with pytest.raises(UnknownNameError, match="sparse qpsolvers back end, one of 'exact', 'clarabel'"):
        centralized.solve(np.zeros((1, 2, 2)), np.zeros((1, 2, 2)), np.zeros((1, 2, 2)), PARAMS, solver="nope")
    with pytest.raises(InvalidArgumentError, match="cost_every must be an integer >= 0"):
        CBFShield("asymmetric", PARAMS, cost_every=-1)
    with pytest.raises(InvalidArgumentError, match=r"shape \(B, N, 2\)"):
        centralized.solve(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), PARAMS)
    mask = np.ones((3, 3), dtype=bool)
    shield = CBFShield("centralized", PARAMS, neighbors=mask)
    with pytest.raises(InvalidArgumentError, match="not a mask"):
        shield.reference(np.zeros((1, 3, 2)), np.zeros((1, 3, 2)), np.zeros((1, 3, 2)))


def test_safety_filter_infos_report_the_centralized_status_and_cost():
    env = SafetyFilter(rendezvous_v0.parallel_env(n_agents=6), scheme="centralized", cost_every=1)
    observations, _ = env.reset(seed=3)
    for _ in range(40):
        actions = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
        observations, _, _, _, infos = env.step(actions)
    info = infos["robot_0"]["cbf"]
    assert info["feasible"] and info["status"] == "optimal" and info["pair_condition_broken"] is False
    assert info["cost_ratio"] is None or info["cost_ratio"] == pytest.approx(1.0)
    plain = SafetyFilter(rendezvous_v0.parallel_env(n_agents=6), scheme="symmetric", cost_every=2)
    plain.reset(seed=3)
    ratios = []
    for _ in range(40):
        _, _, _, _, infos = plain.step({a: np.zeros(2, dtype=np.float32) for a in plain.agents})
        ratios.append(infos["robot_0"]["cbf"]["cost_ratio"])
    assert ratios[1::2] == [None] * 20  # measured on every second step only


def test_constraint_generation_is_the_full_qp(monkeypatch):
    """Above WORKING_SET_MIN_ROWS rows the QP is solved on a working set grown by the violated
    rows; its solution must be the one of all rows at once (to the back end's tolerance)."""
    scenario = make_scenario("antipodal_swap", n_agents=40, gamma=2.0)
    engine = RendezvousEngine(scenario, 4)
    shielded = ShieldedEngine(engine, CBFShield("asymmetric", scenario.cbf))
    shielded.reset([0, 1, 2, 3])
    for _ in range(120):  # into the crowd at the centre
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
    u_nom = 3.0 * scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
    grown = centralized.solve(u_nom, engine.positions, engine.velocities, scenario.cbf, solver="clarabel")
    monkeypatch.setattr(centralized, "WORKING_SET_MIN_ROWS", 10**9)
    full = centralized.solve(u_nom, engine.positions, engine.velocities, scenario.cbf, solver="clarabel")
    assert grown.feasible.all() and full.feasible.all() and (full.n_active.sum(axis=-1) > 0).all()
    np.testing.assert_allclose(grown.u, full.u, atol=1e-9)
    np.testing.assert_allclose(grown.correction, full.correction, rtol=1e-7)


@pytest.mark.skipif("osqp" not in centralized.solver_names(), reason="osqp not installed")
def test_a_second_sparse_back_end_gives_the_same_inputs():
    """clarabel (interior point) and osqp (ADMM) stop at different approximations; polished onto
    the active set, both give the QP's exact solution."""
    scenario = make_scenario("paper_2d", n_agents=12, gamma=1.0)
    engine = RendezvousEngine(scenario, 4)
    shielded = ShieldedEngine(engine, CBFShield("asymmetric", scenario.cbf))
    shielded.reset([0, 1, 2, 3])
    for _ in range(200):
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
    u_nom = 5.0 * scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
    results = {
        solver: centralized.solve(u_nom, engine.positions, engine.velocities, scenario.cbf, solver=solver)
        for solver in ("clarabel", "osqp")
    }
    assert all(r.feasible.all() for r in results.values()) and (results["clarabel"].n_active.sum(axis=-1) > 0).all()
    np.testing.assert_allclose(results["osqp"].u, results["clarabel"].u, atol=1e-9)
