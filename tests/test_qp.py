import numpy as np
import pytest
from helpers import least_violation_lp, random_problem
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import nnls

from cbf_marl import InfeasibleQPError, InvalidArgumentError, UnknownNameError, _compiled, backends, qp
from cbf_marl.backends.numpy import NumpyBackend, project_enumerate, project_incremental
from cbf_marl.cbf import Constraints

CLARABEL_TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10}


def pack(problems):
    """Problems of different row counts as one batch ``(R, 1, M)`` with a mask."""
    m_max = max(len(b) for _, b, _ in problems)
    r = len(problems)
    a = np.zeros((r, 1, m_max, 2))
    b = np.zeros((r, 1, m_max))
    mask = np.zeros((r, 1, m_max), dtype=bool)
    u = np.zeros((r, 1, 2))
    for i, (ai, bi, ui) in enumerate(problems):
        a[i, 0, : len(bi)], b[i, 0, : len(bi)], mask[i, 0, : len(bi)], u[i, 0] = ai, bi, True, ui
    return u, Constraints(a, b, mask)


@pytest.fixture(scope="module")
def problems():
    rng = np.random.default_rng(12345)
    out = []
    for i in range(10_000):
        out.append(random_problem(rng, int(rng.integers(1, 51)), degenerate=i % 4 == 0))
    return out


@pytest.fixture(scope="module")
def exact(problems):
    u, cons = pack(problems)
    return qp.solve(u, cons, tol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["clarabel", "quadprog"])
def test_exact_agrees_with_qpsolvers_on_10000_problems(problems, exact, backend):
    u, cons = pack(problems)
    options = CLARABEL_TIGHT if backend == "clarabel" else {}
    ref = qp.solve(u, cons, solver=backend, solver_options=options)
    # verdicts are compared where the problem is not within 1e-5 of the no-solution threshold
    clear = np.abs(exact.max_violation[:, 0] - 1e-6) > 1e-5
    clear &= ~((exact.max_violation[:, 0] == 0) & ~exact.feasible[:, 0])
    np.testing.assert_array_equal(exact.feasible[clear, 0], ref.feasible[clear, 0])
    both = exact.feasible[:, 0] & ref.feasible[:, 0] & (exact.max_violation[:, 0] == 0)
    assert both.sum() > 2000 and (~exact.feasible).sum() > 2000  # both kinds are well represented
    np.testing.assert_allclose(exact.u[both], ref.u[both], atol=1e-6)


@pytest.mark.slow
def test_verdict_and_violation_against_an_lp(problems, exact):
    for i in range(0, 10_000, 5):
        a, b, _ = problems[i]
        least = least_violation_lp(a, b)
        assert exact.max_violation[i, 0] == pytest.approx(max(least, 0.0), abs=1e-8)
        if abs(least - 1e-6) > 1e-8:
            assert bool(exact.feasible[i, 0]) == (least <= 1e-6)


@pytest.mark.parametrize("fast", ["incremental", "compiled"])
def test_incremental_equals_enumeration_reference(problems, fast):
    """Seidel's method (numpy, or compiled from the same formulas) against trying every line."""
    if fast == "compiled" and not _compiled.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    u, cons = pack(problems[:3000])
    rows = qp._UnitRows(cons.a[:, 0], cons.b[:, 0], cons.mask[:, 0], None)
    if fast == "compiled":
        got = qp._solve_exact(u[:, 0], rows, 1e-6, backends.resolve("numba"))
    else:
        got = qp._solve_exact(u[:, 0], rows, 1e-6, NumpyBackend(projection=project_incremental))
    ref = qp._solve_exact(u[:, 0], rows, 1e-6, NumpyBackend(projection=project_enumerate))
    np.testing.assert_array_equal(got[1], ref[1])
    np.testing.assert_allclose(got[0][ref[1]], ref[0][ref[1]], atol=1e-9)
    np.testing.assert_allclose(got[2], ref[2], atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_rows=st.integers(1, 30))
