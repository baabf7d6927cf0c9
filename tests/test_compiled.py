"""The compiled path (numba) against the numpy reference: two executions of one definition."""

import numpy as np
import pytest

from cbf_marl import _compiled, backends, cbf
from cbf_marl.backends.numpy import least_violation_enumerate
from cbf_marl.cbf import nearest_distance, pairwise_distance
from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import UnknownNameError, UnsafeStateError
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine

pytestmark = pytest.mark.skipif(not _compiled.HAVE_NUMBA, reason="numba is not installed")


@pytest.mark.parametrize("scheme", ["symmetric", "speed_ratio", "asymmetric"])
@pytest.mark.parametrize(
    "scenario, extra",
    [("paper_2d", {}), ("paper_2d", {"u_max": 1.0, "speed_limit": False}), ("paper_2d", {"neighbors": 0.3}),
     ("robot_experiment", {}), ("paper_1d", {"on_infeasible": "brake"})],
)  # fmt: skip
def test_compiled_shield_equals_numpy(scheme, scenario, extra):
    sc = make_scenario(scenario, gamma=5.0) if scenario == "paper_2d" else make_scenario(scenario)
    engines = [RendezvousEngine(sc, 6) for _ in range(2)]
    shields = [CBFShield(scheme, sc.cbf, compute=b, **extra) for b in ("numpy", "numba")]
    for engine in engines:
        engine.reset(list(range(6)))
    compared = infeasible = 0
    for _ in range(120):
        outs = []
        for engine, shield in zip(engines, shields, strict=True):
            u_nom = sc.nominal_input(engine.positions, engine.velocities)
            outs.append(shield(engine.sense(), u_nom))
        ref, fast = outs
        np.testing.assert_array_equal(ref.result.feasible, fast.result.feasible)
        np.testing.assert_allclose(fast.u, ref.u, atol=1e-9, rtol=1e-9)
        np.testing.assert_allclose(fast.result.max_violation, ref.result.max_violation, atol=1e-9)
        np.testing.assert_array_equal(fast.result.n_rows, ref.result.n_rows)
        np.testing.assert_allclose(fast.margin, ref.margin, atol=1e-7, rtol=1e-7)
        assert np.abs(fast.result.n_active - ref.result.n_active).max() <= 1
        infeasible += int((~ref.result.feasible).sum())
        compared += 1
        for engine in engines:
            engine.step(ref.u)  # same trajectory for both
    assert compared == 120
    if scheme == "symmetric" and scenario != "robot_experiment":
        assert infeasible > 0  # the fallback path was exercised


def test_centralized_margin_and_nearest_kernels():
    rng = np.random.default_rng(0)
    params = make_scenario("paper_2d").cbf
    for n_envs in (5, 10):  # parallel over robots (few envs) and over envs
        p = rng.uniform(-2, 2, (n_envs, 12, 2))
        v = rng.normal(size=(n_envs, 12, 2))
        u = rng.normal(size=(n_envs, 12, 2))
        np.testing.assert_allclose(
            cbf.centralized_margin(p, v, u, params, compute="numba"),
            cbf.centralized_margin(p, v, u, params, compute="numpy"),
            rtol=1e-12,
            atol=1e-12,
        )
        np.testing.assert_allclose(nearest_distance(p, compute="numba"), pairwise_distance(p).min(axis=-1), rtol=1e-14)


def test_compiled_constraints_are_built_on_demand():
    sc = make_scenario("paper_2d")
    engine = RendezvousEngine(sc, 2)
    engine.reset([0, 1])
    out = CBFShield("asymmetric", sc.cbf, compute="numba")(engine.sense(), np.zeros((2, 20, 2)))
    rows = out.constraints
    assert rows.a.shape == (2, 20, 20, 2)
    np.testing.assert_allclose(
        out.margin,
        np.where(rows.mask, rows.b - np.einsum("benk,bek->ben", rows.a, out.u), np.inf).min(axis=-1),
        rtol=1e-9,
    )


def test_least_violation_kernel_equals_numpy():
    from helpers import random_problem

    rng = np.random.default_rng(5)
    problems = [random_problem(rng, int(rng.integers(2, 30)), degenerate=i % 3 == 0) for i in range(2000)]
    m = max(len(p[1]) for p in problems)
    a = np.zeros((2000, m, 2))
    b = np.zeros((2000, m))
    mask = np.zeros((2000, m), dtype=bool)
    for i, (ai, bi, _) in enumerate(problems):
        norm = np.linalg.norm(ai, axis=1)
        a[i, : len(bi)], b[i, : len(bi)], mask[i, : len(bi)] = ai / norm[:, None], bi / norm, True
    fast = backends.resolve("numba").least_violation(a, b, mask)
    ref = least_violation_enumerate(a, b, mask)
    np.testing.assert_allclose(fast, ref, rtol=1e-12, atol=1e-12)
    assert np.isfinite(ref).sum() > 500


