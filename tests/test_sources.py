"""Constraint sources: a throwaway state source through the whole shielded path, on both back ends."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl import backends
from cbf_marl.engine import RendezvousEngine
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine
from cbf_marl.sources import InputLimit, SharedSource, SpeedLimit, StateSource, own_rows

COMPUTES = [c for c in ("numpy", "numba") if c in backends.available()]


class HalfPlane(StateSource):
    """A throwaway source (the recipe of docs/architecture.md): every robot keeps ``e . p <= c``,
    as an ECBF of relative degree one in ``u``: ``h = c - e.p - T_c e.v``,
    ``dh/dt = -e.v - (T_c / m) e.u >= -gamma h``, so ``(T_c / m) e . u <= -e.v + gamma h``, with the
    rows' input gain ``t_gain`` in place of ``T_c`` (as the pair rows under a hold). Theorem 2's brake
    input ``-brake_gain v`` keeps it whenever ``e.p <= c``: ``a . u = -(1 + gamma T_c) e.v``."""

    name = "half_plane"
    n_rows = 1

    def __init__(self, e, c):
        self.e, self.c = np.asarray(e, dtype=np.float64), float(c)

    def rows(self, positions, velocities, params):
        along_p = positions @ self.e
        along_v = velocities @ self.e
        h = self.c - along_p - params.t_c * along_v
        a = np.broadcast_to((params.t_gain / params.mass) * self.e, (*positions.shape[:-1], 1, 2))
        return a, (-along_v + params.gamma * h)[..., None], None


def _episode(compute, sources, steps=120, scheme="asymmetric", shift=0.0, **shield):
    """``paper_2d`` (gamma 5) in 3 envs, its circle moved ``shift`` m along x (the goal stays at the origin)."""
    scenario = make_scenario("paper_2d", gamma=5.0)
    engine = RendezvousEngine(scenario, 3, compute=compute)
    shielded = ShieldedEngine(engine, CBFShield(scheme, scenario.cbf, compute=compute, sources=sources, **shield))
    shielded.reset([0, 1, 2])
    if shift:
        shielded.reset([0, 1, 2], positions=engine.positions + np.array([shift, 0.0]), velocities=engine.velocities)
    record = []
    for _ in range(steps):
        before = (engine.positions.copy(), engine.velocities.copy())
        _, out = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        record.append((before, out))
    return scenario, engine, record


@pytest.mark.parametrize("compute", COMPUTES)
def test_a_half_plane_every_robot_keeps(compute):
    """The rows of a new source are kept at every step by every robot whose QP has a solution
    (checked against the source's own rows, recomputed here), and the robots stay on their side
    of the plane (the barrier's invariance), together with their pair rows."""
    wall = HalfPlane((1.0, 0.0), -0.05)  # the swarm starts left of it; its goal, the origin, is beyond it
    scenario, engine, record = _episode(compute, [wall], shift=-1.2)
    kept = 0
    for (positions, velocities), out in record:
        a, b, _ = wall.rows(positions, velocities, scenario.cbf)
        slack = b[..., 0] - np.einsum("bnk,bnk->bn", a[..., 0, :], out.u)
        feasible = out.result.feasible
        assert np.all(slack[feasible] >= -1e-6 * np.linalg.norm(a[..., 0, :], axis=-1)[feasible])
        kept += int(feasible.sum())
        assert np.all(out.result.n_rows == 20)  # 19 pair rows and the wall's
    assert kept == 120 * 3 * 20  # the asymmetric scheme and one plane: always a solution here
    assert engine.positions[..., 0].max() <= -0.05  # nobody crossed
    assert engine.positions[..., 0].max() > -0.06  # and the wall held them: the PD alone goes on to 0


@pytest.mark.skipif("numba" not in backends.available(), reason="needs numba")
@pytest.mark.parametrize("fallback", ["relax", "brake", "nominal"])
def test_a_new_source_runs_the_same_on_numpy_and_numba(fallback):
    """The episode through a throwaway source on the numpy path (rows composed, ``qp.solve``) and
    through the fused kernel (the source's rows appended in it): the same verdicts, row counts
    and, to round-off, inputs; with the symmetric scheme, so robots without a solution occur."""
    wall = HalfPlane((0.0, 1.0), 0.02)
    runs = {c: _episode(c, [wall], steps=80, scheme="symmetric", on_infeasible=fallback)[2] for c in ("numpy", "numba")}
    no_solution = 0
    for (_, ref), (_, fast) in zip(runs["numpy"], runs["numba"], strict=True):
        np.testing.assert_array_equal(fast.result.feasible, ref.result.feasible)
        np.testing.assert_array_equal(fast.result.n_rows, ref.result.n_rows)
        np.testing.assert_allclose(fast.u, ref.u, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(fast.margin, ref.margin, rtol=1e-7, atol=1e-9)
        assert fast.result.n_fallback == ref.result.n_fallback
        no_solution += ref.result.n_fallback
    assert no_solution > 0


@pytest.mark.parametrize("compute", COMPUTES)
def test_u_max_is_the_input_limit_source(compute):
    """``u_max=`` is ``sources=[SpeedLimit(limit), limit]`` with ``limit = InputLimit(u_max)``
    (``speed_limit=False``: the limit alone): the same inputs, bit for bit."""
    alone = _episode(compute, None, steps=30, u_max=0.7, speed_limit=False)[2]
    by_source = _episode(compute, [InputLimit(0.7)], steps=30)[2]
    limit = InputLimit(2.0)
    with_speed = _episode(compute, None, steps=30, u_max=2.0)[2]
    by_sources = _episode(compute, [SpeedLimit(limit), limit], steps=30)[2]
    for pairs, bound in (((alone, by_source)), 0.7), ((with_speed, by_sources), 2.0):
        for (_, one), (_, other) in zip(*pairs, strict=True):
            np.testing.assert_array_equal(one.u, other.u)
            assert np.all(np.linalg.norm(one.u, axis=-1) <= bound + 1e-12)


class Broken(StateSource):
    name = "broken"
    n_rows = 2

    def __init__(self, what):
        self.what = what

    def rows(self, positions, velocities, params):
        shape = positions.shape[:-1]
        a = np.ones((*shape, 2, 2))
        b = np.ones((*shape, 2))
        if self.what == "shape":
            return a[..., :1, :], b, None
        if self.what == "nan":
            b[0, 1, 1] = np.nan
        if self.what == "zero":
            a[0, 0, 0] = 0.0
        return a, b, None


@pytest.mark.parametrize(
    ("what", "message"),
    [
        ("shape", r"source 'broken': a must have shape \(1, 20, 2, 2\), got \(1, 20, 1, 2\)"),
        ("nan", r"source 'broken': row \(0, 1, 1\) .* b = nan; expected a finite nonzero normal and a finite b"),
        ("zero", r"source 'broken': row \(0, 0, 0\) \(env, robot, row\) has a = \[0.0, 0.0\]"),
    ],
)
def test_a_bad_source_is_one_clear_error(what, message):
    scenario = make_scenario("paper_2d")
    engine = RendezvousEngine(scenario, 1)
    engine.reset([0])
    with pytest.raises(InvalidArgumentError, match=message):
        own_rows((Broken(what),), engine.positions, engine.velocities, scenario.cbf)
    shielded = ShieldedEngine(engine, CBFShield("asymmetric", scenario.cbf, sources=[Broken(what)]))
    with pytest.raises(InvalidArgumentError, match="source 'broken'"):
        shielded.step(np.zeros((1, 20, 2)))


def test_what_is_not_a_source_is_refused():
    params = make_scenario("paper_2d").cbf
    with pytest.raises(InvalidArgumentError, match=r"sources\[1\] must be a cbf_marl.sources.StateSource"):
        CBFShield("asymmetric", params, sources=[InputLimit(1.0), "half_plane"])
    with pytest.raises(InvalidArgumentError, match="n_rows must be an integer >= 1"):
        CBFShield("asymmetric", params, sources=[type("NoRows", (StateSource,), {"name": "no_rows"})()])
    with pytest.raises(InvalidArgumentError, match="sides must be an integer >= 3"):
        InputLimit(1.0, sides=2)
    assert issubclass(InputLimit, SharedSource)


def test_a_source_travels_with_every_copy_of_the_filter():
    """The sources are part of the shield's configuration: a deep copy and a pickled copy of the
    filtered env keep the wall's row and keep their robots behind it."""
    import copy
    import pickle

    from cbf_marl import rendezvous_v0
    from cbf_marl.policies import PDPolicy
    from cbf_marl.wrappers import SafetyFilter

    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0), sources=[HalfPlane((1.0, 0.0), 1.2)])
    goals = {"goals": np.tile([1.5, 0.0], (20, 1))}  # behind the wall
    for twin in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        pd = PDPolicy.from_env(twin)
        obs, _ = twin.reset(seed=0, options=goals)
        rightmost = -np.inf
        while twin.agents:
            obs, _, _, _, infos = twin.step({a: pd(obs[a]) for a in twin.agents})
            rightmost = max(rightmost, twin.unwrapped.engine.positions[0, :, 0].max())
        assert infos["robot_0"]["cbf"]["n_rows"] == 20
        assert 1.19 < rightmost <= 1.2  # pressed against the wall, never through it


def test_the_centralized_qp_keeps_a_state_source_too():
    """``scheme="centralized"`` takes the state sources' rows into its one QP per env (through
    qpsolvers): the wall holds there as under the decentralized schemes."""
    wall = HalfPlane((1.0, 0.0), -0.05)
    _, engine, record = _episode("auto", [wall], steps=80, scheme="centralized", shift=-1.2)
    assert all(out.result.feasible.all() for _, out in record)
    assert engine.positions[..., 0].max() <= -0.05 + 1e-9
    assert engine.positions[..., 0].max() > -0.07
