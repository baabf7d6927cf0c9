"""The compute back-end protocol: resolve, and a whole shielded episode through a third back end."""

from __future__ import annotations

import collections
import copy
import pickle

import numpy as np
import pytest

from cbf_marl import backends, rendezvous_v0
from cbf_marl.backends import Backend
from cbf_marl.backends.numpy import NumpyBackend
from cbf_marl.errors import InvalidArgumentError, UnknownNameError
from cbf_marl.policies import PDPolicy
from cbf_marl.wrappers import SafetyFilter

METHODS = (
    "dense_rows",
    "sensed_rows",
    "project",
    "least_violation",
    "shield_step",
    "nearest_distance",
    "nearest_held",
    "held_closest",
    "centralized_margin",
    "centralized_qp",
    "relax",
    "k_nearest",
    "liveness_turn",
    "warm_start",
    "obstacle_rows",
    "obstacle_held",
    "obstacle_held_nearest",
    "advance",
)


class CountingBackend:
    """A throwaway third back end: the numpy back end's arithmetic, counting every call.

    It is what a new back end (torch, say) looks like from the library's side: a class with the
    protocol's methods, passed as ``compute=``; nothing else in the library knows about it."""

    name = "counting"

    def __init__(self) -> None:
        self.inner = NumpyBackend()
        self.calls: collections.Counter[str] = collections.Counter()

    def __getattr__(self, method: str):
        if method not in METHODS:
            raise AttributeError(method)

        def counted(*args, **kwargs):
            self.calls[method] += 1
            return getattr(self.inner, method)(*args, **kwargs)

        return counted


def test_the_protocol_lists_what_a_step_needs():
    for method in METHODS:
        assert callable(getattr(Backend, method))
    assert isinstance(CountingBackend(), Backend)
    assert isinstance(backends.resolve("numpy"), Backend)


def test_resolve_names_and_objects():
    assert backends.resolve("numpy").name == "numpy"
    assert backends.resolve("numpy") is backends.resolve("numpy")  # made once
    mine = CountingBackend()
    assert backends.resolve(mine) is mine
    with pytest.raises(UnknownNameError, match="compute must be one of 'auto', 'numpy', 'numba', 'torch'; got 'jax'"):
        backends.resolve("jax")
    with pytest.raises(InvalidArgumentError, match="compute must be one of .* or a Backend, got int"):
        backends.resolve(3)


def _episode(compute, steps: int = 120):
    """A symmetric (so no-solution steps happen) paper_2d episode; rewards, states and reports."""
    base = rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0, compute=compute)
    env = SafetyFilter(base, scheme="symmetric", compute=compute)
    policy = PDPolicy.from_env(env)
    obs, _ = env.reset(seed=3)
    total, reports = 0.0, []
    for _ in range(steps):
        obs, rewards, _, _, infos = env.step({a: policy(obs[a]) for a in env.agents})
        total += sum(rewards.values())
        reports.append([infos[a]["cbf"]["correction"] for a in env.agents])
    engine = env.unwrapped.engine
    return total, np.array(reports), engine.positions.copy(), env.stats.no_solution_steps.sum()


def test_a_whole_shielded_episode_runs_through_a_third_back_end():
    counting = CountingBackend()
    got = _episode(counting)
    ref = _episode("numpy")
    assert got[0] == ref[0]  # the same arithmetic, bit for bit
    np.testing.assert_array_equal(got[1], ref[1])
    np.testing.assert_array_equal(got[2], ref[2])
    assert got[3] == ref[3] > 0  # the no-solution path ran too
    # every step asked the back end for its fused step (none: rows, then project), (10),
    # the physics and the observation's neighbours; the empty polygons for their least violation
    for method in ("shield_step", "project", "centralized_margin", "advance", "k_nearest", "least_violation"):
        assert counting.calls[method] >= 1, method
    assert counting.calls["advance"] == 120


def test_a_back_end_object_travels_with_a_copy_of_the_env():
    env = SafetyFilter(rendezvous_v0.parallel_env(compute=CountingBackend()), scheme="asymmetric")
    for twin in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        assert twin.unwrapped.engine.backend.name == "counting"