def test_kkt_conditions(seed, n_rows):
    """Feasibility, stationarity with multipliers >= 0 on active rows, complementary slackness."""
    rng = np.random.default_rng(seed)
    a, b, u_nom = random_problem(rng, n_rows, degenerate=seed % 3 == 0)
    res = qp.solve(u_nom[None], Constraints(a[None], b[None], np.ones((1, n_rows), dtype=bool)))
    if not res.feasible[0] or res.max_violation[0] > 0:
        return
    u = res.u[0]
    norm = np.linalg.norm(a, axis=1)
    slack = (b - a @ u) / norm
    assert slack.min() >= -1e-9  # primal feasibility (scaled rows)
    active = slack <= 1e-8
    if not active.any():
        np.testing.assert_allclose(u, u_nom, atol=1e-12)
        return
    # stationarity: u_nom - u = sum_k lambda_k a_k over active rows, lambda >= 0 (NNLS)
    lam, residual = nnls(a[active].T, u_nom - u)
    assert residual <= 1e-7 * (1 + np.linalg.norm(u_nom - u))
    assert np.all(lam >= 0)
    assert abs(lam @ (b[active] - a[active] @ u)) <= 1e-7  # complementary slackness


def test_feasible_nominal_passes_unchanged_and_no_rows():
    a = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    b = np.array([[1.0, 1.0]])
    u_nom = np.array([[0.3, -5.0]])
    res = qp.solve(u_nom, Constraints(a, b, np.ones((1, 2), dtype=bool)))
    assert np.array_equal(res.u, u_nom) and res.feasible.all() and res.n_active[0] == 0
    res = qp.solve(u_nom, Constraints(a, b, np.zeros((1, 2), dtype=bool)))
    assert np.array_equal(res.u, u_nom) and res.n_rows[0] == 0


def test_solution_of_a_corner():
    a = np.array([[[1.0, 0.0], [0.0, 2.0]]])
    b = np.array([[1.0, 2.0]])
    res = qp.solve(np.array([[3.0, 4.0]]), Constraints(a, b, np.ones((1, 2), dtype=bool)))
    np.testing.assert_allclose(res.u, [[1.0, 1.0]], atol=1e-14)
    assert res.n_active[0] == 2 and res.status[0] == qp.Status.OPTIMAL


def infeasible_strip():
    """u_x <= -1 and u_x >= 1: no solution, least violation 1."""
    a = np.array([[[1.0, 0.0], [-2.0, 0.0]]])
    b = np.array([[-1.0, -2.0]])
    return Constraints(a, b, np.ones((1, 2), dtype=bool), brake=np.array([[7.0, 8.0]]))


