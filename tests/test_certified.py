"""The report's ``certified``: Theorem 2's certificate (the brake input satisfies every row of the
robot) held this step. It holds at every step where the theorem says it must, it implies a
solution, both back ends agree on it, and it turns False where a condition of the theorem is left."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl import rendezvous_v0
from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params
from cbf_marl.wrappers import SafetyFilter


def _episode(scenario, scheme, compute="auto", steps=None, **options):
    params = sampled_params(scenario.cbf, scenario.dt, True)
    engine = RendezvousEngine(scenario, 4, compute=compute)
    shielded = ShieldedEngine(engine, CBFShield(scheme, params, compute=compute, **options))
    shielded.reset([10, 11, 12, 13])
    certified, feasible = [], []
    for _ in range(steps or scenario.max_cycles):
        _, out = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        certified.append(out.certified.copy())
        feasible.append(out.result.feasible.copy())
    return np.array(certified), np.array(feasible)


@pytest.mark.parametrize("scheme", ["asymmetric", "need_share"])
@pytest.mark.parametrize("name", ["paper_2d", "antipodal_swap"])
def test_the_certificate_holds_at_every_step_of_a_brake_certified_split(scheme, name):
    """Theorem 2-D: from a safe start without noise the set is invariant and the brake input
    satisfies every row at every step."""
    scenario = make_scenario(name, gamma=5.0, **({} if name == "paper_2d" else {"n_agents": 8}))
    certified, feasible = _episode(scenario, scheme, steps=150)
    assert certified.all() and feasible.all()


def test_no_certificate_where_there_is_no_solution_and_the_back_ends_agree():
    """The symmetric split (17) is not brake-certified: in paper_2d at gamma 5 it loses its
    solution, and certified is False on those robot-steps (certified implies feasible); the
    compiled kernel and the composed numpy path give the same certificate."""
    scenario = make_scenario("paper_2d", gamma=5.0)
    compiled, feasible = _episode(scenario, "symmetric", compute="numba", steps=120)
    reference, _ = _episode(scenario, "symmetric", compute="numpy", steps=120)
    assert (~feasible).any()
    assert not (compiled & ~feasible).any()
    np.testing.assert_array_equal(compiled, reference)


def test_undeclared_noise_leaves_the_certificate():
    scenario = make_scenario("paper_2d", gamma=5.0, position_noise=0.002)
    certified, _ = _episode(scenario, "asymmetric", steps=200)
    assert not certified.all()


def test_a_speed_beyond_the_speed_set_leaves_the_certificate():
    """With u_max but without the speed rows, robots get faster than the brake input can stop
    within the limit: the limit's rows reject the brake input there."""
    scenario = make_scenario("paper_2d", gamma=5.0)
    certified, _ = _episode(scenario, "asymmetric", steps=100, u_max=1.0, speed_limit=False)
    assert not certified.all()
    with_rows, _ = _episode(scenario, "asymmetric", steps=100, u_max=1.0)
    assert with_rows.all()


def test_the_env_reports_it_in_every_view():
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0), scheme="symmetric")
    flat = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0), scheme="symmetric", infos="flat")
    _, infos = env.reset(seed=1)
    _, flat_infos = flat.reset(seed=1)
    assert all(info["cbf"]["certified"] is True for info in infos.values())  # a safe start
    seen = []
    for _ in range(120):
        actions = {a: np.zeros(2) for a in env.agents}
        _, _, _, _, infos = env.step(actions)
        _, _, _, _, flat_infos = flat.step(actions)
        for agent in env.agents:
            assert infos[agent]["cbf"]["certified"] == bool(flat_infos[agent]["cbf_certified"])
            assert infos[agent]["cbf"]["feasible"] or not infos[agent]["cbf"]["certified"]
            seen.append(infos[agent]["cbf"]["certified"])
    assert all(isinstance(value, bool) for value in seen)
