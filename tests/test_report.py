"""One record, three views: the nested and flat PettingZoo infos and the SB3 VecEnv's agree key by key."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbf_marl import qp, rendezvous_v0
from cbf_marl.policies import PDPolicy
from cbf_marl.report import FIELDS, NO_FALLBACK, STATUS_NAMES, ShieldReport
from cbf_marl.scenarios import make_scenario
from cbf_marl.wrappers import SafetyFilter

SCENARIO = {"scenario": "paper_2d", "gamma": 5.0}


def _same(nested_value, flat_value, name: str) -> bool:
    """Whether a nested value and a flat one say the same (the flat view encodes names as codes)."""
    if name == "status":
        return nested_value == STATUS_NAMES[flat_value]
    if name == "fallback":
        return nested_value == (None if flat_value == NO_FALLBACK else qp.FALLBACKS[flat_value])
    if nested_value is None:
        return math.isnan(flat_value)
    return nested_value == flat_value


def _filters():
    kwargs = {"scheme": "symmetric", "cost_every": 3}
    nested = SafetyFilter(rendezvous_v0.parallel_env(**SCENARIO), infos="nested", **kwargs)
    flat = SafetyFilter(rendezvous_v0.parallel_env(**SCENARIO), infos="flat", **kwargs)
    return nested, flat


def test_nested_and_flat_infos_are_one_record():
    nested, flat = _filters()
    infos_n = nested.reset(seed=1)[1]
    obs, infos_f = flat.reset(seed=1)
    seen = set()
    policy = PDPolicy.from_env(flat)
    for step in range(150):
        for agent in nested.possible_agents:
            record, numbers = infos_n[agent]["cbf"], infos_f[agent]
            assert set(record) == set(FIELDS) and {k for k in numbers if k.startswith("cbf_")} == {
                f"cbf_{n}" for n in FIELDS
            }
            for name in FIELDS:
                assert _same(record[name], numbers[f"cbf_{name}"], name), (step, agent, name)
            seen |= {name for name in FIELDS if record[name] not in (None, False, 0, 0.0)}
        actions = {a: policy(obs[a]) for a in flat.agents}
        infos_n = nested.step(actions)[4]
        obs, _, _, _, infos_f = flat.step(actions)
    # the episode reached the interesting values: no-solution, a fallback, a cost measurement
    assert {"fallback", "first_no_solution_time", "cost_ratio", "max_violation"} <= seen


def test_vec_env_infos_are_the_flat_view():
    pytest.importorskip("stable_baselines3")
    from cbf_marl.train.vec_env import RendezvousVecEnv

    scenario = make_scenario("paper_2d", gamma=5.0)
    venv = RendezvousVecEnv(scenario, 1, scheme="symmetric", action_bound=5.0, cost_every=3)
    _, flat = _filters()
    policy = PDPolicy.from_env(flat)
    venv.seed(1)
    venv_obs = venv.reset()
    obs, _ = flat.reset(seed=1)
    for _ in range(120):
        actions = np.stack([policy(obs[a]) for a in flat.agents])
        np.testing.assert_array_equal(venv_obs, np.stack([obs[a] for a in flat.agents]))
        venv_obs, _, _, slots = venv.step(actions)
        obs, _, _, _, infos = flat.step(dict(zip(flat.agents, actions, strict=True)))
        for slot, agent in zip(slots, flat.agents, strict=True):
            for name in FIELDS:
                a, b = slot[f"cbf_{name}"], infos[agent][f"cbf_{name}"]
                assert a == b or (math.isnan(a) and math.isnan(b)), name
            assert slot["collision"] == infos[agent]["collision"]


def test_reset_report_is_a_robot_with_nothing_to_do():
    report = ShieldReport.at_reset(np.array([[0.5, -0.1]]))
    first, second = report.nested(0)
    assert first["feasible"] and first["n_rows"] == 0 and first["status"] == "optimal" and first["fallback"] is None
    assert first["in_safe_set"] and not second["in_safe_set"] and second["min_h"] == -0.1
    assert report.flat(0)[0]["cbf_cost_ratio"] != report.flat(0)[0]["cbf_cost_ratio"]  # NaN


def test_the_report_says_the_limit_in_force_and_each_scaled_fallback():
    """``u_limit`` is the limit every robot keeps (inf without one, one value per robot with a
    team's limits) at reset and every step; ``clipped`` marks exactly the robots whose fallback
    input was scaled onto it (the stats count the same)."""
    plain = SafetyFilter(rendezvous_v0.parallel_env(**SCENARIO))
    assert all(info["cbf"]["u_limit"] == math.inf for info in plain.reset(seed=0)[1].values())
    limits = np.linspace(0.8, 1.2, 20)
    env = SafetyFilter(rendezvous_v0.parallel_env(**SCENARIO), "symmetric", u_max=limits, speed_limit=False,
                       on_infeasible="brake")  # fmt: skip
    _, infos = env.reset(seed=1)
    assert [infos[a]["cbf"]["u_limit"] for a in env.possible_agents] == limits.tolist()
    flagged = 0
    policy = PDPolicy.from_env(env)
    obs = env.reset(seed=1)[0]
    while env.agents:
        obs, _, _, _, infos = env.step({a: policy(obs[a]) for a in env.agents})
        clipped = [infos[a]["cbf"]["clipped"] for a in env.possible_agents]
        used = env.unwrapped.last_output.clipped
        assert clipped == ([False] * 20 if used is None else used[0].tolist())
        flagged += sum(clipped)
    assert flagged == env.stats.clipped_count[0] > 0
