"""The shield on torch tensors: the same formulas as numpy (re-bound, not re-typed), the
``compute="torch"`` back end against the numpy reference, and the differentiable safety layer's
gradients against finite differences and ``torch.autograd.gradcheck``."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cbf_marl import _formulas, cbf, qp, schemes  # noqa: E402
from cbf_marl import torch as ct  # noqa: E402
from cbf_marl.backends.numpy import NumpyBackend, project_enumerate  # noqa: E402
from cbf_marl.engine import RendezvousEngine  # noqa: E402
from cbf_marl.errors import InvalidArgumentError  # noqa: E402
from cbf_marl.params import CBFParams  # noqa: E402
from cbf_marl.scenarios import make_scenario  # noqa: E402
from cbf_marl.shield import CBFShield  # noqa: E402
from cbf_marl.sources import InputLimit, Obstacles  # noqa: E402
from tests.test_sampled import random_sampled_safe_state  # noqa: E402

PARAMS = CBFParams(2.0, 0.1, 0.3, dt=0.05)


def test_the_tensor_formulas_are_the_library_formulas():
    """Every formula and scheme runs on tensors with its own code object: one definition."""
    assert ct.F.frame.__code__ is _formulas.frame.__code__
    assert ct.F.pair_condition.__code__ is _formulas.pair_condition.__code__
    for spec in schemes.all_schemes():
        assert ct.rhs(spec.name).__code__ is spec.rhs.__code__


@pytest.mark.parametrize("scheme", ["symmetric", "asymmetric", "need_share"])
@pytest.mark.parametrize("extra", [{}, {"u_max": 5.0}, {"neighbors": 0.3}])
def test_compute_torch_shield_equals_numpy(scheme, extra):
    """Reference episodes (paper_2d gamma 5, four envs, 80 steps) through compute="torch" and
    compute="numpy" on one trajectory: the same feasibility, inputs to 1e-10."""
    sc = make_scenario("paper_2d", gamma=5.0)
    engine = RendezvousEngine(sc, 4)
    engine.reset(list(range(4)))
    shields = [CBFShield(scheme, sc.cbf.replace(dt=sc.dt), compute=c, **extra) for c in ("numpy", "torch")]
    infeasible = 0
    for _ in range(80):
        u_nom = sc.nominal_input(engine.positions, engine.velocities)
        ref, got = (shield(engine.sense(), u_nom) for shield in shields)
        np.testing.assert_array_equal(got.result.feasible, ref.result.feasible)
        np.testing.assert_allclose(got.u, ref.u, atol=1e-10, rtol=1e-10)
        np.testing.assert_allclose(got.margin, ref.margin, atol=1e-9, rtol=1e-9)
        infeasible += int((~ref.result.feasible).sum())
        engine.step(ref.u)
    if scheme == "symmetric" and not extra:
        assert infeasible > 0  # the no-solution path ran too


def test_sensed_rows_on_torch_equal_numpy():
    rng = np.random.default_rng(5)
    for params in (make_scenario("paper_2d", gamma=5.0).cbf, PARAMS):
        p_rel, v_rel = rng.normal(0, 0.3, (7, 9, 11, 2)), rng.normal(0, 1.0, (7, 9, 11, 2))
        v_self, mask = rng.normal(0, 1.0, (7, 9, 2)), rng.random((7, 9, 11)) < 0.8
        for scheme in ("symmetric", "speed_ratio", "asymmetric", "need_share"):
            ref = cbf.rows(p_rel, v_rel, v_self, mask, scheme=scheme, params=params, compute="numpy")
            got = cbf.rows(p_rel, v_rel, v_self, mask, scheme=scheme, params=params, compute="torch")
            np.testing.assert_allclose(got.a, ref.a, rtol=1e-14, atol=1e-14)
            np.testing.assert_allclose(got.b, ref.b, rtol=1e-12, atol=1e-12)


OBSTACLES = Obstacles(circles=[(0.5, 0.5, 0.1), (-0.3, 0.2, 0.2)], segments=[(0, -1, 1, -1), (-1, 0, -1, 1)],
                      box=(-2, -2, 2, 2), r_o=0.05)  # fmt: skip


def test_obstacle_rows_on_torch_equal_numpy():
    """Discs, segments and a box, in continuous time and for the hold: the numpy rows, bit for bit
    or to round-off."""
    rng = np.random.default_rng(8)
    p, v = rng.uniform(-1.5, 1.5, (3, 7, 2)), rng.normal(0, 1, (3, 7, 2))
    for params in (CBFParams(2.0, 0.1, 0.3), PARAMS):
        ref = NumpyBackend().obstacle_rows(p, v, OBSTACLES.circles, OBSTACLES.segments, OBSTACLES.box, params, 0.05)
        got = ct.obstacle_rows(torch.as_tensor(p), torch.as_tensor(v), OBSTACLES.circles, OBSTACLES.segments,
                               OBSTACLES.box, params, 0.05)  # fmt: skip
        for r, g in zip(ref, got, strict=True):
            np.testing.assert_allclose(g.numpy(), r, rtol=1e-14, atol=1e-14)


def test_compute_torch_with_obstacles_equals_numpy():
    sc = make_scenario("doorway")
    engine = RendezvousEngine(sc, 3)
    engine.reset(list(range(3)))
    shields = [CBFShield("asymmetric", sc.cbf.replace(dt=sc.dt), compute=c, sources=[sc.obstacles])
               for c in ("numpy", "torch")]  # fmt: skip
    for _ in range(40):
        u_nom = sc.nominal_input(engine.positions, engine.velocities)
        ref, got = (shield(engine.sense(), u_nom) for shield in shields)
        np.testing.assert_allclose(got.u, ref.u, atol=1e-10, rtol=1e-10)
        engine.step(ref.u)


def test_projection_on_torch_equals_the_reference_enumeration():
    """Random polygons, some empty: the same found flags, the same projections."""
    rng = np.random.default_rng(7)
    angles = rng.uniform(0, 2 * np.pi, (400, 6))
    a = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    b = rng.normal(0.2, 1.0, (400, 6))
    mask = rng.random((400, 6)) < 0.85
    u0 = rng.normal(0, 2.0, (400, 2))
    ref_u, ref_found, _ = NumpyBackend(projection=project_enumerate).project(u0, a, b, mask, 1.0)
    u, found = ct.project(*(torch.as_tensor(x) for x in (u0, a, b, mask)))
    np.testing.assert_array_equal(found.numpy(), ref_found)
    assert 0 < ref_found.sum() < 400
    np.testing.assert_allclose(u.numpy()[ref_found], ref_u[ref_found], atol=1e-10)


def states(rng, count, n=3, slow=False):
    """``count`` random states of ``n`` robots in the sampled-data safe set, and nominal inputs."""
    drawn = [random_sampled_safe_state(rng, n, PARAMS.r_s, PARAMS.t_c) for _ in range(count)]
    p = np.stack([x[0] for x in drawn])
    v = np.stack([x[1] for x in drawn]) * (rng.choice([0.3, 1.0], (count, 1, 1)) if slow else 1.0)
    u = rng.normal(0, 10, (count, n, 2))
    return [torch.tensor(x, requires_grad=True) for x in (p, v, u)]


@pytest.mark.parametrize("limit", [None, InputLimit(8.0)], ids=["no_limit", "u_max_8"])
def test_gradcheck_passes_on_a_thousand_random_states(limit):
    """torch.autograd.gradcheck (fast mode: random directions) on 1,000 random states in 20
    batches, covering interior, edge and vertex solutions and (with the limit) fallbacks."""
    layer = ct.SafetyLayer(PARAMS, limit=limit)
    rng = np.random.default_rng(1)
    seen = np.zeros(3, dtype=int)
    fallbacks = 0
    for _ in range(20):
        p, v, u = states(rng, 50, slow=True)
        out = layer.solve(p, v, u)
        gap = (out.a * out.u.detach()[..., None, :]).sum(-1) - out.b
        active = ((gap.abs() <= 1e-9 * (1 + out.b.abs())) & out.mask).sum(-1)
        seen += np.bincount(np.minimum(active.flatten().numpy(), 2), minlength=3)
        fallbacks += int((~out.feasible).sum())
        assert torch.autograd.gradcheck(layer, (p, v, u), eps=1e-7, atol=1e-5, rtol=1e-4, fast_mode=True)
    assert (seen > 50).all()  # no row, one row and two rows active, each many times
    assert (fallbacks > 0) == (limit is not None)


def test_full_gradcheck_on_states_with_two_active_rows_and_fallbacks():
    """The whole Jacobian (not random directions) on states that include vertices and fallbacks."""
    layer = ct.SafetyLayer(PARAMS, limit=InputLimit(8.0))
    rng = np.random.default_rng(2)
    for _ in range(15):
        p, v, u = states(rng, 1, slow=True)
        assert torch.autograd.gradcheck(layer, (p, v, u), eps=1e-7, atol=1e-5, rtol=1e-4)


def test_gradcheck_with_obstacle_rows():
    layer = ct.SafetyLayer(PARAMS, obstacles=Obstacles(circles=[(0.0, 0.0, 0.05)], box=(-3, -3, 3, 3), r_o=0.1))
    rng = np.random.default_rng(9)
    p, v, u = states(rng, 50, slow=True)
    with torch.no_grad():
        p += torch.tensor([2.0, 0.0], dtype=torch.float64) * (p[..., :1] >= 0)  # off the disc at the origin
    assert torch.autograd.gradcheck(layer, (p, v, u), eps=1e-7, atol=1e-5, rtol=1e-4, fast_mode=True)


def test_the_gradient_is_the_projection_on_its_active_set():
    """One robot squeezed by a neighbour: with one active row the Jacobian in u_nominal is the
    tangent projector I - a a^T; at a vertex it is 0; at a robot without a solution (brake
    fallback) it is 0, and the input's Jacobian in the velocity is -brake_gain I."""
    p = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [-0.5, 0.0]]], dtype=torch.float64)
    v = torch.zeros_like(p)
    layer = ct.SafetyLayer(PARAMS)
    u_one = torch.tensor([[[20.0, 3.0], [0.0, 0.0], [0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    out = layer.solve(p, v, u_one)
    jac = torch.autograd.functional.jacobian(lambda u: layer(p, v, u)[0, 0], u_one)[:, 0, 0, :]
    a = out.a[0, 0, 1]  # robot 0's row toward robot 1, the active one
    assert abs(float(a @ out.u[0, 0].detach() - out.b[0, 0, 1])) < 1e-9
    np.testing.assert_allclose(jac.numpy(), (torch.eye(2, dtype=torch.float64) - torch.outer(a, a)).numpy(), atol=1e-9)

    box = ct.SafetyLayer(PARAMS, limit=InputLimit(box=(1.0, 1.0)), speed_limit=False)
    u_vertex = torch.tensor([[[5.0, 5.0], [0.0, 0.0], [0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    np.testing.assert_allclose(box(p, v, u_vertex)[0, 0].detach().numpy(), [1.0, 1.0], atol=1e-12)
    jac = torch.autograd.functional.jacobian(lambda u: box(p, v, u)[0, 0], u_vertex)
    assert torch.all(jac == 0)

    v_fast = torch.tensor([[[3.0, 0.0], [-3.0, 0.0], [0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    p_close = torch.tensor([[[0.0, 0.0], [0.31, 0.0], [-2.0, 0.0]]], dtype=torch.float64)
    sym = ct.SafetyLayer(PARAMS, "symmetric")
    out = sym.solve(p_close, v_fast, u_vertex)
    if not bool(out.feasible[0, 0]):
        jac_v = torch.autograd.functional.jacobian(lambda vv: sym(p_close, vv, u_vertex)[0, 0], v_fast)[:, 0, 0, :]
        np.testing.assert_allclose(jac_v.numpy(), -PARAMS.brake_gain * np.eye(2), atol=1e-9)
        jac_u = torch.autograd.functional.jacobian(lambda uu: sym(p_close, v_fast, uu)[0, 0], u_vertex)
        assert torch.all(jac_u == 0)
    else:  # pragma: no cover - the state is built to be infeasible under the symmetric split
        pytest.fail("the squeezed robot should have no solution under the symmetric split")


def test_the_layer_filters_as_the_numpy_path():
    rng = np.random.default_rng(3)
    p, v, u = states(rng, 30, n=5)
    layer = ct.SafetyLayer(PARAMS)
    got = layer(p, v, u).detach().numpy()
    rows = cbf.constraints(p.detach().numpy(), v.detach().numpy(), scheme="asymmetric", params=PARAMS)
    ref = qp.solve(u.detach().numpy(), rows, compute="numpy")
    assert ref.feasible.all()
    np.testing.assert_allclose(got, ref.u, atol=1e-10)


def test_float32_agrees_with_float64_to_its_tolerance():
    rng = np.random.default_rng(4)
    p, v, u = (x.detach() for x in states(rng, 40, n=5))
    double = ct.filter_inputs(p, v, u, PARAMS).u
    single = ct.filter_inputs(p.float(), v.float(), u.float(), PARAMS).u
    assert single.dtype == torch.float32
    assert ((single.double() - double).abs() <= 1e-4 * (1.0 + double.abs())).all()  # the stated tolerance


def test_bad_tensors_get_one_clear_error():
    p = torch.zeros(1, 3, 2, dtype=torch.float64)
    with pytest.raises(InvalidArgumentError, match="one device and dtype"):
        ct.filter_inputs(p, p.float(), p, PARAMS)
    with pytest.raises(InvalidArgumentError, match=r"\(\.\.\., N, 2\)"):
        ct.filter_inputs(p, p, torch.zeros(1, 3, 3, dtype=torch.float64), PARAMS)
    with pytest.raises(InvalidArgumentError, match="on_infeasible"):
        ct.SafetyLayer(PARAMS, on_infeasible="relax")
