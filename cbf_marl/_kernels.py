"""Optional compiled kernels (numba) for the hot path: rows + QP per robot, fused.

The numpy implementation in :mod:`cbf_marl.cbf` and :mod:`cbf_marl.qp` is the reference;
these kernels compute the same thing robot by robot in compiled loops, without the
``(B, N, N, 2)`` temporaries, and the tests compare them. Robots whose polygon is empty are
left to the numpy path (exact least violation and the ``on_infeasible`` fallback).
Install with ``pip install cbf-marl[fast]``; without numba everything runs on numpy.
"""

from __future__ import annotations

import math

import numpy as np

try:  # optional dependency
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised where numba is missing
    numba = None  # type: ignore[assignment]
    HAVE_NUMBA = False

SCHEME_CODES = {"symmetric": 0, "speed_ratio": 1, "asymmetric": 2}

if HAVE_NUMBA:

    @numba.njit(cache=True, fastmath=False)
    def _project(ax, ay, bb, m, u0x, u0y, taken):  # pragma: no cover - compiled
        """Greedy Seidel projection of (u0x, u0y) onto {ax x + ay y <= bb} (unit rows)."""
        big = 0.0
        for j in range(m):
            big = max(big, abs(bb[j]))
        slack = 1e-12 * (1.0 + abs(u0x) + abs(u0y) + big)
        ux, uy = u0x, u0y
        n_taken = 0
        for _ in range(m):
            worst = slack
            k = -1
            for j in range(m):
                v = ax[j] * ux + ay[j] * uy - bb[j]
                if v > worst:
                    worst = v
                    k = j
            if k < 0:
                return ux, uy, True
            e = ax[k] * u0x + ay[k] * u0y - bb[k]
            fx = u0x - e * ax[k]
            fy = u0y - e * ay[k]
            tx = -ay[k]
            ty = ax[k]
            lo = -np.inf
            hi = np.inf
            for q in range(n_taken):
                j = taken[q]
                alpha = ax[j] * tx + ay[j] * ty
                beta = bb[j] - (ax[j] * fx + ay[j] * fy)
                if abs(alpha) <= 1e-14:
                    if beta < -slack:
                        return ux, uy, False
                elif alpha > 0:
                    hi = min(hi, beta / alpha)
                else:
                    lo = max(lo, beta / alpha)
            if lo > hi + slack:
                return ux, uy, False
            t = min(max(0.0, lo), max(lo, hi))
            ux = fx + t * tx
            uy = fy + t * ty
            taken[n_taken] = k
            n_taken += 1  # noqa: SIM113 (numba loop)
        return ux, uy, True

    @numba.njit(parallel=True, cache=True, fastmath=False)
    def shield_kernel(
        positions,
        velocities,
        p_noise,
        v_noise,
        u_nom,
        scheme,
        t_c,
        gamma,
        r_s,
        mass,
        radius,
        lim_a,
        lim_b,
        order,
        sorted_keys,
        cells,
        n_y,
        u_out,
        empty,
        n_rows,
        n_active,
        margin,
    ):  # pragma: no cover - compiled
        """Rows (17)/(44)-(45)/(42) and the QP of every robot of every env, fused.

        ``p_noise``/``v_noise`` are ``(B, N, N, 2)`` sensing noise or ``(0, 0, 0, 2)`` for none.
        With a sensing radius, ``order``/``sorted_keys``/``cells`` are a uniform grid of cell
        size >= radius (see :func:`grid`): robot i looks only at the 3 x 3 cells around its own;
        empty ``(0, 0)`` arrays mean every robot is a candidate.
        """
        n_envs, n_agents = positions.shape[0], positions.shape[1]
        n_lim = lim_b.shape[0]
        size = n_agents - 1 + n_lim
        norm = 2.0 * t_c / mass
        noisy = p_noise.shape[0] > 0
        for r in numba.prange(n_envs * n_agents):
            e = r // n_agents
            i = r - e * n_agents
            ax = np.empty(size)
            ay = np.empty(size)
            bb = np.empty(size)
            taken = np.empty(size, dtype=np.int64)
            vix = velocities[e, i, 0]
            viy = velocities[e, i, 1]
            m = 0
            use_grid = order.shape[0] > 0
            for q in range(3 if use_grid else 1):
                if use_grid:
                    low = (cells[e, i, 0] + q - 1) * n_y + cells[e, i, 1] - 1
                    start = np.searchsorted(sorted_keys[e], low, side="left")
                    stop = np.searchsorted(sorted_keys[e], low + 2, side="right")
                else:
                    start, stop = 0, n_agents
                for s in range(start, stop):
                    j = order[e, s] if use_grid else s
                    if j == i:
                        continue
                    px = positions[e, j, 0] - positions[e, i, 0]
                    py = positions[e, j, 1] - positions[e, i, 1]
                    vx = velocities[e, j, 0] - vix
                    vy = velocities[e, j, 1] - viy
                    if noisy:
                        px += p_noise[e, i, j, 0]
                        py += p_noise[e, i, j, 1]
                        vx += v_noise[e, i, j, 0]
                        vy += v_noise[e, i, j, 1]
                    d = math.sqrt(px * px + py * py)
                    if d > radius:
                        continue
                    if d < 1e-12:
                        nx = 1.0 if j > i else -1.0
                        ny = 0.0
                        d = 1e-12
                    else:
                        nx = px / d
                        ny = py / d
                    cross = ny * vx - nx * vy
                    curvature = t_c * cross * cross / d
                    if scheme == 2:
                        vin = nx * vix + ny * viy
                        b = -2.0 * vin + curvature + gamma * (d - 2.0 * t_c * vin - r_s)
                    else:
                        vrn = nx * vx + ny * vy
                        drift = vrn + curvature
                        barrier = d + t_c * vrn - r_s
                        if scheme == 0:
                            b = drift + gamma * barrier
                        else:
                            si = math.sqrt(vix * vix + viy * viy)
                            wx = vix + vx
                            wy = viy + vy
                            sj = math.sqrt(wx * wx + wy * wy)
                            w2 = sj / (si + sj) if si + sj > 0 else 0.5
                            b = drift + w2 * gamma * barrier
                    ax[m] = nx
                    ay[m] = ny
                    bb[m] = b / norm
                    m += 1
            n_cbf = m
            for q in range(n_lim):
                ax[m] = lim_a[q, 0]
                ay[m] = lim_a[q, 1]
                bb[m] = lim_b[q]
                m += 1
            ux, uy, ok = _project(ax, ay, bb, m, u_nom[e, i, 0], u_nom[e, i, 1], taken)
            u_out[e, i, 0] = ux
            u_out[e, i, 1] = uy
            empty[e, i] = not ok
            lowest = np.inf
            active = 0
            for k in range(m):
                s = bb[k] - (ax[k] * ux + ay[k] * uy)
                if abs(s) <= 1e-9 * (1.0 + abs(bb[k])):
                    active += 1
                lowest = min(lowest, s * norm if k < n_cbf else s)
            n_rows[e, i] = m
            n_active[e, i] = active
            margin[e, i] = lowest

    def grid(positions: np.ndarray, cell: float):
        """A uniform grid per env for :func:`shield_kernel`: ``(order, sorted_keys, cells, n_y)``.

        Robot i's cell is ``floor((p_i - min_e p) / cell)``; its key ``c_x n_y + c_y`` with
        ``n_y`` = the largest ``c_y`` + 3, so the three cells ``c_y - 1 .. c_y + 1`` of a column
        are one key range, and robots sorted by key give each range by binary search.
        """
        low = positions.min(axis=1, keepdims=True)
        cells = np.floor((positions - low) / cell).astype(np.int64)
        n_y = int(cells[..., 1].max()) + 3
        keys = cells[..., 0] * n_y + cells[..., 1]
        order = np.argsort(keys, axis=1, kind="stable")
        return order, np.take_along_axis(keys, order, axis=1), cells, n_y

    @numba.njit(cache=True, fastmath=False)
    def _pair_condition(positions, velocities, inputs, e, i, j, t_c, gamma, r_s, mass):  # pragma: no cover
        """(10) of the pair (i, j) of env e with the applied inputs; -inf for coincident robots."""
        px = positions[e, j, 0] - positions[e, i, 0]
        py = positions[e, j, 1] - positions[e, i, 1]
        d = math.sqrt(px * px + py * py)
        if d < 1e-12:
            return -np.inf
        nx = px / d
        ny = py / d
        vx = velocities[e, j, 0] - velocities[e, i, 0]
        vy = velocities[e, j, 1] - velocities[e, i, 1]
        vrn = nx * vx + ny * vy
        cross = ny * vx - nx * vy
        drift = vrn + t_c * cross * cross / d
        ux = inputs[e, j, 0] - inputs[e, i, 0]
        uy = inputs[e, j, 1] - inputs[e, i, 1]
        return drift + (t_c / mass) * (nx * ux + ny * uy) + gamma * (d + t_c * vrn - r_s)

    @numba.njit(parallel=True, cache=True, fastmath=False)
    def centralized_margin_by_robot(positions, velocities, inputs, t_c, gamma, r_s, mass, out):  # pragma: no cover
        """:func:`centralized_margin_kernel` parallel over robots i (each taking its pairs j > i),
        for a few large envs."""
        n_envs, n_agents = positions.shape[0], positions.shape[1]
        per_robot = np.empty(n_envs * n_agents)
        for r in numba.prange(n_envs * n_agents):
            e = r // n_agents
            i = r - e * n_agents
            lowest = np.inf
            for j in range(i + 1, n_agents):
                lowest = min(lowest, _pair_condition(positions, velocities, inputs, e, i, j, t_c, gamma, r_s, mass))
            per_robot[r] = lowest
        for e in range(n_envs):
            out[e] = per_robot[e * n_agents : (e + 1) * n_agents].min()

    @numba.njit(parallel=True, cache=True, fastmath=False)
    def centralized_margin_kernel(positions, velocities, inputs, t_c, gamma, r_s, mass, out):  # pragma: no cover
        """Min over pairs of (10) with the applied inputs, per env (as :func:`cbf.centralized_margin`);
        parallel over envs."""
        n_envs, n_agents = positions.shape[0], positions.shape[1]
        for e in numba.prange(n_envs):
            lowest = np.inf
            for i in range(n_agents):
                for j in range(i + 1, n_agents):
                    value = _pair_condition(positions, velocities, inputs, e, i, j, t_c, gamma, r_s, mass)
                    lowest = min(lowest, value)
            out[e] = lowest

    @numba.njit(parallel=True, cache=True, fastmath=False)
    def nearest_kernel(positions, out):  # pragma: no cover - compiled
        """Distance from each robot to its nearest other robot, ``(B, N)``."""
        n_envs, n_agents = positions.shape[0], positions.shape[1]
        for r in numba.prange(n_envs * n_agents):
            e = r // n_agents
            i = r - e * n_agents
            best = np.inf
            for j in range(n_agents):
                if j != i:
                    dx = positions[e, j, 0] - positions[e, i, 0]
                    dy = positions[e, j, 1] - positions[e, i, 1]
                    best = min(best, math.sqrt(dx * dx + dy * dy))
            out[e, i] = best

    @numba.njit(parallel=True, cache=True, fastmath=False)
    def least_violation_kernel(a_hat, b_hat, mask, out):  # pragma: no cover - compiled
        """:func:`cbf_marl.qp._least_violation_chunk` robot by robot: the dual LP's vertices."""
        n_robots, n_rows = mask.shape
        for r in numba.prange(n_robots):
            best = -np.inf
            for k in range(n_rows):
                if not mask[r, k]:
                    continue
                for q in range(k + 1, n_rows):
                    if not mask[r, q]:
                        continue
                    sx = a_hat[r, k, 0] + a_hat[r, q, 0]
                    sy = a_hat[r, k, 1] + a_hat[r, q, 1]
                    if math.sqrt(sx * sx + sy * sy) <= 1e-9:
                        best = max(best, -0.5 * (b_hat[r, k] + b_hat[r, q]))
                    for w in range(q + 1, n_rows):
                        if not mask[r, w]:
                            continue
                        l0 = a_hat[r, q, 0] * a_hat[r, w, 1] - a_hat[r, q, 1] * a_hat[r, w, 0]
                        l1 = a_hat[r, w, 0] * a_hat[r, k, 1] - a_hat[r, w, 1] * a_hat[r, k, 0]
                        l2 = a_hat[r, k, 0] * a_hat[r, q, 1] - a_hat[r, k, 1] * a_hat[r, q, 0]
                        total = l0 + l1 + l2
                        if abs(total) <= 1e-14:
                            continue
                        l0 /= total
                        l1 /= total
                        l2 /= total
                        if l0 < -1e-15 or l1 < -1e-15 or l2 < -1e-15:
                            continue
                        best = max(best, -(l0 * b_hat[r, k] + l1 * b_hat[r, q] + l2 * b_hat[r, w]))
            out[r] = best
