"""Bounded sensing noise: the scenario's ``noise="bounded"`` draws, and the filter told of the bound
(``noise_bound``) building its rows for the grown distance of :func:`cbf_marl.shield.noise_margin`."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl.engine import bounded_noise
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.params import CBFParams
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import CBFShield, noise_margin


def test_bounded_noise_stays_in_its_disc_and_fills_it_uniformly():
    rng = np.random.default_rng(0)
    draw = bounded_noise(rng, 0.3, (200, 200, 2))
    size = np.linalg.norm(draw, axis=-1)
    assert size.max() <= 0.3
    assert abs((size < 0.15).mean() - 0.25) < 0.01  # a quarter of a disc's area lies within half its radius
    line = bounded_noise(rng, 0.3, (40000, 1))
    assert np.abs(line).max() <= 0.3 and abs(line.mean()) < 0.01


def test_the_engine_draws_bounded_noise_within_the_bound():
    from cbf_marl.engine import RendezvousEngine

    scenario = make_scenario("paper_2d", position_noise=0.01, velocity_noise=0.02, noise="bounded")
    engine = RendezvousEngine(scenario, 4)
    engine.reset([0, 1, 2, 3])
    sensed = engine.sense()
    assert np.linalg.norm(sensed.p_noise, axis=-1).max() <= 0.01
    assert np.linalg.norm(sensed.v_noise, axis=-1).max() <= 0.02
    assert np.linalg.norm(sensed.p_noise, axis=-1).max() > 0.005  # it is there


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    gamma=st.floats(0.3, 20.0),
    eps_p=st.floats(0.0, 0.05),
    eps_v=st.floats(0.0, 0.5),
)
def test_the_margin_bounds_how_much_noise_can_raise_the_pair_condition(seed, gamma, eps_p, eps_v):
    """Along a fixed frame ``e``, the pair condition (10-D) without the input, ``e.v + gamma (e.(p +
    T_c v) - r_s)``, measured within the noise bounds, exceeds the true one by at most ``gamma``
    times the margin: then rows for ``r_s + margin`` on the measurement are no looser than rows
    for ``r_s`` on the truth."""
    rng = np.random.default_rng(seed)
    params = CBFParams(gamma=gamma, t_c=0.025, r_s=0.08)
    p, v = rng.normal(0, 0.3, 2), rng.normal(0, 0.5, 2)
    angle = rng.uniform(0, 2 * np.pi)
    e = np.array([np.cos(angle), np.sin(angle)])
    worst = 0.0
    for _ in range(50):
        dp = bounded_noise(rng, eps_p, (2,))
        dv = bounded_noise(rng, eps_v, (2,))
        true = e @ v + gamma * (e @ (p + params.t_c * v) - params.r_s)
        measured = e @ (v + dv) + gamma * (e @ (p + dp + params.t_c * (v + dv)) - params.r_s)
        worst = max(worst, measured - true)
    assert worst <= gamma * noise_margin(params, eps_p, eps_v) + 1e-12


def test_noise_bound_grows_the_rows_distance_by_the_margin():
    params = CBFParams(gamma=5.0, t_c=0.025, r_s=0.08, dt=0.025)
    shield = CBFShield("asymmetric", params, noise_bound=(0.002, 0.01))
    assert shield.params.r_s == pytest.approx(0.08 + 0.002 + (0.025 + 0.2) * 0.01, rel=1e-15)
    assert shield.noise_bound == (0.002, 0.01)


@pytest.mark.parametrize("bad", [(0.1,), (-0.1, 0.0), (np.nan, 0.0), "big", 0.1, (0.1, np.inf)])
def test_a_bad_noise_bound_is_named(bad):
    with pytest.raises(InvalidArgumentError, match=r"noise_bound must be \(eps_p, eps_v\)"):
        CBFShield("asymmetric", CBFParams(gamma=1.0, t_c=0.025, r_s=0.08), noise_bound=bad)


def test_the_noise_option_is_checked():
    with pytest.raises(InvalidArgumentError, match="noise"):
        make_scenario("paper_2d", noise="uniform")


def test_told_of_the_bound_no_pair_comes_below_r_s_where_untold_they_do():
    """The measured envelope the docs give (paper_2d, gamma 5, bounded position noise 0.002 m):
    without the bound pairs come below r_s; with it none does (the relax fallback still acts on
    steps without a solution, which the filter reports)."""
    scenario = make_scenario("paper_2d", gamma=5.0, position_noise=0.002, noise="bounded")
    seeds = list(range(3000, 3006))
    untold = run_episodes(scenario, "asymmetric", seeds=seeds)
    told = run_episodes(scenario, "asymmetric", seeds=seeds, noise_bound=(0.002, 0.0))
    assert untold.collisions.sum() > 0
    assert told.collisions.sum() == 0
    assert told.min_distance_per_step.min() >= scenario.cbf.r_s
