"""The compiled centralized solver (``solver="exact"``) against two independent solvers.

clarabel (interior point, polished onto its active set) and quadprog (Goldfarb-Idnani in
Fortran, dense, through qpsolvers, no polish) on crowded states of the goal scenarios and of
rendezvous at N = 2 to 100, with and without input limits and a sensing radius: the inputs agree
to 1e-8 and the feasibility verdicts are identical. A warm start (the speed-up the shield uses)
changes nothing but round-off, whatever keys it holds.
"""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl import backends, centralized
from cbf_marl.backends import available
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine
from cbf_marl.sources import InputLimit

pytestmark = pytest.mark.skipif("numba" not in available(), reason="the compiled solver needs numba")


def crowded(name: str, n_agents: int, envs: int, steps: int, push: float, dt_rows: bool = False):
    scenario = make_scenario(name, n_agents=n_agents, gamma=2.0)
    params = scenario.cbf.replace(dt=scenario.dt) if dt_rows else scenario.cbf
    engine = RendezvousEngine(scenario, envs)
    shielded = ShieldedEngine(engine, CBFShield("asymmetric", params))
    shielded.reset(list(range(envs)))
    for _ in range(steps):
        shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
    u_nom = push * scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
    return params, engine.positions.copy(), engine.velocities.copy(), u_nom


def quadprog_inputs(u_nom, positions, velocities, params, radius, limit_rows):
    """Each env's QP in dense form through quadprog: ``(u (B, N, 2), found (B,))``."""
    import qpsolvers

    n_envs, n_agents = u_nom.shape[:2]
    u, found = np.zeros_like(u_nom), np.zeros(n_envs, dtype=bool)
    limit_rows = centralized._unit_limit_rows(limit_rows)
    for env in range(n_envs):
        rows = centralized.pair_rows(positions[env], velocities[env], params, radius)
        G, h = centralized._matrix(rows, n_agents, limit_rows)
        x = qpsolvers.solve_qp(np.eye(2 * n_agents), -u_nom[env].ravel(), G.toarray(), h, solver="quadprog")
        if x is not None:
            u[env], found[env] = x.reshape(n_agents, 2), True
    return u, found


CASES = [  # (scenario, N, envs, steps into the crowd, push on the nominal input, limits, radius, dt rows)
    ("paper_2d", 2, 6, 60, 4.0, None, None, False),
    ("paper_2d", 12, 4, 200, 5.0, None, None, False),
    ("paper_2d", 12, 4, 200, 5.0, None, None, True),
    ("antipodal_swap", 20, 4, 150, 3.0, None, None, False),
    ("antipodal_swap", 20, 4, 150, 3.0, 2.0, None, True),
    ("random_goals", 40, 3, 200, 3.0, None, 1.0, True),
    ("antipodal_swap", 100, 1, 250, 2.0, None, None, True),
]


@pytest.mark.parametrize(("name", "n", "envs", "steps", "push", "u_max", "radius", "dt_rows"), CASES)
def test_exact_agrees_with_clarabel_and_quadprog(name, n, envs, steps, push, u_max, radius, dt_rows):
    params, p, v, u_nom = crowded(name, n, envs, steps, push, dt_rows)
    limits = None if u_max is None else InputLimit(u_max).rows()
    exact = centralized.solve(u_nom, p, v, params, radius=radius, limit_rows=limits, compute="numba")
    clarabel = centralized.solve(u_nom, p, v, params, radius=radius, limit_rows=limits, solver="clarabel")
    dense, found = quadprog_inputs(u_nom, p, v, params, radius, limits)
    assert (exact.n_active.sum(axis=-1) > 0).any(), "the state must be crowded for the test to mean anything"
    assert exact.n_backup == 0, "every env here has a solution the compiled method must certify"
    np.testing.assert_array_equal(exact.feasible, clarabel.feasible)
    np.testing.assert_array_equal(exact.feasible, found)
    np.testing.assert_allclose(exact.u, clarabel.u, rtol=0, atol=1e-8)
    np.testing.assert_allclose(exact.u[found], dense[found], rtol=0, atol=1e-8)
    np.testing.assert_array_equal(exact.n_rows, clarabel.n_rows)
    np.testing.assert_allclose(exact.margin, clarabel.margin, rtol=0, atol=1e-8)
    assert exact.max_violation.max() <= 1e-9


def test_infeasible_envs_get_the_same_verdict_and_fallback():
    """Input limits too tight for the braking the pairs need: no solution in some envs. The
    compiled method certifies none of those (they go to clarabel, counted in n_backup)."""
    params, p, v, u_nom = crowded("antipodal_swap", 12, 6, 120, 1.0)
    v = 3.0 * v  # closing faster than |u| <= 0.3 can stop
    limits = InputLimit(0.3).rows()
    exact = centralized.solve(u_nom, p, v, params, limit_rows=limits, compute="numba")
    clarabel = centralized.solve(u_nom, p, v, params, limit_rows=limits, solver="clarabel")
    _, found = quadprog_inputs(u_nom, p, v, params, None, limits)
    assert (~exact.feasible).any()
    np.testing.assert_array_equal(exact.feasible, clarabel.feasible)
    np.testing.assert_array_equal(exact.feasible, found)
    assert exact.n_backup >= (~exact.feasible).sum() and exact.n_fallback == (~exact.feasible).sum()
    np.testing.assert_allclose(exact.u, clarabel.u, rtol=0, atol=1e-8)  # the same relax fallback