def test_on_infeasible_choices():
    cons = infeasible_strip()
    u_nom = np.array([[0.5, 3.0]])
    relax = qp.solve(u_nom, cons, on_infeasible="relax")
    assert not relax.feasible[0] and relax.status[0] == qp.Status.INFEASIBLE
    assert relax.max_violation[0] == pytest.approx(1.0)
    assert relax.fallback == "relax" and relax.n_fallback == 1
    # relax minimises |u - u_nom|^2 + w sum max(0, scaled violation)^2; here both rows stay
    # violated, so 2 (x - 0.5) + 2 w (x + 1) + 2 w (x - 1) = 0 and y keeps its nominal value
    w = qp.RELAX_WEIGHT
    np.testing.assert_allclose(relax.u[0], [0.5 / (1 + 2 * w), 3.0], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(relax.u, qp.solve(u_nom, cons, on_infeasible="relax").u)  # deterministic
    assert np.array_equal(qp.solve(u_nom, cons, on_infeasible="nominal").u, u_nom)
    assert np.array_equal(qp.solve(u_nom, cons, on_infeasible="brake").u, [[7.0, 8.0]])
    with pytest.raises(InfeasibleQPError, match="1 robot") as info:
        qp.solve(u_nom, cons, on_infeasible="raise")
    assert info.value.robots == [(0,)]
    no_brake = Constraints(cons.a, cons.b, cons.mask)
    with pytest.raises(InvalidArgumentError, match="brake"):
        qp.solve(u_nom, no_brake, on_infeasible="brake")


def test_a_failing_backend_is_a_status(monkeypatch):
    import qpsolvers

    def broken(*args, **kwargs):
        raise RuntimeError("back end crashed")

    cons = Constraints(np.array([[[1.0, 0.0]]]), np.array([[-1.0]]), np.ones((1, 1), dtype=bool))
    monkeypatch.setattr(qpsolvers, "solve_qp", broken)
    res = qp.solve(np.zeros((1, 2)), cons, solver="quadprog", on_infeasible="nominal")
    assert res.status[0] == qp.Status.SOLVER_ERROR and not res.feasible[0] and res.n_fallback == 1
    monkeypatch.setattr(qpsolvers, "solve_qp", lambda *a, **k: None)
    res = qp.solve(np.zeros((1, 2)), cons, solver="quadprog", on_infeasible="relax")
    assert res.status[0] == qp.Status.NOT_FOUND and not res.feasible[0]
    assert res.u[0, 0] == pytest.approx(-1.0, abs=1e-5)  # relaxed onto the row


def test_batch_axes():
    rng = np.random.default_rng(7)
    problems = [random_problem(rng, 6) for _ in range(24)]
    u, cons = pack(problems)
    flat = qp.solve(u, cons)
    shaped = Constraints(cons.a.reshape(2, 3, 4, 6, 2), cons.b.reshape(2, 3, 4, 6), cons.mask.reshape(2, 3, 4, 6))
    res = qp.solve(u.reshape(2, 3, 4, 2), shaped)
    np.testing.assert_array_equal(res.u.reshape(24, 1, 2), flat.u)
    assert res.feasible.shape == (2, 3, 4)


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda c: qp.solve(np.zeros((1, 3)), c), InvalidArgumentError, r"u_nominal must have shape"),
        (lambda c: qp.solve(np.zeros((2, 2)), c), InvalidArgumentError, r"u_nominal must have shape \(1, 2\)"),
        (lambda c: qp.solve(np.array([[np.inf, 0.0]]), c), InvalidArgumentError, "u_nominal must be finite"),
        (lambda c: qp.solve(np.zeros((1, 2)), c, solver="magic"), UnknownNameError, "solver must be one of"),
        (lambda c: qp.solve(np.zeros((1, 2)), c, on_infeasible="pray"), UnknownNameError, "on_infeasible"),
        (lambda c: qp.solve(np.zeros((1, 2)), "rows"), InvalidArgumentError, "constraints must be"),
        (
            lambda c: qp.solve(
                np.zeros((1, 2)), Constraints(np.zeros((1, 1, 2)), np.ones((1, 1)), np.ones((1, 1), bool))
            ),
            InvalidArgumentError,
            "a = 0",
        ),
    ],
)
def test_bad_input(call, error, match):
    cons = Constraints(np.array([[[1.0, 0.0]]]), np.array([[1.0]]), np.ones((1, 1), dtype=bool))
    with pytest.raises(error, match=match):
        call(cons)


def test_relax_fallback_is_the_minimiser_of_its_objective(problems):
    """F(u) = |u - u_nom|^2 + w sum max(0, scaled violation)^2 is C1 and strictly convex: its
    gradient vanishes only at the minimiser. Check it on every infeasible random problem."""
    subset = problems[:3000]
    u_nom, cons = pack(subset)
    res = qp.solve(u_nom, cons, on_infeasible="relax")
    w = qp.RELAX_WEIGHT
    checked = 0
    for i in np.flatnonzero(~res.feasible[:, 0]):
        a, b, _ = subset[i]
        norm = np.linalg.norm(a, axis=1)
        a_hat, b_hat = a / norm[:, None], b / norm
        u = res.u[i, 0]
        viol = np.maximum(a_hat @ u - b_hat, 0.0)
        grad = 2 * (u - u_nom[i, 0]) + 2 * w * viol @ a_hat
        assert np.linalg.norm(grad) <= 1e-6 * (1 + np.linalg.norm(u - u_nom[i, 0])), i
        checked += 1
    assert checked > 500


def test_least_violation_lp_of_many_robots_is_each_robots_own():
    """Above 40 rows the least violation is one block LP by constraint generation: every robot's
    value must be the one HiGHS gives for that robot alone on all of its rows."""
    from cbf_marl.backends.numpy import least_violation_lp as block_lp

    rng = np.random.default_rng(11)
    n_robots, n_rows = 30, 99
    angle = rng.uniform(0, 2 * np.pi, (n_robots, n_rows))
    a = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    b = rng.normal(0.2, 0.5, (n_robots, n_rows)) * rng.uniform(0.1, 5.0, (n_robots, n_rows))
    mask = rng.random((n_robots, n_rows)) < 0.9
    mask[0] = False  # a robot with no rows: -inf
    mask[1, 1:] = False  # one row: unbounded below, -inf
    values = block_lp(a, b, mask)
    assert values[0] == -np.inf and values[1] == -np.inf
    for r in range(2, n_robots):
        assert values[r] == pytest.approx(least_violation_lp(a[r][mask[r]], b[r][mask[r]]), abs=1e-9)


