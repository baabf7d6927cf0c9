"""The scheme registry: one function per scheme, accepted everywhere, never a wrong kernel."""

import inspect

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import _compiled, _formulas, cbf, rendezvous_v0, schemes
from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import UnknownNameError
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, filter_schemes
from cbf_marl.wrappers import SafetyFilter

needs_numba = pytest.mark.skipif(not _compiled.HAVE_NUMBA, reason="numba is not installed")


@pytest.fixture
def half_gamma():
    """A fourth scheme, added the documented way: one registered function, nothing else."""

    @schemes.register("test_half_gamma", equation="(37) with w1 = 1, w2 = 1/2", summary="test only")
    def half(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s):
        vrn = nx * vx + ny * vy
        return vrn + bend + 0.5 * gamma * (d + t_c * vrn - r_s)

    yield "test_half_gamma"
    del schemes._REGISTRY["test_half_gamma"]  # the registry only grows in real use


def random_state(seed=0, n_envs=3, n_agents=7):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n_envs, n_agents, 2))
    v = rng.normal(0, 0.5, (n_envs, n_agents, 2))
    return p, v


@pytest.mark.parametrize("compute", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_a_registered_scheme_is_accepted_everywhere(half_gamma, compute):
    params = make_scenario("paper_2d", gamma=2.0).cbf
    p, v = random_state()
    rows = cbf.constraints(p, v, scheme=half_gamma, params=params, compute=compute)
    p_rel, v_rel = cbf.relative_states(p, v)
    off = rows.mask
    # independent: (37) with w1 = 1 and w2 = 1/2, from the pair terms (13) and (8)
    expected = cbf.lf_h(p_rel[off], v_rel[off], params) + 0.5 * params.gamma * cbf.h(p_rel[off], v_rel[off], params)
    np.testing.assert_allclose(rows.b[off], expected, rtol=1e-12, atol=1e-12)
    assert half_gamma in filter_schemes()
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d"), scheme=half_gamma, compute=compute)
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert infos["robot_0"]["cbf"]["n_rows"] == 19


@needs_numba
def test_a_registered_scheme_compiles_from_its_own_source(half_gamma):
    scenario = make_scenario("paper_2d", gamma=5.0)
    engine = RendezvousEngine(scenario, 4)
    engine.reset([0, 1, 2, 3])
    crowd = CBFShield("asymmetric", scenario.cbf)
    for _ in range(200):  # PD toward the goal until the robots crowd it
        engine.step(crowd(engine.sense(), scenario.nominal_input(engine.positions, engine.velocities)).u)
    u_nom = scenario.nominal_input(engine.positions, engine.velocities) * 5.0
    ref, fast = (CBFShield(half_gamma, scenario.cbf, compute=c)(engine.sense(), u_nom) for c in ("numpy", "numba"))
    assert CBFShield(half_gamma, scenario.cbf, compute="numba").fused
    np.testing.assert_array_equal(ref.result.feasible, fast.result.feasible)
    np.testing.assert_allclose(fast.u, ref.u, atol=1e-12, rtol=1e-12)
    asymmetric = CBFShield("asymmetric", scenario.cbf, compute="numba")(engine.sense(), u_nom)
    assert np.abs(asymmetric.u - fast.u).max() > 1e-3  # its own rows, not another scheme's


@needs_numba
def test_the_compiled_module_is_the_formulas_source():
    module = _compiled.kernels()
    with open(module.__file__) as handle:
        text = handle.read()
    for function in (_formulas.curvature, _formulas.pair_condition, _formulas.triple_support):
        assert inspect.getsource(function) in text
    for scheme in schemes.all_schemes():
        assert f"def scheme_{scheme.code}(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s):" in text
    # a code no scheme has gives NaN rows, never another scheme's
    assert np.isnan(module.scheme_rhs(len(schemes.names()), 1.0, 1.0, 0.0, 0.1, 0.2, 0.3, 0.4, 0.0, 0.025, 1.0, 0.08))


def test_the_built_in_schemes_and_unknown_names():
    assert schemes.names()[:3] == ("symmetric", "speed_ratio", "asymmetric") == cbf.SCHEMES[:3]
    assert [s.code for s in schemes.all_schemes()] == list(range(len(schemes.names())))
    params = make_scenario("paper_2d").cbf
    p, v = random_state()
    for call in (
        lambda: schemes.get("fair"),
        lambda: cbf.constraints(p, v, scheme="fair", params=params),
        lambda: CBFShield("fair", params),
        lambda: CBFShield("none", params, measure_scheme="fair"),
    ):
        with pytest.raises(
            UnknownNameError, match="scheme must be one of .*'symmetric', 'speed_ratio', 'asymmetric'.*; got 'fair'"
        ):
            call()
    with pytest.raises(UnknownNameError, match="already registered"):
        schemes.register("symmetric", equation="", summary="")(lambda *args: 0.0)


@pytest.mark.parametrize("name", ["symmetric", "speed_ratio", "asymmetric"])
def test_scheme_functions_broadcast_like_scalars(name):
    """The one definition runs on floats (as compiled) and on arrays (numpy) with equal results."""
    rng = np.random.default_rng(2)
    args = rng.normal(size=(8, 50))
    args[0] = np.abs(args[0]) + 0.1  # d > 0
    args[7] = np.abs(args[7])  # the curvature term bend >= 0
    norm = np.hypot(args[1], args[2])
    args[1], args[2] = args[1] / norm, args[2] / norm
    args[5:7, :5] = 0.0  # robot i at rest
    args[3:5, :5] = 0.0  # and robot j too: speed_ratio's 0/0 case
    rhs = schemes.get(name).rhs
    vector = rhs(*args, 0.025, 2.0, 0.08)
    scalar = [rhs(*(float(x) for x in args[:, k]), 0.025, 2.0, 0.08) for k in range(50)]
    np.testing.assert_array_equal(vector, scalar)
    assert np.all(np.isfinite(vector))


READINGS = {  # scheme: (w2_ij from the speeds of i and j, the pair's weight sum, the 0/0 value)
    "speed_ratio": (lambda si, sj: sj / (si + sj), 1.0, 0.5),
    "speed_ratio_sum2": (lambda si, sj: 2 * sj / (si + sj), 2.0, 1.0),
    "speed_ratio_own": (lambda si, sj: si / (si + sj), 1.0, 0.5),
    "speed_ratio_own_sum2": (lambda si, sj: 2 * si / (si + sj), 2.0, 1.0),
}


@pytest.mark.parametrize("name", list(READINGS))
@pytest.mark.parametrize("compute", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_speed_ratio_readings_against_their_formula(name, compute):
    weight, pair_sum, at_rest = READINGS[name]
    params = make_scenario("paper_2d", gamma=2.0).cbf
    p, v = random_state(seed=5, n_envs=4, n_agents=6)
    v[0, :2] = 0.0  # robots 0 and 1 of env 0 at rest: the 0/0 case
    rows = cbf.constraints(p, v, scheme=name, params=params, compute=compute)
    p_rel, v_rel = cbf.relative_states(p, v)
    off = rows.mask
    speed = np.linalg.norm(v, axis=-1)
    si = np.broadcast_to(speed[..., :, None], off.shape)[off]
    sj = np.broadcast_to(speed[..., None, :], off.shape)[off]
    with np.errstate(invalid="ignore", divide="ignore"):
        w2 = np.where(si + sj > 0, weight(si, sj), at_rest)
    drift, barrier = cbf.lf_h(p_rel[off], v_rel[off], params), cbf.h(p_rel[off], v_rel[off], params)
    np.testing.assert_allclose(rows.b[off], drift + w2 * params.gamma * barrier, rtol=1e-12, atol=1e-12)
    # the pair-sum property: b_ij + b_ji = 2 Lf_h + (w2_ij + w2_ji) gamma h, with the weights adding to pair_sum
    both = rows.b + np.swapaxes(rows.b, -1, -2)
    lf, hh = cbf.lf_h(p_rel[off], v_rel[off], params), cbf.h(p_rel[off], v_rel[off], params)
    np.testing.assert_allclose((both[off] - 2 * lf) / (params.gamma * hh), pair_sum, rtol=1e-9)
    assert rows.b[0, 0, 1] == pytest.approx(drift[0] + at_rest * params.gamma * barrier[0])  # at rest


def test_speed_ratio_sum2_is_speed_ratio_at_twice_gamma():
    p, v = random_state(seed=6)
    one = cbf.constraints(p, v, scheme="speed_ratio_sum2", params=make_scenario("paper_2d", gamma=1.5).cbf)
    two = cbf.constraints(p, v, scheme="speed_ratio", params=make_scenario("paper_2d", gamma=3.0).cbf)
    np.testing.assert_allclose(one.b, two.b, rtol=1e-12, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(need_i=st.floats(0, 10), need_j=st.floats(0, 10), total=st.floats(0, 10), nudge=st.floats(-1e-9, 1e-9))
def test_need_split_parts_add_up_are_non_negative_and_continuous(need_i, need_j, total, nudge):
    from cbf_marl._formulas import need_split

    mine, theirs = need_split(need_i, need_j, total), need_split(need_j, need_i, total)
    assert mine + theirs == pytest.approx(total, rel=1e-12, abs=1e-12)
    assert mine >= -1e-12 and theirs >= -1e-12
    if need_i + need_j <= total:  # both needs fit: each gets its need and half the rest
        assert mine == pytest.approx(need_i + (total - need_i - need_j) / 2, abs=1e-12)
    # continuous across the two cases (a nudge of the total moves a part by about the nudge)
    assert abs(need_split(need_i, need_j, total + abs(nudge)) - mine) <= 2 * abs(nudge) + 1e-12


def test_need_share_is_asymmetric_at_rest_and_gives_a_follower_the_leaders_slack():
    params = make_scenario("antipodal_swap").cbf
    p = np.array([[0.0, 0.0], [0.24, 0.0]])
    at_rest = np.zeros((2, 2))
    rows = {s: cbf.constraints(p, at_rest, scheme=s, params=params) for s in ("asymmetric", "need_share")}
    np.testing.assert_allclose(rows["need_share"].b, rows["asymmetric"].b, rtol=1e-12)
    platoon = np.array([[0.1, 0.0], [0.1, 0.0]])  # robot 0 follows robot 1 at the same speed
    follow = {s: cbf.constraints(p, platoon, scheme=s, params=params) for s in ("asymmetric", "need_share")}
    # the follower may keep its speed (zero input) under need_share; under (42) it must brake
    assert follow["need_share"].b[0, 1] >= 0.0 > follow["asymmetric"].b[0, 1]
    slack = params.gamma * (0.24 - params.r_s)  # S = T_c cross^2 / d^3 + gamma (d - r_s), and cross = 0
    brake = 2 * (1 + params.gamma * params.t_c)
    expected = -brake * 0.1 + (brake * 0.1 + (2 * slack - brake * 0.1) / 2)  # its need and half the rest
    assert follow["need_share"].b[0, 1] == pytest.approx(expected, rel=1e-12)