@pytest.mark.parametrize("radius", [None, 0.3])
def test_each_env_s_margin_comes_with_the_qp_as_computed_apart(radius):
    """``env_margin=True``: each env's lowest (10) at its input, from the compiled method's own
    frames where it certified the env and computed for the envs it left to clarabel (the ones
    without a solution, which get the relax fallback): ``cbf.centralized_margin`` at the returned
    inputs, to the bit, on both back ends; the centralized scheme's step reads it from there."""
    from cbf_marl import cbf

    params, p, v, u_nom = crowded("antipodal_swap", 12, 6, 120, 1.0)
    v[:3] *= 3.0  # these envs without a solution under |u| <= 0.3, the others certified
    limits = InputLimit(0.3).rows()
    for compute in ("numba", "numpy"):
        result = centralized.solve(
            u_nom, p, v, params, radius=radius, limit_rows=limits, compute=compute, env_margin=True
        )  # fmt: skip
        expected = cbf.centralized_margin(p, v, result.u, params, compute="numpy", radius=radius)
        assert (~result.feasible).any() and (compute == "numpy" or 0 < result.n_backup < p.shape[0])
        np.testing.assert_array_equal(result.env_margin, expected)
    assert centralized.solve(u_nom, p, v, params, compute="numba").env_margin is None  # only when asked


def test_the_centralized_scheme_s_step_computes_no_margin_apart(monkeypatch):
    """The centralized scheme's step takes each env's (10) from the QP: the separate pass over
    the pairs is never called, and the statistics hold its value at the applied inputs."""
    from cbf_marl import cbf, shield

    params, p, v, _ = crowded("paper_2d", 20, 4, 100, 1.0)
    scenario = make_scenario("paper_2d", gamma=2.0)
    engine = RendezvousEngine(scenario, 4)
    shielded = ShieldedEngine(engine, CBFShield("centralized", params, compute="numba"))
    shielded.reset(list(range(4)), positions=p, velocities=v)
    before = engine.positions.copy(), engine.velocities.copy()
    apart = cbf.centralized_margin

    def refused(*args, **kwargs):
        raise AssertionError("the env margin computed apart")

    monkeypatch.setattr(shield.cbf, "centralized_margin", refused)
    _, out = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
    monkeypatch.undo()
    np.testing.assert_array_equal(shielded.last_centralized, apart(*before, out.u, params, compute="numpy"))


def test_a_warm_start_changes_only_round_off():
    """Right keys (the last step's active rows), stale keys, random keys: the same inputs."""
    params, p, v, u_nom = crowded("antipodal_swap", 20, 8, 150, 3.0)
    cold = centralized.solve(u_nom, p, v, params, compute="numba")
    warm = backends.resolve("numba").warm_start(8, 20)
    first = centralized.solve(u_nom, p, v, params, compute="numba", warm=warm)
    assert (warm.count > 0).all()
    again = centralized.solve(u_nom, p, v, params, compute="numba", warm=warm)  # from its own active rows
    rng = np.random.default_rng(0)
    noise = backends.resolve("numba").warm_start(8, 20)
    noise.keys[:] = rng.integers(0, 20 * 20, noise.keys.shape)
    noise.count[:] = rng.integers(0, 41, 8)
    random = centralized.solve(u_nom, p, v, params, compute="numba", warm=noise)
    for result in (first, again, random):
        assert result.n_backup == 0
        np.testing.assert_allclose(result.u, cold.u, rtol=0, atol=1e-10)
        np.testing.assert_array_equal(result.n_active, cold.n_active)
    with pytest.raises(centralized.InvalidArgumentError, match="warm: a warm start for 8 envs of 20 robots"):
        centralized.solve(u_nom, p, v, params, warm=backends.resolve("numba").warm_start(8, 19))


def test_the_shielded_engine_forgets_the_warm_start_on_reset():
    """An episode does not depend on the one before: after a reset, the same trajectory bit for bit."""
    scenario = make_scenario("paper_2d", n_agents=10, gamma=1.0)
    engine = RendezvousEngine(scenario, 2)
    shielded = ShieldedEngine(engine, CBFShield("centralized", scenario.cbf))
    runs = []
    for _ in range(2):
        shielded.reset([4, 5])
        for _ in range(120):
            shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        runs.append(engine.positions.copy())
    assert shielded.warm is not None and (shielded.warm.count > 0).any()
    np.testing.assert_array_equal(runs[0], runs[1])
