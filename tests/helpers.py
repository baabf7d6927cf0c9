"""Independent computations the tests compare the library against."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog


def h_direct(p_rel, v_rel, t_c, r_s):
    """ECBF (8) written out for one pair."""
    d = np.hypot(*p_rel)
    return d + t_c * float(np.dot(v_rel, p_rel)) / d - r_s


def least_violation_lp(a, b):
    """``min_u max_k (a_k . u - b_k) / |a_k|`` by HiGHS (``-inf`` if unbounded)."""
    norm = np.linalg.norm(a, axis=1)
    a_hat, b_hat = a / norm[:, None], b / norm
    lp = linprog([0, 0, 1], A_ub=np.c_[a_hat, -np.ones(len(b))], b_ub=b_hat, bounds=[(None, None)] * 3, method="highs")
    if lp.status == 3:
        return -np.inf
    assert lp.status == 0, lp.message
    return float(lp.fun)


def random_problem(rng, n_rows, degenerate=False):
    """Random rows ``a (M, 2)``, ``b (M,)`` and ``u_nom (2,)``, optionally with parallel,
    duplicate and antiparallel-touching rows."""
    angle = rng.uniform(0, 2 * np.pi, n_rows)
    a = np.stack([np.cos(angle), np.sin(angle)], axis=-1) * rng.uniform(0.01, 3.0, (n_rows, 1))
    b = rng.normal(1.5, 0.6, n_rows) if rng.random() < 0.5 else rng.normal(0.3, 0.6, n_rows)
    if degenerate and n_rows >= 2:
        kind = rng.integers(3)
        if kind == 0:  # duplicate row
            a[1], b[1] = a[0], b[0]
        elif kind == 1:  # parallel, scaled
            a[1], b[1] = 2.5 * a[0], 2.5 * b[0] + rng.uniform(0, 1)
        else:  # antiparallel, a strip of zero or positive width
            a[1] = -a[0] * rng.uniform(0.5, 2)
            b[1] = (-b[0] / np.linalg.norm(a[0]) + rng.choice([0.0, 0.3])) * np.linalg.norm(a[1])
    u_nom = rng.normal(0, 2, 2)
    return a, b, u_nom


def pd_episode(env, seed=0):
    """One PD episode of a PettingZoo rendezvous env: ``(states (T + 1, 4N + 1), closest approach)``."""
    from cbf_marl.policies import PDPolicy

    pd = PDPolicy.from_env(env)
    obs, _ = env.reset(seed=seed)
    states, closest = [env.unwrapped.state().copy()], np.inf
    while env.agents:
        obs, _, _, _, infos = env.step({a: pd(obs[a]) for a in env.agents})
        states.append(env.unwrapped.state().copy())
        closest = min(closest, min(info["nearest_distance"] for info in infos.values()))
    return np.array(states), closest