@pytest.mark.parametrize("scheme", ["symmetric", "asymmetric"])
def test_neighbour_grid_equals_the_dense_reference(scheme):
    """With >= 64 robots and a sensing radius the kernel looks up neighbours in a grid."""
    from cbf_marl.scenarios import CustomScenario

    rng = np.random.default_rng(4)
    idx = np.arange(150)
    p = np.stack([(idx % 15) * 0.1, (idx // 15) * 0.1], axis=-1) + rng.uniform(-0.005, 0.005, (150, 2))
    v = -0.5 * (p - p.mean(axis=0)) + rng.normal(0, 0.2, (150, 2))
    scenario = CustomScenario(
        positions=tuple(map(tuple, p)), velocities=tuple(map(tuple, v)), cbf=make_scenario("paper_2d", gamma=5.0).cbf
    )
    engine = RendezvousEngine(scenario, 2)
    engine.reset([0, 1])
    for radius in (0.12, 0.3, 5.0):
        u_nom = rng.normal(0, 1, (2, 150, 2))
        outs = [CBFShield(scheme, scenario.cbf, compute=b, neighbors=radius)(engine.sense(), u_nom)
                for b in ("numpy", "numba")]  # fmt: skip
        ref, fast = outs
        np.testing.assert_array_equal(fast.result.n_rows, ref.result.n_rows)
        np.testing.assert_array_equal(fast.result.feasible, ref.result.feasible)
        np.testing.assert_allclose(fast.u, ref.u, atol=1e-9, rtol=1e-9)
        assert ref.result.n_rows.min() > 0


def test_grid_kernels_keep_each_env_s_cells_apart():
    """The grid kernels visit robots in the grid's order and reuse a cell's column ranges for the
    robots after it (``column_ranges``); three envs whose grids have the same cells but other robots
    in them (each a permutation of one lattice, jittered apart) filter as numpy does, and the
    closest approach between samples and the liveness rule's turn agree too."""
    from cbf_marl import liveness
    from cbf_marl.engine import Sensed
    from cbf_marl.scenarios import CustomScenario

    rng = np.random.default_rng(11)
    idx = np.arange(150)
    lattice = np.stack([(idx % 15) * 0.1, (idx // 15) * 0.1], axis=-1)
    p = np.stack([lattice[rng.permutation(150)] + rng.uniform(-0.005, 0.005, (150, 2)) for _ in range(3)])
    v = -0.5 * (p - p.mean(axis=1, keepdims=True)) + rng.normal(0, 0.2, p.shape)
    cbf = make_scenario("paper_2d", gamma=5.0).cbf
    scenario = CustomScenario(positions=tuple(map(tuple, p[0])), velocities=tuple(map(tuple, v[0])), cbf=cbf)
    engine = RendezvousEngine(scenario, 3)
    engine.reset([0, 1, 2], positions=p, velocities=v)
    u_nom = rng.normal(0, 1, p.shape)
    shields = [CBFShield("asymmetric", cbf, compute=b, neighbors=0.25) for b in ("numpy", "numba")]
    ref, fast = (shield(engine.sense(), u_nom) for shield in shields)
    np.testing.assert_array_equal(fast.result.n_rows, ref.result.n_rows)
    np.testing.assert_allclose(fast.u, ref.u, atol=1e-9, rtol=1e-9)
    q = p + v * 0.025 + u_nom * 0.025**2 / 2
    np.testing.assert_allclose(
        backends.resolve("numba").nearest_held(p, v, u_nom, q, mass=cbf.mass, dt=0.025),
        backends.resolve("numpy").nearest_held(p, v, u_nom, q, mass=cbf.mass, dt=0.025), rtol=1e-12,
    )  # fmt: skip
    sensed = Sensed(p, rng.normal(0, 0.03, p.shape), None, None, p + rng.normal(0, 3, p.shape))
    turns = []
    for compute in ("numba", "numpy"):
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(liveness, "DENSE_MAX", 100 if compute == "numba" else 10**9)
            turns.append(liveness.reference("roundabout", sensed, u_nom, cbf, 0.3, compute))
    np.testing.assert_allclose(turns[0], turns[1], rtol=0, atol=1e-12)
    assert np.abs(turns[1] - u_nom).max() > 0.1


def test_the_liveness_kernel_turns_some_robots_of_each_env_as_numpy(monkeypatch):
    """The compiled liveness turn visits the robots it acts on (the slow ones away from their
    goal, a random half of each of three envs here) in the grid's order, not theirs: each gets
    its own turn, the dense numpy rule's."""
    from cbf_marl import liveness
    from cbf_marl.engine import Sensed

    rng = np.random.default_rng(4)
    p = rng.uniform(0.0, 1.5, (3, 200, 2))
    u_nom = rng.normal(0, 1, p.shape)
    fast = rng.random((3, 200, 1)) < 0.5  # these move where they head: the rule leaves them
    v = np.where(fast, u_nom / np.linalg.norm(u_nom, axis=-1, keepdims=True), rng.normal(0.0, 0.01, p.shape))
    sensed = Sensed(p, v, None, None, p + rng.normal(0, 3, p.shape))
    cbf = make_scenario("paper_2d", gamma=5.0).cbf
    turns = []
    for compute, dense_max in (("numba", 100), ("numpy", 10**9)):
        monkeypatch.setattr(liveness, "DENSE_MAX", dense_max)
        turns.append(liveness.reference("roundabout", sensed, u_nom, cbf, 0.2, compute))
    np.testing.assert_allclose(turns[0], turns[1], rtol=0, atol=1e-12)
    turned = np.abs(turns[1] - u_nom).sum(axis=-1) > 1e-6
    assert turned.sum() > 100 and not turned[fast[..., 0]].any()  # many robots turned, none of the fast ones


def test_compute_numpy_runs_no_compiled_code(monkeypatch):
    """compute="numpy" is the reference: not one kernel, on every path that accepts it."""
    from cbf_marl import qp, rendezvous_v0
    from cbf_marl.experiments import run_episodes
    from cbf_marl.wrappers import SafetyFilter

    def no_kernels(*args, **kwargs):
        raise AssertionError("compiled code ran under compute='numpy'")

    monkeypatch.setattr(_compiled, "kernels", no_kernels)
    monkeypatch.setattr(_compiled, "pick", no_kernels)
    scenario = make_scenario("paper_2d", gamma=5.0)
    batch = run_episodes(scenario, "symmetric", seeds=[0, 1], steps=150, compute="numpy", neighbors=0.5)
    assert batch.no_solution_steps.sum() > 0  # the fallback path ran too
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_1d", compute="numpy"), "symmetric", compute="numpy")
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.zeros(2) for a in env.agents})
    assert env.stats.no_solution_steps[0, 1] > 0
    p, v = np.random.default_rng(0).normal(size=(2, 4, 5, 2))
    rows = cbf.constraints(p, v, scheme="asymmetric", params=scenario.cbf, compute="numpy")
    qp.solve(np.zeros((4, 5, 2)), rows, compute="numpy")
    cbf.nearest_distance(p, compute="numpy")
    cbf.centralized_margin(p, v, v, scenario.cbf, compute="numpy")
    from cbf_marl.experiments import paper
    from cbf_marl.experiments.executors import RunOptions
    from cbf_marl.experiments.paper_setup import ReproduceConfig

    paper._warm_up(ReproduceConfig.quick(run=RunOptions(compute="numpy")))  # nothing to compile, nor to ask the cache


def test_compute_numba_without_numba_names_the_extra(monkeypatch):
    from cbf_marl.errors import MissingDependencyError

    monkeypatch.setattr(_compiled, "HAVE_NUMBA", False)
    params = make_scenario("paper_2d").cbf
    with pytest.raises(MissingDependencyError, match=r'pip install "cbf-marl\[fast\]"'):
        CBFShield("asymmetric", params, compute="numba")
    assert isinstance(MissingDependencyError("x", extra="fast"), ImportError)
    assert CBFShield("asymmetric", params, compute="auto").compute == "numpy"  # auto falls back, and says so
    with pytest.raises(UnknownNameError, match="compute must be one of 'auto', 'numpy', 'numba', 'torch'; got 'gpu'"):
        CBFShield("asymmetric", params, compute="gpu")


def test_public_math_api_compiled_equals_numpy():
    from cbf_marl import qp

    rng = np.random.default_rng(3)
    params = make_scenario("paper_2d", gamma=5.0).cbf
    p = rng.uniform(-0.4, 0.4, (64, 12, 2))
    v = rng.normal(0, 1.0, (64, 12, 2))
    u = rng.normal(0, 3, (64, 12, 2))
    rows = {c: cbf.constraints(p, v, scheme="symmetric", params=params, compute=c) for c in ("numpy", "numba")}
    np.testing.assert_array_equal(rows["numba"].mask, rows["numpy"].mask)
    np.testing.assert_allclose(rows["numba"].a, rows["numpy"].a, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(rows["numba"].b, rows["numpy"].b, rtol=1e-12, atol=1e-12)
    ref = qp.solve(u, rows["numpy"], compute="numpy")
    fast = qp.solve(u, rows["numba"], compute="numba")
    assert (~ref.feasible).sum() > 10  # congested: no-solution robots, least violation and relax ran
    np.testing.assert_array_equal(fast.feasible, ref.feasible)
    np.testing.assert_allclose(fast.u, ref.u, atol=1e-9)
    np.testing.assert_allclose(fast.max_violation, ref.max_violation, atol=1e-12)
    np.testing.assert_array_equal(fast.n_active, ref.n_active)
    with pytest.raises(UnsafeStateError, match="coincide"):
        cbf.constraints(np.zeros((3, 2)), np.zeros((3, 2)), scheme="asymmetric", params=params, compute="numba")


@pytest.mark.parametrize("scheme", ["symmetric", "asymmetric", "need_share"])
def test_rows_from_what_robots_sense_compiled_equal_numpy(scheme):
    """``cbf.rows`` (the composed path's rows, from noisy sensed relative states, a subset layout
    and coincident pairs fixed) on the chosen back end: numba's ``sensed_rows`` kernel gives the
    numpy rows to round-off, for both the continuous-time and the sampled-data frame."""
    rng = np.random.default_rng(5)
    for params in (make_scenario("paper_2d", gamma=5.0).cbf, make_scenario("paper_2d").cbf.replace(dt=0.025)):
        p_rel = rng.normal(0, 0.3, (7, 9, 11, 2))
        p_rel[0, 2, 4] = 0.0  # a coincident pair
        v_rel = rng.normal(0, 1.0, (7, 9, 11, 2))
        v_self = rng.normal(0, 1.0, (7, 9, 2))
        mask = rng.random((7, 9, 11)) < 0.8
        mask[0, 2, 4] = True
        rows = {
            c: cbf.rows(p_rel, v_rel, v_self, mask, scheme=scheme, params=params, on_coincident="fixed",
                        self_index=np.arange(9), compute=c)
            for c in ("numpy", "numba")
        }  # fmt: skip
        np.testing.assert_array_equal(rows["numba"].mask, rows["numpy"].mask)
        np.testing.assert_allclose(rows["numba"].a, rows["numpy"].a, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(rows["numba"].b, rows["numpy"].b, rtol=1e-11, atol=1e-11)
        assert np.all(rows["numba"].b[~mask] == 0.0) and np.all(rows["numba"].a[~mask] == 0.0)


@pytest.mark.parametrize("n_agents", [30, 200])
def test_grid_statistics_equal_the_dense_reference(n_agents):
    """The nearest distance (exact through a grid, with a full scan for isolated robots) and the
    centralized margin over the pairs within a sensing radius, against numpy's all-pairs values."""
    rng = np.random.default_rng(n_agents)
    params = make_scenario("paper_2d", gamma=5.0).cbf
    side = int(np.ceil(np.sqrt(n_agents)))
    idx = np.arange(n_agents)
    p = np.stack([(idx % side) * 0.1, (idx // side) * 0.1], -1)[None] + rng.uniform(-0.03, 0.03, (3, n_agents, 2))
    p[1, :5] *= 10.0  # a few isolated robots: their nearest lies outside the grid's 3 x 3 cells
    v, u = rng.normal(0, 0.5, (3, n_agents, 2)), rng.normal(0, 2, (3, n_agents, 2))
    np.testing.assert_array_equal(cbf.nearest_distance(p, compute="numba"), pairwise_distance(p).min(axis=-1))
    for radius in (0.15, 0.3):
        ref = cbf.centralized_margin(p, v, u, params, compute="numpy", radius=radius)
        dense = cbf.centralized_condition(p, v, u, params)
        assert np.all(ref >= dense.min(axis=(-2, -1)))  # a subset of the pairs
        np.testing.assert_allclose(cbf.centralized_margin(p, v, u, params, compute="numba", radius=radius), ref)


@pytest.mark.parametrize(
    "scheme, radius, n_agents, slots, noise",
    [("symmetric", None, 20, None, 0.0), ("symmetric", 0.3, 20, None, 0.0), ("asymmetric", None, 20, None, 0.0),
     ("symmetric", None, 100, None, 0.0), ("symmetric", 0.3, 100, None, 0.0), ("asymmetric", 0.3, 100, 2, 0.0),
     ("asymmetric", None, 100, None, 0.002)],
)  # fmt: skip
def test_shield_kernel_margin_equals_the_reference(scheme, radius, n_agents, slots, noise, monkeypatch):
    """The fused kernel's (10) per env (computed with the inputs, in the shield's parallel
    region: blocks of whole envs, an env a block above 64 robots without a sensing radius; on the
    grid, 64 robots and more with a radius, a second pass over the pair terms each robot kept, and
    from scratch for robots with more pairs than slots: ``slots=2`` makes most of them so) equals
    the numpy reference on the true state, also in envs whose inputs the fallback replaced after
    the kernel (symmetric: no-solution robots), and with sensing noise at N = 100 (an env a block:
    the noisy rows' terms are not the true state's, so (10) is computed apart, once the env is done)."""
    from cbf_marl.backends import numba as numba_backend

    if slots is not None:
        monkeypatch.setattr(numba_backend, "NEAR_SLOTS", slots)
    sc = make_scenario(
        "paper_2d" if n_agents <= 20 else "antipodal_swap", gamma=5.0, n_agents=n_agents, position_noise=noise
    )
    n_envs = 8 if n_agents <= 20 else 12 if noise else 3  # 12: enough work for the kernel's parallel loop
    engine = RendezvousEngine(sc, n_envs, compute="numba")
    shielded = ShieldedEngine(engine, CBFShield(scheme, sc.cbf, compute="numba", neighbors=radius))
    shielded.reset(list(range(n_envs)))
    fallback_envs = 0
    for _ in range(150 if n_agents <= 20 else 40 if noise else 100):  # antipodal_swap's crowd meets at about step 80
        p, v = engine.positions, engine.velocities
        shielded.step(sc.nominal_input(p, v))
        out = shielded.last
        assert out.centralized_margin is not None
        ref = cbf.centralized_margin(p, v, out.u, sc.cbf, compute="numpy", radius=radius)
        np.testing.assert_array_equal(out.centralized_margin, ref)
        fallback_envs += int(out.fallback_used.any(axis=-1).sum())
    if scheme == "symmetric":
        assert fallback_envs > 0


@pytest.mark.parametrize(
    "scenario, kwargs",
    [("paper_1d", {}), ("paper_2d", {}), ("robot_experiment", {}), ("antipodal_swap", {}), ("random_goals", {}),
     ("antipodal_swap", {"n_agents": 70}), ("random_goals", {"n_agents": 70})],
)  # fmt: skip
def test_compiled_engine_step_equals_numpy(scenario, kwargs):
    """The compiled pass of a step (dynamics, goal distance, success, and below 64 robots the
    nearest distance, collisions and rewards; 70 robots: a grid for the nearest distance)
    gives the numpy path's results bit for bit."""
    sc = make_scenario(scenario, **kwargs)
    rng = np.random.default_rng(1)
    engines = {c: RendezvousEngine(sc, 3, compute=c) for c in ("numpy", "numba")}
    for engine in engines.values():
        engine.reset([4, 5, 6])
    for _ in range(40):
        u = rng.normal(size=(3, sc.n_agents, 2))
        ref, fast = (engines[c].step(u) for c in ("numpy", "numba"))
        for name, a, b in zip(ref._fields, ref, fast, strict=True):
            np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg=name)
        np.testing.assert_array_equal(engines["numba"].positions, engines["numpy"].positions)
        np.testing.assert_array_equal(engines["numba"].velocities, engines["numpy"].velocities)


@pytest.mark.parametrize("weight", [1e6, 1.0])
def test_compiled_relax_equals_numpy_bit_for_bit(weight):
    """The relax fallback's damped Newton: the numpy path (vectorized over robots, rows in
    order) and the kernel (robot by robot) run the same formulas, so the same bits; and the
    answer is the minimiser (the gradient of F vanishes)."""
    rng = np.random.default_rng(11)
    n_robots, n_rows = 4000, 12
    angle = rng.uniform(0, 2 * np.pi, (n_robots, n_rows))
    a_hat = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    b_hat = rng.normal(-0.5, 1.0, (n_robots, n_rows))  # mostly empty polygons
    mask = rng.random((n_robots, n_rows)) < 0.8
    u0 = rng.normal(0.0, 3.0, (n_robots, 2))
    numpy_u = backends.resolve("numpy").relax(u0, a_hat, b_hat, mask, weight)
    numba_u = backends.resolve("numba").relax(u0, a_hat, b_hat, mask, weight)
    np.testing.assert_array_equal(numba_u, numpy_u)
    excess = np.where(mask, np.maximum(np.einsum("rmk,rk->rm", a_hat, numba_u) - b_hat, 0.0), 0.0)
    grad = 2 * (numba_u - u0) + 2 * weight * np.einsum("rm,rmk->rk", excess, a_hat)
    moved = excess.any(axis=-1)
    assert moved.sum() > 1000
    assert np.all(np.linalg.norm(grad, axis=-1) <= 1e-6 * (1 + np.linalg.norm(numba_u - u0, axis=-1)))


def test_compiled_held_closest_equals_numpy():
    """The collision count's closest approaches between the samples, compiled and numpy, on a
    crowded symmetric run (pairs closing fast, many below r_s)."""
    scenario = make_scenario("paper_2d", n_agents=12, gamma=5.0)
    engine = RendezvousEngine(scenario, 4, compute="numpy")
    shielded = ShieldedEngine(engine, CBFShield("none", scenario.cbf, compute="numpy"))
    shielded.reset([0, 1, 2, 3])
    checked = 0
    for _ in range(150):
        before = engine.positions, engine.velocities
        u = 4.0 * scenario.nominal_input(engine.positions, engine.velocities, engine.goals)
        shielded.step(u)
        env_idx, robot_idx = np.nonzero(np.ones((4, 12), dtype=bool))
        limit = 3.0 * scenario.cbf.r_s
        args = (*before, u, env_idx, robot_idx)
        numpy_out = backends.resolve("numpy").held_closest(*args, limit=limit, mass=scenario.cbf.mass, dt=scenario.dt)
        numba_out = backends.resolve("numba").held_closest(*args, limit=limit, mass=scenario.cbf.mass, dt=scenario.dt)
        np.testing.assert_allclose(numba_out, numpy_out, rtol=1e-14, atol=0)
        np.testing.assert_array_equal(np.isinf(numba_out), np.isinf(numpy_out))
        checked += int(np.isfinite(numpy_out).sum())
    assert checked > 100


def _squeezed(speed: float):
    """Three robots on a line, the outer two closing on the middle one at ``speed``: under the
    symmetric scheme the middle robot's two rows are antiparallel, its polygon a strip that is
    empty once ``speed`` is large enough, by a least violation that grows with it."""
    from cbf_marl.scenarios import CustomScenario

    scenario = CustomScenario(
        positions=((-0.2, 0.0), (0.0, 0.0), (0.2, 0.0)),
        velocities=((speed, 0.0), (0.0, 0.0), (-speed, 0.0)),
        cbf=make_scenario("paper_2d", gamma=1.0).cbf,
    )
    engine = RendezvousEngine(scenario, 1)
    engine.reset([0])
    return scenario, engine.sense()


@pytest.mark.parametrize("target", [5e-7, 1e-3])
@pytest.mark.parametrize("fallback", ["relax", "nominal", "brake"])
def test_kernel_solves_the_empty_polygons_as_qp_solve(monkeypatch, target, fallback):
    """The robots the fused step finds empty are solved in the shield kernel (``solve_empty``), not by
    rows rebuilt in numpy: least violation, verdict, input and margin as the numpy reference, on
    a polygon empty by less than ``tol`` (the relaxed projection: a solution) and by more (the
    fallback). The closing speed giving a least violation of ``target`` is found by bisection."""
    u_nom = np.array([[[0.0, 0.0], [0.3, 0.1], [0.0, 0.0]]])

    def least(speed):
        scenario, sensed = _squeezed(speed)
        return CBFShield("symmetric", scenario.cbf, compute="numpy")(sensed, u_nom).result.max_violation[0, 1]

    low, high = 0.0, 5.0
    assert least(low) == 0.0 and least(high) > target
    for _ in range(80):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if least(mid) < target else (low, mid)
    scenario, sensed = _squeezed(high)
    ref = CBFShield("symmetric", scenario.cbf, compute="numpy", on_infeasible=fallback)(sensed, u_nom)
    original = CBFShield._rows

    def dense_only(self, sensed, env_idx=None, robot_idx=None):
        assert env_idx is None, "rows rebuilt in numpy for the robots the kernel left"
        return original(self, sensed)

    monkeypatch.setattr(CBFShield, "_rows", dense_only)
    fast = CBFShield("symmetric", scenario.cbf, compute="numba", on_infeasible=fallback)(sensed, u_nom)
    assert ref.result.max_violation[0, 1] == pytest.approx(target, rel=1e-6)
    np.testing.assert_array_equal(fast.result.feasible, ref.result.feasible)
    assert bool(ref.result.feasible[0, 1]) == (target <= 1e-6)
    np.testing.assert_allclose(fast.result.max_violation, ref.result.max_violation, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(fast.u, ref.u, atol=1e-9)
    np.testing.assert_allclose(fast.margin, ref.margin, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(fast.result.n_active, ref.result.n_active)
    assert fast.result.n_fallback == ref.result.n_fallback == int(target > 1e-6)
    assert fast.result.fallback == ref.result.fallback
    if target > 1e-6 and fallback == "nominal":
        np.testing.assert_array_equal(fast.u[0, 1], u_nom[0, 1])
    if target > 1e-6 and fallback == "brake":  # Theorem 2's input, from the robot's own velocity
        np.testing.assert_array_equal(fast.u[0, 1], -scenario.cbf.brake_gain * sensed.velocities[0, 1])
    if target <= 1e-6:  # the input breaks its rows by no more than the least violation and round-off
        assert -fast.margin[0, 1] <= 1.01 * target * (2 * scenario.cbf.t_gain / scenario.cbf.mass) + 1e-12


def test_compiled_before_reads_the_kernel_cache():
    """The warm-up's hint: a kernel that has run is in numba's cache, a name that is no kernel is not."""
    from cbf_marl.experiments.runner import run_episodes

    run_episodes(make_scenario("paper_2d"), "asymmetric", seeds=[0], steps=1)
    assert _compiled.compiled_before("shield") and _compiled.compiled_before("advance")
    assert not _compiled.compiled_before("no_such_kernel")


def test_kernel_generates_the_least_violation_of_many_rows_as_numpy():
    """Robots with more than ENUMERATE_MAX_ROWS rows and no solution: the shield kernel's
    constraint generation (``rows_least_violation_generated``) gives the numpy path's verdicts,
    least violations and inputs, and leaves only robots the generation does not settle (HiGHS's)
    to ``qp.solve``."""
    from cbf_marl._formulas import ENUMERATE_MAX_ROWS

    sc = make_scenario("antipodal_swap", n_agents=60)
    engine = RendezvousEngine(sc, 2)
    engine.reset([0, 1])
    shields = [CBFShield("symmetric", sc.cbf, compute=b) for b in ("numpy", "numba")]
    left: list[int] = []
    original = CBFShield._rows

    def counted(self, sensed, env_idx=None, robot_idx=None, *args, **kwargs):
        if env_idx is not None:
            left.append(env_idx.size)
        return original(self, sensed, env_idx, robot_idx, *args, **kwargs)

    CBFShield._rows = counted  # type: ignore[method-assign]
    many = 0
    try:
        for _ in range(70):
            u_nom = sc.nominal_input(engine.positions, engine.velocities, engine.goals)
            ref, fast = (shield(engine.sense(), u_nom) for shield in shields)
            np.testing.assert_array_equal(fast.result.feasible, ref.result.feasible)
            np.testing.assert_allclose(fast.result.max_violation, ref.result.max_violation, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(fast.u, ref.u, atol=1e-8, rtol=1e-8)
            many += int((~ref.result.feasible & (ref.result.n_rows > ENUMERATE_MAX_ROWS)).sum())
            engine.step(ref.u)
    finally:
        CBFShield._rows = original  # type: ignore[method-assign]
    assert many > 50  # robots of 59 rows without a solution
    assert sum(left) < 0.1 * many  # most settled in the kernel


def test_helpers_without_reference_counting_never_allocate():
    """The helpers compiled without numba's reference counting (:data:`_compiled.HELPERS_WITHOUT_NRT`)
    are the ones that neither allocate nor call, through any chain, a helper marked ``@allocates``;
    an allocating helper left unmarked would fail to compile, so none is."""
    import ast
    import inspect

    from cbf_marl import _kernel_source, schemes

    loops = inspect.getsource(_kernel_source).split(_compiled._MARKER, 1)[1]
    functions = [node for node in ast.parse(loops).body if isinstance(node, ast.FunctionDef)]
    kernels = set(_compiled.kernel_names(loops))
    counted = _compiled._counted(functions, set(_compiled.marked_names(loops, "allocates")))
    allocating = {"empty", "zeros", "ones", "full", "empty_like", "zeros_like", "argsort", "sort", "array", "copy"}
    text = _compiled._module_source(schemes.all_schemes())
    assert "solve_empty" in counted and "rows_least_violation_generated" in counted  # the chain: caller counted too
    for function in functions:
        if function.name in kernels:
            continue
        lean = f"{function.name} = numba.njit(cache=True, error_model='numpy', _nrt=False)({function.name})"
        if function.name in counted:
            assert lean not in text
            continue
        calls = {
            node.func.attr
            for node in ast.walk(function)
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
        }
        assert not calls & allocating, f"{function.name} allocates ({calls & allocating}): mark it @allocates"
        assert (lean in text) == _compiled.HELPERS_WITHOUT_NRT, function.name


def test_least_violation_of_a_robot_pushed_from_one_side_first_needs_no_lp(monkeypatch):
    """60 rows whose 30 of smallest ``b`` all face one way: the generation's start is unbounded
    twice, its working set doubles to 48 rows (past the enumeration's 40, within
    :data:`~cbf_marl._formulas.LEAST_WORKING_MAX_ROWS`) and is enumerated, on both back ends to
    the bit, at HiGHS's value (computed apart), with HiGHS never called by either."""
    from cbf_marl._formulas import ENUMERATE_MAX_ROWS, LEAST_WORKING_MAX_ROWS
    from cbf_marl.backends import numba as numba_backend
    from cbf_marl.backends import numpy as numpy_backend

    rng = np.random.default_rng(11)
    n_robots, half = 40, 30
    angle = np.concatenate(
        [rng.uniform(-0.5, 0.5, (n_robots, half)), np.pi + rng.uniform(-0.5, 0.5, (n_robots, half))], 1
    )
    a = np.stack([np.cos(angle), np.sin(angle)], -1)
    b = np.concatenate([rng.uniform(-1.0, -0.9, (n_robots, half)), rng.uniform(-0.5, -0.4, (n_robots, half))], 1)
    mask = np.ones(b.shape, dtype=bool)
    assert ENUMERATE_MAX_ROWS < 48 <= LEAST_WORKING_MAX_ROWS  # the third working set: 12 -> 24 -> 48 rows
    lp = numpy_backend.least_violation_lp(a, b, mask)

    def no_lp(*args):
        raise AssertionError("HiGHS called")

    monkeypatch.setattr(numpy_backend, "least_violation_lp", no_lp)
    monkeypatch.setattr(numba_backend, "least_violation_lp", no_lp)
    ref = backends.resolve("numpy").least_violation(a, b, mask)
    fast = backends.resolve("numba").least_violation(a, b, mask)
    assert np.array_equal(fast, ref)
    np.testing.assert_allclose(ref, lp, rtol=1e-9, atol=1e-12)
    assert np.all(ref > 0.1)  # squeezed from both sides: no input keeps every row


def test_column_ranges_stepped_on_in_the_grid_s_order_equal_the_binary_searches():
    """``column_ranges`` steps each bound on from the last cell's when robots come in the grid's
    order, and searches afresh otherwise (a new env, an earlier cell): every robot's three column
    ranges are ``cell_range``'s binary searches either way, over clustered and empty cells."""
    from cbf_marl._kernel_source import cell_range, column_ranges

    rng = np.random.default_rng(3)
    positions = np.concatenate([rng.normal(0.0, 0.3, (2, 150, 2)), rng.uniform(-2.0, 2.0, (2, 50, 2))], axis=1)
    order, sorted_keys, cells, n_y = _compiled.grid(positions, 0.2)
    shuffled = rng.permutation(2 * 200)
    for visit in (np.arange(2 * 200), shuffled):  # the grid's order, then none
        last = (np.int64(-1), np.int64(0), np.int64(0))
        ranges = np.empty(6, dtype=np.int64)
        for slot in visit:
            e, i = divmod(int(slot), 200)
            i = int(order[e, i]) if visit is not shuffled else i
            last = column_ranges(sorted_keys, cells, n_y, e, i, last, ranges)
            expected = [bound for q in range(3) for bound in cell_range(sorted_keys, cells, n_y, e, i, q)]
            np.testing.assert_array_equal(ranges, expected)


def test_stable_rank_is_the_inverse_of_a_stable_argsort():
    """The constraint generation's start (``stable_rank``, counted in the kernel instead of a
    merge sort): each row's place in the stable order of its ``b``, ties by row, with infinite
    bounds, as ``np.argsort(kind="stable")`` gives it; only the first ``m`` values count."""
    from cbf_marl._kernel_source import stable_rank

    rng = np.random.default_rng(5)
    for m in (1, 2, 41, 97):
        values = rng.choice([-np.inf, -1.0, 0.0, 0.0, 0.5, 2.0, np.inf], size=m + 3)
        values[:m] += np.where(rng.random(m) < 0.5, 0.0, rng.normal(size=m))  # ties and distinct values
        rank = np.full(m + 3, -1, dtype=np.int64)
        stable_rank(values, m, rank)
        expected = np.empty(m, dtype=np.int64)
        expected[np.argsort(values[:m], kind="stable")] = np.arange(m)
        np.testing.assert_array_equal(rank[:m], expected)
        assert np.all(rank[m:] == -1)


def _int_literal(value) -> bool:
    """Whether ``value`` (an AST node) is an int constant such as ``0`` or ``-1``."""
    import ast

    if isinstance(value, ast.UnaryOp):
        value = value.operand
    return isinstance(value, ast.Constant) and type(value.value) is int


def test_no_helper_is_compiled_twice_for_a_literal_count():
    """numba types a call with the argument's type as it stands when it first reaches it: a
    count that starts as ``m = 0`` is ``Literal[int](0)`` then, so each helper it is passed to is
    compiled once for the literal and again for int64 (measured: 15 helpers, 8 of them the
    centralized QP's, about 8 s of the first run's compiling CPU). Counts passed to helpers start
    as ``np.int64(0)``; this scans the kernels' source for one that does not."""
    import ast
    import inspect

    from cbf_marl import _kernel_source

    source = inspect.getsource(_kernel_source).split(_compiled._MARKER, 1)[1]
    helpers = {node.name for node in ast.parse(source).body if isinstance(node, ast.FunctionDef)}
    found = []
    for function in (node for node in ast.parse(source).body if isinstance(node, ast.FunctionDef)):
        literal = {
            target.id
            for node in ast.walk(function)
            if isinstance(node, ast.Assign) and _int_literal(node.value)
            for target in node.targets
            if isinstance(target, ast.Name)
        }
        for node in ast.walk(function):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in helpers:
                passed = {arg.id for arg in node.args if isinstance(arg, ast.Name)} & literal
                found += [f"{function.name}: {node.func.id}(... {name} ...)" for name in sorted(passed)]
    assert not found, found