@pytest.mark.parametrize("compute", ["numpy", "numba"])
def test_least_violation_of_many_rows_by_generation_is_the_lp(compute):
    """Above 40 rows each back end grows a working set on its own exact enumeration; every value
    must be HiGHS's block LP on all rows (to its 1e-9 tolerance), unbounded robots included."""
    from cbf_marl import backends
    from cbf_marl.backends.numpy import least_violation_lp as block_lp

    if compute not in backends.available():
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(5)
    n_robots, n_rows = 200, 99
    angle = rng.uniform(0, 2 * np.pi, (n_robots, n_rows))
    angle[:20] = rng.uniform(0, 0.9 * np.pi, (20, n_rows))  # every normal in one half-plane: unbounded
    a = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    b = rng.normal(0.2, 0.5, (n_robots, n_rows)) * rng.uniform(0.1, 5.0, (n_robots, n_rows))
    mask = rng.random((n_robots, n_rows)) < 0.9
    values = backends.resolve(compute).least_violation(a, b, mask)
    expected = block_lp(a, b, mask)
    assert np.isneginf(expected[:20]).all() and np.isfinite(expected[20:]).all()
    np.testing.assert_array_equal(np.isneginf(values), np.isneginf(expected))
    finite = np.isfinite(expected)
    np.testing.assert_allclose(
        values[finite], expected[finite], rtol=0, atol=1e-8 * (1 + np.abs(expected[finite])).max()
    )
    assert (expected[finite] > 0).sum() > 100  # most polygons empty: the values the no-solution test reads
    if compute == "numba":  # the kernel's generation is the numpy path's, step for step
        np.testing.assert_array_equal(values, backends.resolve("numpy").least_violation(a, b, mask))


@pytest.mark.parametrize("compute", ["numpy", "numba"])
@pytest.mark.parametrize("gap", [1e-9, 3e-7])
def test_a_polygon_empty_by_less_than_tol_breaks_its_rows_only_by_what_it_must(compute, gap):
    """A strip ``-gap/2 <= x <= -gap/2`` (empty by ``gap``, well below ``tol``) and a nominal input
    far to one side: the robot counts as feasible, and its input breaks a row by about the least
    violation ``gap / 2``, not by ``tol`` (which, repeated every step, took a pinned pair of a
    dense crowd 7e-8 m inside ``r_s``)."""
    a = np.array([[[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]]])
    b = np.array([[-gap / 2, -gap / 2, 5.0]])
    mask = np.ones((1, 3), dtype=bool)
    for u0 in ([3.0, 1.0], [-3.0, 1.0], [0.0, 9.0]):
        res = qp.solve(np.array([u0]), Constraints(a, b, mask), compute=compute)
        assert res.feasible.all()
        assert res.max_violation[0] == pytest.approx(gap / 2, rel=1e-6)
        worst = (np.einsum("mk,k->m", a[0], res.u[0]) - b[0]).max()
        round_off = 1e-12 * (1 + abs(u0[0]) + abs(u0[1]) + 5.0)  # the exact geometry's slack
        assert gap / 2 * (1 - 1e-6) <= worst <= gap / 2 + 1.01 * round_off
        assert res.u[0, 1] == pytest.approx(min(u0[1], 5.0))


@pytest.mark.slow
def test_a_dense_need_share_crowd_keeps_r_s_to_round_off():
    """The episode that found it: antipodal_swap, N = 100, gamma = 5, need_share, seed 1749966339
    (a chunk of the liveness benchmark): robots pinned between neighbours at exactly ``r_s``.
    With the whole-``tol`` relaxation it had 21 collision pairs (``r_s - 7e-8`` m) and then
    no-solution steps; now no pair comes closer than ``r_s`` beyond round-off."""
    from cbf_marl.experiments.runner import run_episodes
    from cbf_marl.scenarios import make_scenario

    scenario = make_scenario("antipodal_swap", n_agents=100, gamma=5.0)
    batch = run_episodes(scenario, "need_share", seeds=[1749966339], steps=837, cost_every=0)
    assert batch.no_solution_episodes == 0 and int(batch.collisions.sum()) == 0
    assert batch.min_distance >= 0.08 * (1 - 1e-10)
