"""Loops of the compiled path: robot by robot over the arithmetic of :mod:`cbf_marl._formulas`.

This file is not imported to run: :mod:`cbf_marl._compiled` puts the text below the marker
line after the source of :mod:`cbf_marl._formulas` and of every registered scheme, and numba
compiles the result. The functions hold only loops, indexing and bookkeeping; every formula
they evaluate is a call into those modules, so there is no second copy of the math here.
``scheme_rhs(code, ...)`` is generated from the scheme registry. Each kernel is compiled
twice, serial (``prange`` is ``range``) and parallel (``<name>__parallel``), when marked
``@kernel``. A helper that allocates (an array, a sort) is marked ``@allocates``; the others
are compiled without numba's reference counting (see :mod:`cbf_marl._compiled`).
"""

# ruff: noqa: F821 (names come from _formulas and the generated scheme dispatch)
# mypy: ignore-errors
from __future__ import annotations

import numpy as np

prange = range


def kernel(function):
    """Marks a loop as a kernel: :mod:`cbf_marl._compiled` compiles it serial and parallel
    (``<name>__parallel``) and the back end calls it; unmarked functions are helpers, compiled
    serial and called by the kernels. (The mark is the list: nothing else names the kernels.)"""
    return function


def allocates(function):
    """Marks a helper that allocates (``np.empty``, a sort, an array expression): it keeps
    numba's reference counting, which every other helper is compiled without."""
    return function


# ----- compiled source starts below this line -----

BLOCK = 64  # robots per block of a parallel loop: each block allocates its scratch rows once
FUSED_MARGIN_MAX = 256
"""Up to this many robots (with more than one env and no sensing radius) an env is one block of
the shield kernel (or part of one, up to :data:`BLOCK`), so the kernel also gives each env's
lowest (10) with the inputs it found."""


def cell_range(sorted_keys, cells, n_y, e, i, q):
    """Slots ``start:stop`` of ``order[e]`` with the robots of the 3 cells of column ``q - 1``
    around robot i's cell, in a grid from :func:`cbf_marl._compiled.grid`."""
    low = (cells[e, i, 0] + q - 1) * n_y + cells[e, i, 1] - 1
    return np.searchsorted(sorted_keys[e], low, side="left"), np.searchsorted(sorted_keys[e], low + 2, side="right")


def column_ranges(sorted_keys, cells, n_y, e, i, last, ranges):
    """:func:`cell_range` of the 3 columns around robot i's cell into ``ranges`` (start, stop of
    each), unless ``last = (env, c_x, c_y)`` is that cell, whose ranges ``ranges`` already holds:
    a kernel that visits robots in the grid's order (``order``) searches once per cell, not once
    per robot. For a cell after ``last`` in that order (same env, larger key) every bound lies at
    or after the one in ``ranges``, so each is found by stepping on from it: over a kernel's
    visit of an env each bound crosses the env's robots once, where six binary searches a cell
    took 140 ns a robot at N = 10,000. Returns the cell, the next call's ``last``."""
    cx = cells[e, i, 0]
    cy = cells[e, i, 1]
    if last[0] == e and last[1] == cx and last[2] == cy:
        return last
    key = cx * n_y + cy
    if last[0] == e and key > last[1] * n_y + last[2]:
        keys = sorted_keys[e]
        n = keys.shape[0]
        for q in range(3):
            low = key + (q - 1) * n_y - 1  # the column's three cells: keys low .. low + 2
            start = ranges[2 * q]
            while start < n and keys[start] < low:
                start += 1
            stop = ranges[2 * q + 1]
            while stop < n and keys[stop] <= low + 2:
                stop += 1
            ranges[2 * q] = start
            ranges[2 * q + 1] = stop
    else:
        for q in range(3):
            ranges[2 * q], ranges[2 * q + 1] = cell_range(sorted_keys, cells, n_y, e, i, q)
    return (np.int64(e), cx, cy)


def smallest(values, n):
    """``min(values[:n])`` (``inf`` for n = 0) with two running minima: half the dependency
    chain of one (a float minimum does not vectorize without fast-math)."""
    low0 = np.inf
    low1 = np.inf
    for k in range(0, n - 1, 2):
        low0 = min(low0, values[k])
        low1 = min(low1, values[k + 1])
    if n % 2:
        low0 = min(low0, values[n - 1])
    return min(low0, low1)


def pair_value(positions, velocities, inputs, e, i, j, t_c, t_gain, sampled, gamma, r_s, mass):
    """``(d, value)``: the distance of the pair (i, j) of env e and its (10) with the applied
    inputs (``-inf`` for coincident robots)."""
    px = positions[e, j, 0] - positions[e, i, 0]
    py = positions[e, j, 1] - positions[e, i, 1]
    d = distance(px, py)
    if d < COINCIDENT:
        return d, -np.inf
    nx, ny = unit(px, py, d)
    vx = velocities[e, j, 0] - velocities[e, i, 0]
    vy = velocities[e, j, 1] - velocities[e, i, 1]
    ux = inputs[e, j, 0] - inputs[e, i, 0]
    uy = inputs[e, j, 1] - inputs[e, i, 1]
    du, nx, ny, bend = frame(px, py, vx, vy, d, nx, ny, t_c, sampled)
    return d, pair_condition(du, nx, ny, vx, vy, ux, uy, bend, t_c, t_gain, gamma, r_s, mass)


def pair_frame(px, py, vx, vy, side, t_c, sampled):
    """``(d, d_used, ex, ey, bend)`` of a pair at relative position ``p`` and velocity ``v``: its
    distance, then :func:`frame` from its direction; a coincident pair (``d < COINCIDENT``) is
    taken at ``COINCIDENT`` along ``side`` times ``+x`` (``side = 1`` for ``j > i``), as
    ``cbf.rows(on_coincident="fixed")`` does. Without branches, so that a loop over pairs vectorizes."""
    d = distance(px, py)
    tiny = d < COINCIDENT
    dd = COINCIDENT if tiny else d
    nx, ny = unit(px, py, dd)
    nx = side if tiny else nx
    ny = 0.0 if tiny else ny
    used, ex, ey, bend = frame(px, py, vx, vy, dd, nx, ny, t_c, sampled)
    return d, used, ex, ey, bend


def pair_start(i, n_agents):
    """Where the pairs of robot i with the robots after it begin in the list of every pair
    ``(i, j > i)`` in order, less ``i + 1``: pair ``(i, j)`` sits at ``pair_start(i, N) + j``."""
    return i * (2 * n_agents - i - 1) // 2 - i - 1


def gap_squared(positions, e, i, j):
    """The squared distance between robots i and j of env e."""
    return squared_distance(positions[e, j, 0] - positions[e, i, 0], positions[e, j, 1] - positions[e, i, 1])


def gap(positions, e, i, j):
    """Distance between robots i and j of env e; ``inf`` for the robot itself."""
    if j == i:
        return np.inf
    return distance(positions[e, j, 0] - positions[e, i, 0], positions[e, j, 1] - positions[e, i, 1])


def project(ax, ay, bb, m, u0x, u0y, taken, excess):
    """Greedy Seidel projection of ``u0`` onto ``{a_k . u <= b_k, k < m}`` (unit rows), as
    :func:`cbf_marl.backends.numpy.project_incremental`. Returns ``(ux, uy, found)``. ``taken`` and
    ``excess`` are scratch of length >= m.

    Each pass first counts the rows violated at ``u`` in a loop without branches (it
    vectorizes; most passes find none), and only then looks for the most violated one."""
    largest = 0.0
    for j in range(m):
        largest = max(largest, abs(bb[j]))
    slack = round_off(u0x, u0y, largest)
    ux, uy = u0x, u0y
    n_taken = np.int64(0)
    for _ in range(m):
        n_over = np.int64(0)
        for j in range(m):
            excess[j] = violation(ax[j], ay[j], bb[j], ux, uy)
            n_over += excess[j] > slack
        if n_over == 0:
            return ux, uy, True
        worst = slack
        k = np.int64(-1)
        for j in range(m):
            if excess[j] > worst:
                worst = excess[j]
                k = j
        fx, fy = foot(ax[k], ay[k], bb[k], u0x, u0y)
        tx = -ay[k]
        ty = ax[k]
        lo = -np.inf
        hi = np.inf
        for q in range(n_taken):
            j = taken[q]
            alpha, beta = line_cut(ax[j], ay[j], bb[j], fx, fy, tx, ty)
            if abs(alpha) <= PARALLEL:
                if beta < -slack:
                    return ux, uy, False
            elif alpha > 0:
                hi = min(hi, beta / alpha)
            else:
                lo = max(lo, beta / alpha)
        if lo > hi + slack:
            return ux, uy, False
        t = clip_to_interval(lo, hi)
        ux = fx + t * tx
        uy = fy + t * ty
        taken[n_taken] = k
        n_taken += 1  # noqa: SIM113 (a numba loop)
    return ux, uy, True


@kernel
def shield(
    positions, velocities, p_noise, v_noise, u_nom, scheme, t_c, t_gain, sampled, gamma, r_s, mass, radius,
    own_a, own_b, own_mask, lim_a, lim_b, order, sorted_keys, cells, n_y, tol, fallback, weight, brake_gain,
    u_out, empty, feasible, least, n_rows, n_active, margin, env_margin, brake_violation, near_terms, near_j, near_n,
):  # fmt: skip
    """Rows and QP of every robot of every env, fused (no ``(B, N, N)`` temporaries).

    Kept whole on purpose: split along its sources (gather the candidates, their pair terms, the
    pair rows, the own and shared rows, the rows' activity and margin) into helpers, it ran
    10-15 % slower at B = 1024, N = 20, one thread (8.8-9.5 against 7.8-8.2 ms a call), and
    still 3-5 % with the own and shared rows alone in a helper (a numba call passes each array
    as a struct of about seven words; 2026-12-18, ``benchmarks/bench_step.py --sections
    shield``, interleaved). The sections below follow the sources in that order.

    ``p_noise``/``v_noise``: ``(B, N, N, 2)`` sensing noise or ``(0, 0, 0, 2)`` for none.
    ``scheme``: a registry code (:attr:`cbf_marl.schemes.Scheme.code`). With a sensing radius,
    ``order``/``sorted_keys``/``cells`` are a uniform grid of cell size >= radius: robot i
    looks only at the 3 x 3 cells around its own, robots are visited in the grid's order so that the
    robots of a cell search its ranges once (:func:`column_ranges`); ``(0, 0)`` arrays mean every robot.
    Each robot's rows are its pair rows (the sources' first), then its own-state rows
    ``own_a (B, N, K, 2)``, ``own_b (B, N, K)`` where ``own_mask`` (unit rows of the state
    sources; ``(0, 0, 0, ...)`` for none), then the rows every robot shares ``lim_a (L, 2)``,
    ``lim_b (L,)`` (unit). A robot whose polygon is empty is solved here as
    :func:`cbf_marl.qp.solve` does it (:func:`solve_empty`: ``tol``, the ``fallback`` code of
    :func:`empty_action`, the relax ``weight``, the brake input ``-brake_gain v_i``) unless its
    least violation needs HiGHS; then it is left to the caller (``empty``).
    Outputs: ``u_out``, ``empty`` (left to the caller), ``feasible``, ``least`` (the least
    worst violation of the unit rows, 0 where the polygon is not empty), ``n_rows``,
    ``n_active``, ``margin`` (``min_k (b_k - a_k . u)`` in unscaled units),
    ``brake_violation`` (the worst violation of the unit rows by the brake input, the
    certificate of Theorem 2: ``<= tol`` where it holds), and, when
    ``env_margin`` has length B (N <= FUSED_MARGIN_MAX: a block holds whole envs), each env's lowest (10)
    on the true state with ``u_out`` (:func:`kept_pairs_margin`), in the same parallel
    region (one thread wake-up per step fewer). On the grid (``near_j`` of shape ``(B N, S)``),
    each robot keeps the terms of its pairs ``j > i`` within the radius (drift, ECBF, direction:
    ``near_terms (B N, S, 4)``, ``near_n`` of them, up to S) and a second parallel pass gives
    ``env_margin`` from them once every input is known: the values of
    :func:`centralized_margin_near`, bit for bit, without a second grid or frame per pair (a
    robot with more than S such pairs is done as that kernel does it).
    """
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    n_lim = lim_b.shape[0]
    n_own = own_b.shape[2] if own_b.shape[0] > 0 else 0
    size = n_agents - 1 + n_own + n_lim
    norm = 2.0 * t_gain / mass
    noisy = p_noise.shape[0] > 0
    use_grid = order.shape[0] > 0
    outside = radius * radius * (1.0 + 1e-9)  # surely beyond the radius (inf: every robot)
    n_robots = n_envs * n_agents
    with_margin = env_margin.shape[0] > 0
    # without noise and with every robot a candidate, the rows' pair terms are the true state's: every
    # pair's frame once an env (env_pair_terms, vectorized), which each robot's rows gather and (10) reads
    reuse = with_margin and not noisy and not use_grid
    own_frame = pair_frame(0.0, 0.0, 0.0, 0.0, -1.0, t_c, sampled)  # robot i as its own candidate (no row)
    n_pairs = n_agents * (n_agents - 1) // 2 if with_margin and not use_grid else 0
    near = with_margin and use_grid  # (10) from the pair terms each robot keeps, in a pass of its own
    n_slots = near_j.shape[1]
    # whole envs when they fit, and with the env margin one env a block up to FUSED_MARGIN_MAX robots
    per_block = (
        (BLOCK // n_agents) * n_agents if n_agents <= BLOCK else (n_agents if with_margin and not near else BLOCK)
    )
    for block in prange((n_robots + per_block - 1) // per_block):
        ax = np.empty(size)
        ay = np.empty(size)
        bb = np.empty(size)
        taken = np.empty(size, dtype=np.int64)
        excess = np.empty(size)
        lifted = np.empty(size)
        # robot i's candidates j, then their pair terms: one branch-free loop the compiler vectorizes
        cj = np.empty(n_agents, dtype=np.int64)
        cpx = np.empty(n_agents)
        cpy = np.empty(n_agents)
        cvx = np.empty(n_agents)
        cvy = np.empty(n_agents)
        cd = np.empty(n_agents)
        cdd = np.empty(n_agents)
        cnx = np.empty(n_agents)
        cny = np.empty(n_agents)
        cbend = np.empty(n_agents)
        cb = np.empty(n_agents)
        pairs = np.empty((7, n_pairs))  # pair (i, j > i) of the env at hand: d, d used, n, v_ij, bend
        last = (np.int64(-1), np.int64(0), np.int64(0))  # the cell whose column ranges are at hand
        ranges = np.empty(6, dtype=np.int64)
        for slot in range(block * per_block, min(n_robots, (block + 1) * per_block)):
            e = slot // n_agents
            i = slot - e * n_agents
            if use_grid:  # robots in the grid's order: the robots of a cell share its column ranges
                i = order[e, i]
            r = e * n_agents + i
            vix = velocities[e, i, 0]
            viy = velocities[e, i, 1]
            pix = positions[e, i, 0]
            piy = positions[e, i, 1]
            n_c = np.int64(0)
            if use_grid:  # (no noise) the candidates within the radius: the others get no row
                last = column_ranges(sorted_keys, cells, n_y, e, i, last, ranges)
                for q in range(3):
                    start, stop = ranges[2 * q], ranges[2 * q + 1]
                    for s in range(start, stop):  # without a branch: each one written, kept if within
                        j = order[e, s]
                        px = positions[e, j, 0] - pix
                        py = positions[e, j, 1] - piy
                        cj[n_c] = j
                        cpx[n_c] = px
                        cpy[n_c] = py
                        n_c += squared_distance(px, py) <= outside
                for c in range(n_c):  # the velocities of the ones kept only
                    cvx[c] = velocities[e, cj[c], 0] - vix
                    cvy[c] = velocities[e, cj[c], 1] - viy
            elif reuse:  # every robot a candidate, no noise: each pair's frame once an env, robot i's gathered
                if i == 0:  # (a block holds whole envs, in order)
                    env_pair_terms(positions, velocities, e, t_c, sampled, pairs)
                for j in range(n_agents):  # pair (i, j) is (j, i) turned: d, d used, bend the same, the rest negated
                    k = max(pair_start(min(i, j), n_agents) + max(i, j), 0)  # (j = i: any, replaced)
                    side = 1.0 if j > i else -1.0
                    cj[j] = j
                    cd[j] = pairs[0, k]
                    cdd[j] = pairs[1, k]
                    cnx[j] = side * pairs[2, k]
                    cny[j] = side * pairs[3, k]
                    cvx[j] = side * pairs[4, k]
                    cvy[j] = side * pairs[5, k]
                    cbend[j] = pairs[6, k]
                cvx[i] = 0.0
                cvy[i] = 0.0
                cd[i], cdd[i], cnx[i], cny[i], cbend[i] = own_frame
                n_c = n_agents
            else:  # every robot a candidate, in order: a loop the compiler vectorizes
                for j in range(n_agents):
                    cj[j] = j
                    cpx[j] = positions[e, j, 0] - pix
                    cpy[j] = positions[e, j, 1] - piy
                    cvx[j] = velocities[e, j, 0] - vix
                    cvy[j] = velocities[e, j, 1] - viy
                n_c = n_agents
            if noisy:
                for c in range(n_c):
                    cpx[c] += p_noise[e, i, cj[c], 0]
                    cpy[c] += p_noise[e, i, cj[c], 1]
                    cvx[c] += v_noise[e, i, cj[c], 0]
                    cvy[c] += v_noise[e, i, cj[c], 1]
            if not reuse:
                for c in range(n_c):  # no branches: the compiler vectorizes this loop
                    cd[c], cdd[c], cnx[c], cny[c], cbend[c] = pair_frame(
                        cpx[c], cpy[c], cvx[c], cvy[c], 1.0 if cj[c] > i else -1.0, t_c, sampled
                    )  # fmt: skip
            scheme_rows(scheme, n_c, cdd, cnx, cny, cvx, cvy, vix, viy, cbend, t_c, gamma, r_s, cb)
            if near:  # the pairs j > i within the radius: their drift, ECBF and direction
                k = np.int64(0)
                for c in range(n_c):
                    if cj[c] > i and cd[c] <= radius:
                        if k < n_slots:
                            drift, barrier = drift_and_barrier(
                                cdd[c], cnx[c], cny[c], cvx[c], cvy[c], cbend[c], t_c, r_s
                            )  # fmt: skip
                            near_terms[r, k, 0] = -np.inf if cd[c] < COINCIDENT else drift
                            near_terms[r, k, 1] = barrier
                            near_terms[r, k, 2] = cnx[c]
                            near_terms[r, k, 3] = cny[c]
                            near_j[r, k] = cj[c]
                        k += 1
                near_n[r] = k
            m = np.int64(0)
            for c in range(n_c):  # the pair source's unit rows: candidates within the radius, not itself
                if cj[c] != i and cd[c] <= radius:
                    ax[m] = cnx[c]
                    ay[m] = cny[c]
                    bb[m] = cb[c] / norm
                    m += 1
            n_cbf = m
            for q in range(n_own):  # the state sources' rows (cbf_marl.sources.own_rows), where they apply
                if own_mask[e, i, q]:
                    ax[m] = own_a[e, i, q, 0]
                    ay[m] = own_a[e, i, q, 1]
                    bb[m] = own_b[e, i, q]
                    m += 1
            for q in range(n_lim):  # the shared sources' rows (input limits)
                ax[m] = lim_a[q, 0]
                ay[m] = lim_a[q, 1]
                bb[m] = lim_b[q]
                m += 1
            worst = -np.inf  # the certificate: how far the brake input is past the robot's rows
            for k in range(m):
                worst = max(worst, violation(ax[k], ay[k], bb[k], -brake_gain * vix, -brake_gain * viy))
            brake_violation[e, i] = worst
            ux, uy, found = project(ax, ay, bb, m, u_nom[e, i, 0], u_nom[e, i, 1], taken, excess)
            feasible[e, i] = found
            least[e, i] = 0.0
            if not found:  # no solution: as qp.solve does it
                ux, uy, feasible[e, i], least[e, i], found = solve_empty(
                    ax, ay, bb, m, u_nom[e, i, 0], u_nom[e, i, 1], -brake_gain * vix, -brake_gain * viy,
                    tol, fallback, weight, lifted, taken, excess,
                )  # fmt: skip
            u_out[e, i, 0] = ux
            u_out[e, i, 1] = uy
            empty[e, i] = not found
            active = np.int64(0)
            for k in range(m):  # the slack of each row, unscaled: excess is free scratch now
                active += is_active(ax[k], ay[k], bb[k], ux, uy)
                excess[k] = -violation(ax[k], ay[k], bb[k], ux, uy) * (norm if k < n_cbf else 1.0)
            n_rows[e, i] = m
            n_active[e, i] = active
            margin[e, i] = smallest(excess, m)
            if with_margin and not near and i == n_agents - 1:  # env e is done
                if not reuse:  # (with noise) the true state's frames
                    env_pair_terms(positions, velocities, e, t_c, sampled, pairs)
                env_margin[e] = kept_pairs_margin(pairs, u_out, e, t_c, t_gain, sampled, gamma, r_s, mass, radius)
    if near:  # every input is known now: each robot's lowest (10) over its kept pairs, then each env's
        per_robot = np.empty(n_robots)
        for r in prange(n_robots):
            e = r // n_agents
            i = r - e * n_agents
            if near_n[r] > n_slots:  # more pairs than slots: as the grid's own pass
                per_robot[r] = robot_near_margin(
                    positions, velocities, u_out, e, i, t_c, t_gain, sampled, gamma, r_s, mass, radius,
                    order, sorted_keys, cells, n_y,
                )  # fmt: skip
            else:
                per_robot[r] = kept_near_margin(near_terms, near_j, near_n, u_out, r, e, i, t_gain, gamma, mass)
        for e in range(n_envs):
            env_margin[e] = smallest(per_robot[e * n_agents :], n_agents)


def kept_near_margin(near_terms, near_j, near_n, inputs, r, e, i, t_gain, gamma, mass):
    """Robot i's lowest (10) over the pairs ``j > i`` whose terms the shield kernel kept
    (:func:`pair_condition_of`; ``-inf`` for coincident robots, whose drift was kept as ``-inf``)."""
    uix = inputs[e, i, 0]
    uiy = inputs[e, i, 1]
    lowest = np.inf
    for k in range(near_n[r]):
        j = near_j[r, k]
        value = pair_condition_of(
            near_terms[r, k, 0], near_terms[r, k, 1], near_terms[r, k, 2], near_terms[r, k, 3],
            inputs[e, j, 0] - uix, inputs[e, j, 1] - uiy, t_gain, gamma, mass,
        )  # fmt: skip
        lowest = min(lowest, value)
    return lowest


def robot_near_margin(
    positions, velocities, inputs, e, i, t_c, t_gain, sampled, gamma, r_s, mass, radius, order, sorted_keys, cells, n_y
):  # fmt: skip
    """Robot i's lowest (10) over its pairs with the robots ``j > i`` closer than ``radius``,
    found in a grid of cell size >= radius (:func:`cbf_marl._compiled.grid`)."""
    outside = radius * radius * (1.0 + 1e-9)  # surely beyond the radius: no frame to compute
    lowest = np.inf
    for q in range(3):
        start, stop = cell_range(sorted_keys, cells, n_y, e, i, q)
        for s in range(start, stop):
            j = order[e, s]
            if j > i and gap_squared(positions, e, i, j) <= outside:
                d, value = pair_value(positions, velocities, inputs, e, i, j, t_c, t_gain, sampled, gamma, r_s, mass)
                if d <= radius:
                    lowest = min(lowest, value)
    return lowest


def solve_empty(ax, ay, bb, m, u0x, u0y, brake_x, brake_y, tol, fallback, weight, lifted, taken, excess):
    """A robot whose unit rows ``k < m`` leave no input, as :func:`cbf_marl.qp.solve` does it:
    the least worst violation (:func:`rows_least_violation`, or above
    :data:`ENUMERATE_MAX_ROWS` rows :func:`rows_least_violation_generated`; at least 0), then
    :func:`empty_action` with the policy's ``fallback`` code: within ``tol``, a solution: the
    input nearest ``u0`` that breaks no row by more than the least violation plus round-off (by
    ``tol`` where that polygon is still empty), as :func:`cbf_marl.qp._project_relaxed`; else
    none, and the fallback's input: :func:`relax_rows` with ``weight``, ``u0``, the brake input
    ``(brake_x, brake_y)``, or ``u0`` for the caller to raise. Returns ``(ux, uy, feasible,
    least, solved)``, ``solved`` False (nothing else set) where the generation leaves the least
    violation to HiGHS; ``lifted``, ``taken``, ``excess``: scratch of length >= m."""
    if m <= ENUMERATE_MAX_ROWS:
        worst = rows_least_violation(ax, ay, bb, m)
    else:
        worst = rows_least_violation_generated(ax, ay, bb, m, lifted, taken, excess)
        if np.isnan(worst):
            return u0x, u0y, False, 0.0, False
    worst = max(worst, 0.0)
    action = empty_action(worst, tol, fallback)
    if action == FALLBACK_RELAX:
        ux, uy = relax_rows(ax, ay, bb, m, weight, u0x, u0y)
        return ux, uy, False, worst, True
    if action == FALLBACK_BRAKE:
        return brake_x, brake_y, False, worst, True
    if action != WITHIN_TOL:  # nominal, or raise (the caller raises)
        return u0x, u0y, False, worst, True
    largest = 0.0
    for k in range(m):
        largest = max(largest, abs(bb[k]))
    relax = tol_relaxation(worst, round_off(u0x, u0y, largest), tol)
    for k in range(m):
        lifted[k] = bb[k] + relax
    ux, uy, found = project(ax, ay, lifted, m, u0x, u0y, taken, excess)
    if not found:
        for k in range(m):
            lifted[k] = bb[k] + tol
        ux, uy, found = project(ax, ay, lifted, m, u0x, u0y, taken, excess)
    return ux, uy, True, worst, True


def stable_rank(values, m, rank):
    """Each ``values[k < m]``'s place in their stable ascending order into ``rank``: the values
    below it, and the equal ones before it (the inverse of ``np.argsort(kind="stable")``; no
    NaN). Counted, not sorted: O(m^2) for the few dozen rows this path holds, where numba's
    merge sort took 3 s to compile on an empty cache (a slow hour's measurement)."""
    for k in range(m):
        count = np.int64(0)
        for q in range(m):
            if values[q] < values[k] or (values[q] == values[k] and q < k):
                count += 1
        rank[k] = count


@allocates
def rows_least_violation_generated(ax, ay, bb, m, lifted, taken, excess):
    """:func:`rows_least_violation` of more rows than it should enumerate, by constraint
    generation on it, step for step as :func:`cbf_marl.backends.numpy.least_violation_generated`:
    the :data:`LEAST_START_ROWS` rows of smallest ``b`` first; the value ``t`` of the working
    rows (in row order), a point of them relaxed by ``t`` plus :data:`LEAST_GENERATION_SLACK`
    (:func:`project` from 0); rows it breaks by more than twice the slack join, and where ``t``
    is unbounded the next rows by ``b``, twice as many. Returns ``t`` once the point keeps every
    row, NaN (HiGHS's, in the caller) after :data:`LEAST_GENERATION_ROUNDS` rounds, a working set
    over :data:`LEAST_WORKING_MAX_ROWS` rows, or no point. ``lifted``, ``taken``, ``excess``:
    scratch of length >= m."""
    rank = np.empty(m, dtype=np.int64)
    stable_rank(bb, m, rank)
    working = rank < LEAST_START_ROWS
    wx = np.empty(m)
    wy = np.empty(m)
    wb = np.empty(m)
    for _ in range(LEAST_GENERATION_ROUNDS):
        count = np.int64(0)
        for k in range(m):  # the working rows, in row order
            if working[k]:
                wx[count] = ax[k]
                wy[count] = ay[k]
                wb[count] = bb[k]
                count += 1
        if count > LEAST_WORKING_MAX_ROWS:
            return np.nan
        t = rows_least_violation(wx, wy, wb, count)
        if not np.isfinite(t):  # unbounded on these rows: twice as many by b
            for k in range(m):
                working[k] = working[k] or rank[k] < 2 * count
            continue
        slack = LEAST_GENERATION_SLACK * (1.0 + abs(t))
        for q in range(count):
            lifted[q] = wb[q] + (t + slack)
        ux, uy, found = project(wx, wy, lifted, count, 0.0, 0.0, taken, excess)
        if not found:
            return np.nan
        done = True
        for k in range(m):
            if not working[k] and violation(ax[k], ay[k], bb[k] + t, ux, uy) > 2.0 * slack:
                working[k] = True
                done = False
        if done:
            return t
    return np.nan


def env_pair_terms(positions, velocities, e, t_c, sampled, pairs):
    """The frame of every pair ``(i, j > i)`` of env e, in order, into ``pairs (7, >= P)``: its
    distance, the distance used, the direction and the relative velocity (:func:`frame`) and the
    curvature term (:func:`pair_frame`), the layout :func:`kept_pairs_margin` reads. First each
    pair's relative position and velocity, row by row, then the frames in one loop over the pairs'
    contiguous arrays, which the compiler vectorizes (row by row, or through the ``(B, N, 2)``
    layout, it did not: measured 3.3x slower at N = 100)."""
    n_agents = positions.shape[1]
    n_pairs = n_agents * (n_agents - 1) // 2
    for i in range(n_agents):  # p_ij in the rows of d and d used until the frames replace it
        start = pair_start(i, n_agents)
        for j in range(i + 1, n_agents):
            pairs[0, start + j] = positions[e, j, 0] - positions[e, i, 0]
            pairs[1, start + j] = positions[e, j, 1] - positions[e, i, 1]
            pairs[4, start + j] = velocities[e, j, 0] - velocities[e, i, 0]
            pairs[5, start + j] = velocities[e, j, 1] - velocities[e, i, 1]
    d_all, used, ex, ey, vx_all, vy_all, bend = (
        pairs[0], pairs[1], pairs[2], pairs[3], pairs[4], pairs[5], pairs[6]
    )  # fmt: skip
    for k in range(n_pairs):
        d_all[k], used[k], ex[k], ey[k], bend[k] = pair_frame(
            d_all[k], used[k], vx_all[k], vy_all[k], 1.0, t_c, sampled
        )  # fmt: skip


def kept_pairs_margin(pairs, inputs, e, t_c, t_gain, sampled, gamma, r_s, mass, radius):
    """Min of (10) over the pairs of env e closer than ``radius`` (``inf``: every pair), each pair
    once, with the applied inputs (``-inf`` for coincident robots), from the pairs' frames
    (``pairs``: distance, distance used, direction and v_ij, curvature term of each pair ``i < j``
    in order, on the true state): those the shield's rows were built from, or
    :func:`env_pair_terms`'."""
    n_agents = inputs.shape[1]
    lowest = np.inf
    k = np.int64(0)
    for i in range(n_agents):
        uix = inputs[e, i, 0]
        uiy = inputs[e, i, 1]
        for j in range(i + 1, n_agents):
            if pairs[0, k] <= radius:
                value = pair_condition(
                    pairs[1, k], pairs[2, k], pairs[3, k], pairs[4, k], pairs[5, k], inputs[e, j, 0] - uix,
                    inputs[e, j, 1] - uiy, pairs[6, k], t_c, t_gain, gamma, r_s, mass,
                )  # fmt: skip
                lowest = min(lowest, -np.inf if pairs[0, k] < COINCIDENT else value)
            k += 1
    return lowest


@kernel
def solve_rows(a, b, mask, scale, u0, u_out, found, n_active):
    """:func:`project` for each robot of flat rows ``(R, M, 2)``, ``(R, M)``, ``mask (R, M)``
    whose norm is ``scale`` (1 for unit rows; divided as read), and the rows active at the result."""
    n_robots, n_cols = mask.shape
    for block in prange((n_robots + BLOCK - 1) // BLOCK):
        ax = np.empty(n_cols)
        ay = np.empty(n_cols)
        bb = np.empty(n_cols)
        taken = np.empty(n_cols, dtype=np.int64)
        excess = np.empty(n_cols)
        for r in range(block * BLOCK, min(n_robots, (block + 1) * BLOCK)):
            m = np.int64(0)
            for k in range(n_cols):
                if mask[r, k]:
                    ax[m] = a[r, k, 0] / scale
                    ay[m] = a[r, k, 1] / scale
                    bb[m] = b[r, k] / scale
                    m += 1
            ux, uy, ok = project(ax, ay, bb, m, u0[r, 0], u0[r, 1], taken, excess)
            u_out[r, 0] = ux
            u_out[r, 1] = uy
            found[r] = ok
            active = np.int64(0)
            for k in range(m):
                if is_active(ax[k], ay[k], bb[k], ux, uy):
                    active += 1
            n_active[r] = active


@kernel
def dense_rows(positions, velocities, mask, scheme, t_c, t_gain, sampled, gamma, r_s, mass, a, b, coincident):
    """Rows of scheme ``scheme`` (a registry code) for every pair where ``mask (B, N, N)``, as
    :func:`cbf_marl.cbf.rows` on the true state: ``a (B, N, N, 2)``, ``b (B, N, N)`` (zero where
    masked), and ``coincident (B, N, N)``, pairs closer than :data:`COINCIDENT` (rows left zero)."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    norm = 2.0 * t_gain / mass
    for r in prange(n_envs * n_agents):
        e = r // n_agents
        i = r - e * n_agents
        vix = velocities[e, i, 0]
        viy = velocities[e, i, 1]
        for j in range(n_agents):
            a[e, i, j, 0] = 0.0
            a[e, i, j, 1] = 0.0
            b[e, i, j] = 0.0
            coincident[e, i, j] = False
            if not mask[e, i, j]:
                continue
            px = positions[e, j, 0] - positions[e, i, 0]
            py = positions[e, j, 1] - positions[e, i, 1]
            d = distance(px, py)
            if d < COINCIDENT:
                coincident[e, i, j] = True
                continue
            nx, ny = unit(px, py, d)
            vx = velocities[e, j, 0] - vix
            vy = velocities[e, j, 1] - viy
            du, nx, ny, bend = frame(px, py, vx, vy, d, nx, ny, t_c, sampled)
            a[e, i, j, 0] = norm * nx
            a[e, i, j, 1] = norm * ny
            b[e, i, j] = scheme_rhs(scheme, du, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s)


@kernel
def sensed_rows(p_rel, v_rel, v_self, mask, scheme, t_c, t_gain, sampled, gamma, r_s, mass, a, b):
    """Rows of scheme ``scheme`` (a registry code) from what each robot senses, as
    :func:`cbf_marl.backends.numpy.scheme_rows`: relative states ``p_rel``, ``v_rel`` ``(R, M, 2)``
    of robot r's candidates, its own velocity ``v_self (R, 2)``, ``mask (R, M)`` (no coincident
    pair where it holds); ``a (R, M, 2)``, ``b (R, M)``, zero where masked."""
    n_robots, n_cols = mask.shape
    norm = 2.0 * t_gain / mass
    for r in prange(n_robots):
        vix = v_self[r, 0]
        viy = v_self[r, 1]
        for k in range(n_cols):
            a[r, k, 0] = 0.0
            a[r, k, 1] = 0.0
            b[r, k] = 0.0
            if not mask[r, k]:
                continue
            px = p_rel[r, k, 0]
            py = p_rel[r, k, 1]
            d = distance(px, py)
            nx, ny = unit(px, py, d)
            vx = v_rel[r, k, 0]
            vy = v_rel[r, k, 1]
            du, nx, ny, bend = frame(px, py, vx, vy, d, nx, ny, t_c, sampled)
            a[r, k, 0] = norm * nx
            a[r, k, 1] = norm * ny
            b[r, k] = scheme_rhs(scheme, du, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s)


@kernel
def obstacle_rows(positions, velocities, circles, segments, box, t_c, t_gain, sampled, gamma, r_o, mass, a, b):
    """Every robot's unit row for every static obstacle, as
    :func:`cbf_marl.backends.numpy.obstacle_rows`: discs (:func:`circle_frame`), segments
    (:func:`segment_frame`), then the box's four walls (``box`` of length 4, or 0 for none), each
    :func:`obstacle_row` over its gain ``t_gain / m``. ``a (B, N, K, 2)``, ``b (B, N, K)``."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    n_circles = circles.shape[0]
    n_segments = segments.shape[0]
    gain = t_gain / mass
    for r in prange(n_envs * n_agents):
        e = r // n_agents
        i = r - e * n_agents
        px = positions[e, i, 0]
        py = positions[e, i, 1]
        vix = velocities[e, i, 0]
        viy = velocities[e, i, 1]
        for k in range(n_circles):
            ex, ey, d, bend = circle_frame(circles[k, 0] - px, circles[k, 1] - py, vix, viy, t_c, sampled)
            gx, gy, bk = obstacle_row(ex, ey, d, vix, viy, bend, t_c, t_gain, gamma, r_o + circles[k, 2], mass)
            a[e, i, k, 0] = ex
            a[e, i, k, 1] = ey
            b[e, i, k] = bk / gain
        for k in range(n_segments):
            ex, ey, d, bend = segment_frame(
                segments[k, 0] - px, segments[k, 1] - py, segments[k, 2] - px, segments[k, 3] - py, vix, viy, t_c,
                sampled,
            )  # fmt: skip
            gx, gy, bk = obstacle_row(ex, ey, d, vix, viy, bend, t_c, t_gain, gamma, r_o, mass)
            a[e, i, n_circles + k, 0] = ex
            a[e, i, n_circles + k, 1] = ey
            b[e, i, n_circles + k] = bk / gain
        if box.shape[0] > 0:
            base = n_circles + n_segments
            for q in range(4):  # left, bottom, right, top: the outward normal and the distance to the wall
                ex = -1.0 if q == 0 else (1.0 if q == 2 else 0.0)
                ey = -1.0 if q == 1 else (1.0 if q == 3 else 0.0)
                d = obstacle_end_distance(circles, segments, box, base + q, px, py)
                gx, gy, bk = obstacle_row(ex, ey, d, vix, viy, 0.0, t_c, t_gain, gamma, r_o, mass)
                a[e, i, base + q, 0] = ex
                a[e, i, base + q, 1] = ey
                b[e, i, base + q] = bk / gain


@kernel
def obstacle_held(positions, velocities, inputs, mass, dt, circles, segments, box, out):
    """Each robot's exact closest approach to each obstacle over a held step, as
    :func:`cbf_marl.backends.numpy.obstacle_held`: ``out (B, N, K)`` (discs: to the surface),
    each :func:`obstacle_held_one`."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    n_rows = circles.shape[0] + segments.shape[0] + (4 if box.shape[0] > 0 else 0)
    for r in prange(n_envs * n_agents):
        e = r // n_agents
        i = r - e * n_agents
        px = positions[e, i, 0]
        py = positions[e, i, 1]
        vx = velocities[e, i, 0]
        vy = velocities[e, i, 1]
        ux = inputs[e, i, 0] / mass
        uy = inputs[e, i, 1] / mass
        for k in range(n_rows):
            out[e, i, k] = obstacle_held_one(circles, segments, box, k, px, py, vx, vy, ux, uy, dt)


def obstacle_end_distance(circles, segments, box, k, qx, qy):
    """Distance from ``q`` to obstacle ``k`` (discs, then segments, then the box's four walls)."""
    n_circles = circles.shape[0]
    n_segments = segments.shape[0]
    if k < n_circles:
        return distance(circles[k, 0] - qx, circles[k, 1] - qy) - circles[k, 2]
    if k < n_circles + n_segments:
        j = k - n_circles
        nx, ny = segment_nearest(segments[j, 0] - qx, segments[j, 1] - qy, segments[j, 2] - qx, segments[j, 3] - qy)
        return distance(nx, ny)
    q = k - n_circles - n_segments
    return (qx - box[0]) if q == 0 else ((qy - box[1]) if q == 1 else ((box[2] - qx) if q == 2 else (box[3] - qy)))


def obstacle_held_one(circles, segments, box, k, px, py, vx, vy, ux, uy, dt):
    """The exact closest approach over a held step to obstacle ``k`` (see :func:`obstacle_held`)."""
    n_circles = circles.shape[0]
    n_segments = segments.shape[0]
    if k < n_circles:
        squared = held_squared_minimum(circles[k, 0] - px, circles[k, 1] - py, -vx, -vy, -ux, -uy, dt)
        return np.sqrt(squared) - circles[k, 2]
    if k < n_circles + n_segments:
        j = k - n_circles
        return held_segment_minimum(
            segments[j, 0] - px, segments[j, 1] - py, segments[j, 2] - px, segments[j, 3] - py, vx, vy, ux, uy, dt
        )
    q = k - n_circles - n_segments
    if q == 0:
        return quadratic_min(px - box[0], vx, ux, dt)
    if q == 1:
        return quadratic_min(py - box[1], vy, uy, dt)
    if q == 2:
        return quadratic_min(box[2] - px, -vx, -ux, dt)
    return quadratic_min(box[3] - py, -vy, -uy, dt)


@kernel
def obstacle_held_nearest(positions, velocities, inputs, mass, dt, new_p, circles, segments, box, out):
    """``out (B, N)``: each robot's exact closest approach to any obstacle over a held step, the
    minimum of :func:`obstacle_held` over the obstacles: an obstacle farther at the step's end than
    the nearest one's end distance plus how far the robot moves within the step (its lower bound)
    cannot hold the minimum and is not solved exactly (the same result, without the work)."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    n_rows = circles.shape[0] + segments.shape[0] + (4 if box.shape[0] > 0 else 0)
    for r in prange(n_envs * n_agents):
        e = r // n_agents
        i = r - e * n_agents
        vx = velocities[e, i, 0]
        vy = velocities[e, i, 1]
        ux = inputs[e, i, 0] / mass
        uy = inputs[e, i, 1] / mass
        qx = new_p[e, i, 0]
        qy = new_p[e, i, 1]
        reach = distance(vx + ux * dt, vy + uy * dt) * dt + 0.5 * distance(ux, uy) * dt * dt
        nearest = np.inf
        for k in range(n_rows):
            nearest = min(nearest, obstacle_end_distance(circles, segments, box, k, qx, qy))
        best = np.inf  # the obstacle nearest at the end is always solved: its bound is below `nearest`
        for k in range(n_rows):
            if obstacle_end_distance(circles, segments, box, k, qx, qy) - reach * (1.0 + 1e-9) - 1e-12 < nearest:
                px = positions[e, i, 0]
                py = positions[e, i, 1]
                best = min(best, obstacle_held_one(circles, segments, box, k, px, py, vx, vy, ux, uy, dt))
        out[e, i] = best


def rows_least_violation(ax, ay, bb, m):
    """Exact ``min_u max_{k < m} (a_k . u - b_k)`` of unit rows from the dual LP's vertices
    (:func:`opposite_support`, :func:`triple_support`), as
    :func:`cbf_marl.backends.numpy._least_violation_chunk` (``-inf`` where unbounded)."""
    best = -np.inf
    for k in range(m):
        for q in range(k + 1, m):
            valid, value = opposite_support(ax[k], ay[k], ax[q], ay[q], bb[k], bb[q])
            if valid:
                best = max(best, value)
            for w in range(q + 1, m):
                valid, value = triple_support(ax[k], ay[k], ax[q], ay[q], ax[w], ay[w], bb[k], bb[q], bb[w])
                if valid:
                    best = max(best, value)
    return best


def take_rows(a, b, mask, r, ax, ay, bb):
    """Robot r's applying rows of ``(R, M, 2)``, ``(R, M)``, ``mask (R, M)``, in order, into
    ``ax``, ``ay``, ``bb``; returns their count."""
    m = np.int64(0)
    for k in range(mask.shape[1]):
        if mask[r, k]:
            ax[m] = a[r, k, 0]
            ay[m] = a[r, k, 1]
            bb[m] = b[r, k]
            m += 1
    return m


@kernel
def least_violation(a_hat, b_hat, mask, out):
    """Each robot's least violation of its rows ``(R, M, 2)``, ``(R, M)``, ``mask``:
    :func:`rows_least_violation`, above :data:`ENUMERATE_MAX_ROWS` rows
    :func:`rows_least_violation_generated` (NaN where it leaves the robot to HiGHS)."""
    n_robots, n_cols = mask.shape
    for block in prange((n_robots + BLOCK - 1) // BLOCK):
        ax = np.empty(n_cols)
        ay = np.empty(n_cols)
        bb = np.empty(n_cols)
        lifted = np.empty(n_cols)
        taken = np.empty(n_cols, dtype=np.int64)
        excess = np.empty(n_cols)
        for r in range(block * BLOCK, min(n_robots, (block + 1) * BLOCK)):
            m = take_rows(a_hat, b_hat, mask, r, ax, ay, bb)
            if m <= ENUMERATE_MAX_ROWS:
                out[r] = rows_least_violation(ax, ay, bb, m)
            else:
                out[r] = rows_least_violation_generated(ax, ay, bb, m, lifted, taken, excess)


@kernel
def centralized_margin_near(
    positions, velocities, inputs, t_c, t_gain, sampled, gamma, r_s, mass, radius, order, sorted_keys, cells, n_y,
    per_robot,
):  # fmt: skip
    """(10) over the pairs closer than ``radius``, found in a grid of cell size >= radius
    (:func:`cbf_marl._compiled.grid`): ``per_robot (B, N)`` gets robot i's lowest over its pairs
    with the robots ``j > i``, so each pair once (the value of a pair does not depend on its
    order: negating ``p``, ``v`` and ``u`` negates every term exactly), and the least over an
    env's robots is the env's lowest (10)."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    for r in prange(n_envs * n_agents):
        e = r // n_agents
        i = r - e * n_agents
        per_robot[e, i] = robot_near_margin(
            positions, velocities, inputs, e, i, t_c, t_gain, sampled, gamma, r_s, mass, radius,
            order, sorted_keys, cells, n_y,
        )  # fmt: skip


@kernel
def nearest_near(positions, cell, order, sorted_keys, cells, n_y, out):
    """:func:`nearest` through a grid of cell size ``cell``: exact, since a robot outside the
    3 x 3 cells around robot i is at least ``cell`` away; robots whose nearest found is
    farther than ``cell`` (or none) scan every robot."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    for r in prange(n_envs * n_agents):
        e = r // n_agents
        i = r - e * n_agents
        best = np.inf
        for q in range(3):
            start, stop = cell_range(sorted_keys, cells, n_y, e, i, q)
            for s in range(start, stop):
                best = min(best, gap(positions, e, i, order[e, s]))
        if best > cell:
            for j in range(n_agents):
                best = min(best, gap(positions, e, i, j))
        out[e, i] = best


@kernel
def centralized_margin(positions, velocities, inputs, t_c, t_gain, sampled, gamma, r_s, mass, out):
    """Min over pairs of (10) with the applied inputs, per env, as
    :func:`cbf_marl.cbf.centralized_margin` (``-inf`` for coincident robots). Parallel over envs."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    n_blocks = min(n_envs, QP_BLOCKS)
    for block in prange(n_blocks):  # scratch once per block of envs, not per env
        pairs = np.empty((7, n_agents * (n_agents - 1) // 2))  # the frames first (env_pair_terms), then (10)
        for e in range(block, n_envs, n_blocks):
            env_pair_terms(positions, velocities, e, t_c, sampled, pairs)
            out[e] = kept_pairs_margin(pairs, inputs, e, t_c, t_gain, sampled, gamma, r_s, mass, np.inf)


@kernel
def k_nearest(positions, k, cell, order, sorted_keys, cells, n_y, out):
    """Indices ``out (B, N, k)`` of each robot's ``k`` nearest others, nearest first (ties by
    index, as a stable sort of the distances), -1 past the ``N - 1`` that exist; through a grid
    of cell size ``cell``, exact as :func:`nearest_near` (a robot whose k-th found is not closer
    than ``cell`` scans every robot)."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    for r in prange(n_envs * n_agents):
        e = r // n_agents
        i = r - e * n_agents
        best = np.full(k, np.inf)
        index = np.full(k, -1, dtype=np.int64)
        for q in range(3):
            start, stop = cell_range(sorted_keys, cells, n_y, e, i, q)
            for s in range(start, stop):
                _keep_nearest(positions, e, i, order[e, s], best, index)
        if k > 0 and not best[k - 1] < cell * cell:
            best[:] = np.inf
            index[:] = -1
            for j in range(n_agents):
                _keep_nearest(positions, e, i, j, best, index)
        for m in range(k):
            out[e, i, m] = index[m]


def _keep_nearest(positions, e, i, j, best, index):
    """Insert robot j into robot i's sorted ``(best, index)`` lists of squared distances."""
    k = best.shape[0]
    if j == i or k == 0:
        return
    px = positions[e, j, 0] - positions[e, i, 0]
    py = positions[e, j, 1] - positions[e, i, 1]
    d2 = px * px + py * py
    if d2 > best[k - 1] or (d2 == best[k - 1] and (index[k - 1] >= 0 and j > index[k - 1])):
        return
    m = k - 1
    while m > 0 and (d2 < best[m - 1] or (d2 == best[m - 1] and j < index[m - 1])):
        best[m] = best[m - 1]
        index[m] = index[m - 1]
        m -= 1
    best[m] = d2
    index[m] = j


@kernel
def liveness_turn(
    positions, velocities, heading, env, robot, visit, cutoff, radius, reach, r_s, move_speed, order, sorted_keys,
    cells, n_y, out,
):  # fmt: skip
    """The right-hand rule's turn ``out (R, 2)`` of robots ``(env[r], robot[r])`` with unit
    ``heading (R, 2)`` (:meth:`cbf_marl.backends.base.Backend.liveness_turn`): the others in the
    3 x 3 cells of a grid of cell size ``cutoff`` about each, within ``cutoff`` as
    :func:`cbf_marl.liveness.near_candidates` keeps them and within ``radius``, in the grid's
    order; ``move_speed`` 0: every neighbour blocks fully. The robots are visited in the order
    ``visit`` (each r once): the grid's, so that a cell's robots share its column ranges and the
    next cell's are stepped on to (:func:`column_ranges`)."""
    within = cutoff * cutoff * (1.0 + 1e-9)
    n_robots = env.shape[0]
    for block in prange((n_robots + BLOCK - 1) // BLOCK):
        last = (np.int64(-1), np.int64(0), np.int64(0))  # robots of one cell in a row: its ranges searched once
        ranges = np.empty(6, dtype=np.int64)
        for k in range(block * BLOCK, min(n_robots, (block + 1) * BLOCK)):
            r = visit[k]
            e = env[r]
            i = robot[r]
            hx = heading[r, 0]
            hy = heading[r, 1]
            tx = 0.0
            ty = 0.0
            last = column_ranges(sorted_keys, cells, n_y, e, i, last, ranges)
            for q in range(3):
                start, stop = ranges[2 * q], ranges[2 * q + 1]
                for s in range(start, stop):
                    j = order[e, s]
                    px = positions[e, j, 0] - positions[e, i, 0]
                    py = positions[e, j, 1] - positions[e, i, 1]
                    if j == i or squared_distance(px, py) > within:
                        continue
                    d = distance(px, py)
                    if d > radius or d == 0.0:  # beyond the sensing radius, or no direction: no push
                        continue
                    nx, ny = unit(px, py, d)
                    blocks = 1.0
                    if move_speed > 0.0:
                        blocks = blocking(velocities[e, j, 0], velocities[e, j, 1], nx, ny, move_speed)
                    push = turn_gain(nx, ny, hx, hy, turn_weight(d, reach, r_s), blocks)
                    tx += push * ny
                    ty += -push * nx
            out[r, 0] = tx
            out[r, 1] = ty


@kernel
def advance(
    positions, velocities, inputs, goals, mass, dt, goal_radius, success_speed,
    new_p, new_v, goal_distance, nearest, success, finite,
):  # fmt: skip
    """One step of every env's robots (:func:`double_integrator`), as
    :meth:`cbf_marl.backends.numpy.NumpyBackend.advance`: the new state, each robot's distance
    to its goal, ``success (B,)`` (every robot within ``goal_radius`` of its goal and not faster
    than ``success_speed``) and ``finite (B,)`` (the new state is finite). When ``nearest`` is
    ``(B, N)`` (not ``(0, 0)``), also each robot's closest approach over the step
    (:func:`env_nearest_held`), in the same parallel region over envs."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    with_pairs = nearest.shape[0] > 0
    per_block = max(1, BLOCK // n_agents)  # envs a block: its scratch allocated once
    for block in prange((n_envs + per_block - 1) // per_block):
        stray = np.empty(n_agents if with_pairs else 0)  # env_nearest_held's scratch
        root = np.empty(n_agents if with_pairs else 0)
        ends = np.empty(n_agents * (n_agents - 1) // 2 if with_pairs else 0)
        cand = np.empty(n_agents if with_pairs else 0, dtype=np.int64)
        for e in range(block * per_block, min(n_envs, (block + 1) * per_block)):
            done = True
            ok = True
            for i in range(n_agents):
                px, vx = double_integrator(positions[e, i, 0], velocities[e, i, 0], inputs[e, i, 0], mass, dt)
                py, vy = double_integrator(positions[e, i, 1], velocities[e, i, 1], inputs[e, i, 1], mass, dt)
                new_p[e, i, 0] = px
                new_p[e, i, 1] = py
                new_v[e, i, 0] = vx
                new_v[e, i, 1] = vy
                g = distance(goals[e, i, 0] - px, goals[e, i, 1] - py)
                goal_distance[e, i] = g
                done = done and g <= goal_radius and distance(vx, vy) <= success_speed
                ok = ok and np.isfinite(px) and np.isfinite(py) and np.isfinite(vx) and np.isfinite(vy)
            success[e] = done
            finite[e] = ok
            if with_pairs:
                env_nearest_held(positions, velocities, inputs, mass, dt, new_p, e, nearest, stray, root, ends, cand)


def env_nearest(positions, e, out):
    """``out[e, i]``: the distance from robot i of env e to its nearest other robot, each pair
    once (``j > i``), for both robots: the smallest squared distance, then one square root per
    robot (the same value as the smallest distance, see :func:`distance`)."""
    n_agents = positions.shape[1]
    for i in range(n_agents):
        out[e, i] = np.inf
    for i in range(n_agents):
        best = out[e, i]
        for j in range(i + 1, n_agents):
            d2 = squared_distance(positions[e, j, 0] - positions[e, i, 0], positions[e, j, 1] - positions[e, i, 1])
            best = min(best, d2)
            out[e, j] = min(out[e, j], d2)
        out[e, i] = np.sqrt(best)


@kernel
def nearest(positions, out):
    """Distance from each robot to its nearest other robot, ``(B, N)``. Parallel over envs."""
    for e in prange(positions.shape[0]):
        env_nearest(positions, e, out)


def held_pair(positions, velocities, inputs, mass, dt, new_p, e, i, j, known):
    """``min(known, ...)`` of the squared closest approach of robots i and j of env e over the held
    step: the nearer end where :func:`held_monotone_minimum` settles it, else ``known`` where
    :func:`held_lower_bound` shows they stay at least ``sqrt(known)`` apart, else
    :func:`held_squared_minimum`."""
    px = positions[e, j, 0] - positions[e, i, 0]
    py = positions[e, j, 1] - positions[e, i, 1]
    vx = velocities[e, j, 0] - velocities[e, i, 0]
    vy = velocities[e, j, 1] - velocities[e, i, 1]
    ax = (inputs[e, j, 0] - inputs[e, i, 0]) / mass
    ay = (inputs[e, j, 1] - inputs[e, i, 1]) / mass
    qx = new_p[e, j, 0] - new_p[e, i, 0]
    qy = new_p[e, j, 1] - new_p[e, i, 1]
    value, settled = held_monotone_minimum(px, py, vx, vy, ax, ay, dt)
    if not settled:
        if held_lower_bound(px, py, qx, qy, ax, ay, dt) >= np.sqrt(known):
            return known
        value = held_squared_minimum(px, py, vx, vy, ax, ay, dt)
    return min(known, squared_distance(qx, qy), value)


@kernel
def held_closest(positions, velocities, inputs, mass, dt, limit, env_idx, robot_idx, out):
    """Robot ``robot_idx[k]`` of env ``env_idx[k]``: its closest approach over the held step to
    every robot j (``out[k, j]``), exact where :func:`held_lower_bound` allows it below
    ``limit``, else ``inf``; as :meth:`cbf_marl.backends.numpy.NumpyBackend.held_closest`."""
    n_agents = positions.shape[1]
    for k in prange(env_idx.shape[0]):
        e = env_idx[k]
        i = robot_idx[k]
        for j in range(n_agents):
            out[k, j] = np.inf
            if j == i:
                continue
            px = positions[e, j, 0] - positions[e, i, 0]
            py = positions[e, j, 1] - positions[e, i, 1]
            vx = velocities[e, j, 0] - velocities[e, i, 0]
            vy = velocities[e, j, 1] - velocities[e, i, 1]
            ax = (inputs[e, j, 0] - inputs[e, i, 0]) / mass
            ay = (inputs[e, j, 1] - inputs[e, i, 1]) / mass
            qx, qy = held_offset(px, py, vx, vy, ax, ay, dt)
            if held_lower_bound(px, py, qx, qy, ax, ay, dt) < limit:
                out[k, j] = np.sqrt(held_squared_minimum(px, py, vx, vy, ax, ay, dt))


def env_nearest_held(positions, velocities, inputs, mass, dt, new_p, e, out, stray, root, ends, cand):
    """``out[e, i]``: robot i's closest approach to any other robot of env e over the held step:
    the squared distances at the step's end (each pair once, kept in ``ends``), then the exact
    minimum between the samples for the pairs that may come closer (:func:`held_pair`), one square
    root per robot. A pair goes to :func:`held_pair` only where its end distance is within each
    robot's nearest end distance (``root``) plus how far the two stray during the step
    (``stray``, :func:`held_stray`), :func:`held_screen_root`: past it, :func:`held_pair` would
    return what is known, so the result is the same. Each robot's pairs are screened in a loop
    without branches (``cand`` collects them). Scratch: ``stray``, ``root``, ``cand`` ``(N,)``,
    ``ends`` ``(N (N - 1) / 2,)``."""
    n_agents = new_p.shape[1]
    for i in range(n_agents):
        out[e, i] = np.inf
        stray[i] = held_stray(velocities[e, i, 0], velocities[e, i, 1], inputs[e, i, 0], inputs[e, i, 1], mass, dt)
    for i in range(n_agents):
        start = pair_start(i, n_agents)
        best = out[e, i]
        for j in range(i + 1, n_agents):
            d2 = squared_distance(new_p[e, j, 0] - new_p[e, i, 0], new_p[e, j, 1] - new_p[e, i, 1])
            ends[start + j] = d2
            best = min(best, d2)
            out[e, j] = min(out[e, j], d2)
        out[e, i] = best
    for i in range(n_agents):
        root[i] = np.sqrt(out[e, i])
    for i in range(n_agents):
        start = pair_start(i, n_agents)
        n_c = np.int64(0)
        for j in range(i + 1, n_agents):  # no closer than either robot's nearest end distance past it
            cand[n_c] = j
            n_c += ends[start + j] <= held_screen_root(max(root[i], root[j]), stray[i] + stray[j])
        for c in range(n_c):
            j = cand[c]
            held = held_pair(positions, velocities, inputs, mass, dt, new_p, e, i, j, max(out[e, i], out[e, j]))
            out[e, i] = min(out[e, i], held)
            out[e, j] = min(out[e, j], held)
    for i in range(n_agents):
        out[e, i] = np.sqrt(out[e, i])


@kernel
def nearest_held_near(
    positions, velocities, inputs, mass, dt, new_p, cell, stray, slow, fast, n_fast, order, sorted_keys, cells, n_y,
    out,
):  # fmt: skip
    """:func:`env_nearest_held` through a grid of the step's end positions of cell size ``cell``,
    exact: ``stray (B, N)`` is how far each robot strays from its end position within the step
    (:func:`held_stray`), and a pair comes no closer than its end distance less its two strays.
    The robots that stray more than ``slow`` are each env's *fast* ones (``fast[e, :n_fast[e]]``):
    every robot checks them, and each of them checks every robot. Any other robot j outside the
    3 x 3 cells around a slow robot i ends at least ``cell`` away and so comes no closer than
    ``cell - 2 slow``; a slow robot whose closest found is farther than that (or none) scans every
    robot. The nearest end position among the candidates comes first (each candidate's end
    distance kept, so the cells are searched once), so only the pairs that end within
    :func:`held_screen_root` of it (with their own strays) have their closest approach computed."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    n_robots = n_envs * n_agents
    for block in prange((n_robots + BLOCK - 1) // BLOCK):
        cand = np.empty(n_agents, dtype=np.int64)  # robot i's candidates and their squared end distances
        gaps = np.empty(n_agents)
        last = (np.int64(-1), np.int64(0), np.int64(0))
        ranges = np.empty(6, dtype=np.int64)
        for slot in range(block * BLOCK, min(n_robots, (block + 1) * BLOCK)):
            e = slot // n_agents
            i = order[e, slot - e * n_agents]  # in the grid's order: a cell's robots share its ranges
            n_c = np.int64(0)
            last = column_ranges(sorted_keys, cells, n_y, e, i, last, ranges)
            for q in range(3):  # the nearest end position among the candidates: what is known before any minimum
                start, stop = ranges[2 * q], ranges[2 * q + 1]
                for s in range(start, stop):
                    j = order[e, s]
                    if j != i:
                        cand[n_c] = j
                        gaps[n_c] = squared_distance(new_p[e, j, 0] - new_p[e, i, 0], new_p[e, j, 1] - new_p[e, i, 1])
                        n_c += 1
            best = smallest(gaps, n_c)
            for f in range(n_fast[e]):
                j = fast[e, f]
                if j != i:
                    best = min(best, squared_distance(new_p[e, j, 0] - new_p[e, i, 0], new_p[e, j, 1] - new_p[e, i, 1]))
            root = np.sqrt(best)
            reach = cell - 2.0 * slow
            if stray[e, i] > slow or reach <= 0.0 or best > reach * reach:  # the cells may miss a closer robot
                for j in range(n_agents):
                    if j != i:
                        best, root = held_screened(
                            positions, velocities, inputs, mass, dt, new_p, stray, e, i, j, best, root
                        )  # fmt: skip
            else:
                for c in range(n_c):
                    best, root = held_screened_at(
                        positions, velocities, inputs, mass, dt, new_p, stray, e, i, cand[c], gaps[c], best, root
                    )  # fmt: skip
                for f in range(n_fast[e]):
                    j = fast[e, f]
                    if j != i:
                        best, root = held_screened(
                            positions, velocities, inputs, mass, dt, new_p, stray, e, i, j, best, root
                        )  # fmt: skip
            out[e, i] = np.sqrt(best)


def held_screened(positions, velocities, inputs, mass, dt, new_p, stray, e, i, j, known, root):
    """``(best, sqrt(best))``: :func:`held_pair` of robots i and j, or ``known`` unchanged without
    it where j ends farther from i than :func:`held_screen_root` of ``root = sqrt(known)`` with the
    pair's two strays (then the pair stays farther apart than ``root`` during the step, and
    :func:`held_pair` would return ``known``)."""
    gap = squared_distance(new_p[e, j, 0] - new_p[e, i, 0], new_p[e, j, 1] - new_p[e, i, 1])
    return held_screened_at(positions, velocities, inputs, mass, dt, new_p, stray, e, i, j, gap, known, root)


def held_screened_at(positions, velocities, inputs, mass, dt, new_p, stray, e, i, j, gap, known, root):
    """:func:`held_screened` with the pair's squared end distance ``gap`` already known."""
    if gap > held_screen_root(root, stray[e, i] + stray[e, j]):
        return known, root
    best = held_pair(positions, velocities, inputs, mass, dt, new_p, e, i, j, known)
    if best < known:
        return best, np.sqrt(best)
    return known, root


# ----- the centralized QP: a dual active-set method (Goldfarb and Idnani) per env -----

QP_ADD = 1e-11
"""The centralized solver adds a unit-scaled row violated by more than this."""
QP_INDEPENDENT = 1e-14
"""A row whose squared distance from the span of the active rows is below this is dependent."""
QP_BLOCKS = 64
"""The centralized kernels' envs (the QP's, the margin's) in this many blocks (each allocates its scratch once)."""
QP_CERTIFY = 1e-9
"""Certified optimal: no unit-scaled row violated by more, no multiplier below ``-QP_CERTIFY``
(as :data:`cbf_marl.centralized.POLISH_TOL`, which the qpsolvers path is polished to)."""


def qp_row_dot(first, second, gx, gy, k, v):
    """``a_k . v`` for row k of a centralized QP in ``x = u.reshape(2N)``: robot ``first[k]``
    has the coefficients ``(gx, gy)``, robot ``second[k]`` (``-1``: none) their opposite."""
    i = first[k]
    out = gx[k] * v[2 * i] + gy[k] * v[2 * i + 1]
    j = second[k]
    if j >= 0:
        out -= gx[k] * v[2 * j] + gy[k] * v[2 * j + 1]
    return out


def qp_row_add(first, second, gx, gy, k, t, v):
    """``v += t a_k``."""
    i = first[k]
    v[2 * i] += t * gx[k]
    v[2 * i + 1] += t * gy[k]
    j = second[k]
    if j >= 0:
        v[2 * j] -= t * gx[k]
        v[2 * j + 1] -= t * gy[k]


def qp_rows_dot(first, second, gx, gy, k, l):
    """``a_k . a_l``: the robots the two rows share, signed, times ``g_k . g_l``."""
    shared = 0.0
    if first[k] == first[l]:
        shared += 1.0
    if second[l] >= 0 and first[k] == second[l]:
        shared -= 1.0
    if second[k] >= 0 and second[k] == first[l]:
        shared -= 1.0
    if second[k] >= 0 and second[k] == second[l]:
        shared += 1.0
    if shared == 0.0:
        return 0.0
    return shared * (gx[k] * gx[l] + gy[k] * gy[l])


def qp_cholesky_row(first, second, gx, gy, active, q, chol):
    """Row ``q`` of the Cholesky factor of the Gram matrix of the rows ``active[:q + 1]``, given
    rows ``0 .. q - 1``; returns the squared pivot (``<= 0``: the new row is dependent)."""
    p = active[q]
    for a in range(q):
        s = qp_rows_dot(first, second, gx, gy, active[a], p)
        for b in range(a):
            s -= chol[q, b] * chol[a, b]
        chol[q, a] = s / chol[a, a]
    s = qp_rows_dot(first, second, gx, gy, p, p)
    for b in range(q):
        s -= chol[q, b] * chol[q, b]
    chol[q, q] = np.sqrt(max(s, 0.0))
    return s


def qp_gram_solve(chol, q, r):
    """``r <- (L L^T)^{-1} r`` for the first ``q`` entries, ``L = chol[:q, :q]``."""
    for a in range(q):
        s = r[a]
        for b in range(a):
            s -= chol[a, b] * r[b]
        r[a] = s / chol[a, a]
    for a in range(q - 1, -1, -1):
        s = r[a]
        for b in range(a + 1, q):
            s -= chol[b, a] * r[b]
        r[a] = s / chol[a, a]


def qp_drop(first, second, gx, gy, active, lam, q, l, chol):
    """Remove the ``l``-th active row (``q`` of them) and refactor the rows after it."""
    for a in range(l, q - 1):
        active[a] = active[a + 1]
        lam[a] = lam[a + 1]
    for a in range(l, q - 1):
        qp_cholesky_row(first, second, gx, gy, active, a, chol)


def qp_warm_start(first, second, gx, gy, hb, x0, x, active, lam, chol, r, q):
    """Make ``active[:q]`` (a guess, say the previous step's active rows) a start for
    :func:`qp_project`: drop rows dependent on the ones before them, then, while the KKT solve
    on the set gives a multiplier below 0, drop the most negative; ``x`` is the minimizer with the
    rows left held as equalities (multipliers ``lam[:q] >= 0``): the optimum of the QP of those
    rows alone, where the dual method may start. Returns the rows left."""
    kept = np.int64(0)
    for a in range(q):
        active[kept] = active[a]
        if qp_cholesky_row(first, second, gx, gy, active, kept, chol) > QP_INDEPENDENT:
            kept += 1
    q = kept
    while True:
        for a in range(q):
            k = active[a]
            r[a] = qp_row_dot(first, second, gx, gy, k, x0) - hb[k]
        qp_gram_solve(chol, q, r)
        l = np.int64(-1)
        lowest = 0.0
        for a in range(q):
            lam[a] = r[a]
            if r[a] < lowest:
                lowest = r[a]
                l = a
        if l < 0:
            break
        qp_drop(first, second, gx, gy, active, lam, q, l, chol)
        q -= 1
    for c in range(x0.shape[0]):
        x[c] = x0[c]
    for a in range(q):
        qp_row_add(first, second, gx, gy, active[a], -lam[a], x)
    return q


def qp_project(first, second, gx, gy, hb, m, x0, x, active, lam, chol, r, w, slack0, near, max_iter, q):
    """``min 1/2 |x - x0|^2  s.t.  a_k . x <= hb_k`` (unit rows ``k < m``): the dual
    active-set method of Goldfarb and Idnani (Math. Programming 27, 1983) with the identity
    Hessian, then the KKT solve on the final active set. Returns ``(code, q)``: code 0 the
    multipliers are >= 0 (to :data:`QP_CERTIFY`; with every row held at ``x``, which the caller
    checks, ``x`` is certified optimal), 1 the rows are empty (the method's certificate),
    3 not certified within ``max_iter`` steps; ``active[:q]``/``lam[:q]`` the active rows and
    their multipliers.

    Start at ``x0`` (or, given ``q > 0`` rows ``active[:q]``, at :func:`qp_warm_start`'s point);
    add the most violated row p, stepping ``x`` along the part of ``-a_p``
    orthogonal to the active rows while every multiplier stays >= 0 (a multiplier that reaches
    0 drops its row first), until row p holds. The objective rises at every step, so
    ``|x - x0|`` only grows: a row whose slack at ``x0`` exceeds it holds, and only the rows
    within ``reach`` (``near[:n_near]``) are scanned, the list rebuilt when ``|x - x0|`` passes it.
    """
    n = x0.shape[0]
    for k in range(m):
        slack0[k] = hb[k] - qp_row_dot(first, second, gx, gy, k, x0)
    if q > 0:
        q = qp_warm_start(first, second, gx, gy, hb, x0, x, active, lam, chol, r, q)
    else:
        for c in range(n):
            x[c] = x0[c]
    reach = -1.0
    n_near = np.int64(0)
    steps = np.int64(0)
    while True:
        moved = 0.0
        for c in range(n):
            moved += (x[c] - x0[c]) ** 2
        moved = np.sqrt(moved)
        if moved > reach:  # every row within twice the distance moved (at least 1) of binding at x0
            reach = max(2.0 * moved, 1.0)
            n_near = np.int64(0)
            for k in range(m):
                if slack0[k] <= reach:
                    near[n_near] = k
                    n_near += 1
        p = np.int64(-1)
        worst = -QP_ADD
        for s in range(n_near):
            k = near[s]
            value = hb[k] - qp_row_dot(first, second, gx, gy, k, x)
            if value < worst:
                worst = value
                p = k
        if p < 0:
            break
        lam_p = 0.0
        while True:  # step until row p holds (full step) or a multiplier reaches 0 (drop)
            steps += 1
            if steps > max_iter:
                return 3, q
            for a in range(q):
                r[a] = qp_rows_dot(first, second, gx, gy, active[a], p)
            qp_gram_solve(chol, q, r)
            for c in range(n):
                w[c] = 0.0
            qp_row_add(first, second, gx, gy, p, 1.0, w)
            for a in range(q):
                qp_row_add(first, second, gx, gy, active[a], -r[a], w)
            ww = 0.0
            for c in range(n):
                ww += w[c] * w[c]
            t1 = np.inf
            l = np.int64(-1)
            for a in range(q):
                if r[a] > 0.0 and lam[a] / r[a] < t1:
                    t1 = lam[a] / r[a]
                    l = a
            violation = qp_row_dot(first, second, gx, gy, p, x) - hb[p]
            t2 = violation / ww if ww > QP_INDEPENDENT else np.inf
            if l < 0 and t2 == np.inf:
                return 1, q
            t = min(t1, t2)
            if t2 < np.inf:
                for c in range(n):
                    x[c] -= t * w[c]
            for a in range(q):
                lam[a] -= t * r[a]
            lam_p += t
            if t2 <= t1:
                active[q] = p
                lam[q] = lam_p
                qp_cholesky_row(first, second, gx, gy, active, q, chol)
                q += 1
                break
            qp_drop(first, second, gx, gy, active, lam, q, l, chol)
            q -= 1
    # the KKT solve on the active set: x = x0 - sum lam_a a_a with every active row held
    for a in range(q):
        k = active[a]
        r[a] = qp_row_dot(first, second, gx, gy, k, x0) - hb[k]
    qp_gram_solve(chol, q, r)
    for c in range(n):
        x[c] = x0[c]
    for a in range(q):
        lam[a] = r[a]
        qp_row_add(first, second, gx, gy, active[a], -r[a], x)
    for a in range(q):
        if lam[a] < -QP_CERTIFY:
            return 3, q
    return 0, q  # the caller checks every row at x (the other half of the certificate)


@kernel
def centralized_qp(
    positions, velocities, u_nom, t_c, t_gain, sampled, gamma, r_s, mass, radius, lim_a, lim_b, max_iter,
    warm_keys, warm_count, u_out, code, max_violation, margin, n_rows, n_active, env_margin,
):  # fmt: skip
    """The centralized QP of every env (:mod:`cbf_marl.centralized`): the pair rows (10) of the
    pairs within ``radius`` and the limit rows, scaled as :func:`cbf_marl.centralized.pair_rows`
    and its matrix, projected onto by :func:`qp_project`. Outputs per env: ``u_out``, ``code``
    (0 certified optimal, else left to the caller), the largest unit-scaled violation, each
    robot's lowest (10) over its pairs at ``u_out``, its pair rows and its active pair rows;
    where ``env_margin`` has length B (else ``(0,)``), the env's lowest (10) at ``u_out`` over
    the pairs within ``radius`` (:func:`kept_pairs_margin`, from the frames the rows were built
    from: :func:`centralized_margin`'s value without a second frame per pair).

    ``warm_keys (B, 2N + 1)``/``warm_count (B,)`` (or ``(0, 0)``/``(0,)``: none): each env's
    active rows to start from, by key (pair (i, j): ``i N + j``; robot i's k-th limit row:
    ``N^2 + i K + k``), overwritten with the final active rows (none where not certified)."""
    n_envs, n_agents = positions.shape[0], positions.shape[1]
    warm = warm_keys.shape[0] > 0
    n_lim = lim_b.shape[0]
    n = 2 * n_agents
    n_all = n_agents * (n_agents - 1) // 2
    size = n_all + n_agents * n_lim
    n_blocks = min(n_envs, QP_BLOCKS)
    with_margin = env_margin.shape[0] > 0
    for block in prange(n_blocks):  # scratch once per block of envs, not per env
        first = np.empty(size, dtype=np.int64)
        second = np.empty(size, dtype=np.int64)
        gx = np.empty(size)
        gy = np.empty(size)
        hb = np.empty(size)
        scale = np.empty(size)
        key = np.empty(size, dtype=np.int64)
        x0 = np.empty(n)
        x = np.empty(n)
        active = np.empty(n + 1, dtype=np.int64)
        lam = np.empty(n + 1)
        chol = np.empty((n + 1, n + 1))
        r = np.empty(n + 1)
        w = np.empty(n)
        slack0 = np.empty(max(size, 1))
        near = np.empty(max(size, 1), dtype=np.int64)
        pairs = np.empty((7, n_all))  # each pair's frame (env_pair_terms)
        for e in range(block, n_envs, n_blocks):
            env_pair_terms(positions, velocities, e, t_c, sampled, pairs)
            for k in range(n_all):  # every pair's scaled row, in one loop the compiler vectorizes
                ax, ay = input_gain(pairs[2, k], pairs[3, k], t_gain, mass)
                s = np.sqrt(2.0) * distance(ax, ay)
                bound = pair_condition(
                    pairs[1, k], pairs[2, k], pairs[3, k], pairs[4, k], pairs[5, k], 0.0, 0.0, pairs[6, k],
                    t_c, t_gain, gamma, r_s, mass,
                )  # fmt: skip
                gx[k] = ax / s
                gy[k] = ay / s
                hb[k] = bound / s
                scale[k] = s
            m = np.int64(0)
            for i in range(n_agents):  # the pairs within the radius, in order (every pair: in place)
                start = pair_start(i, n_agents)
                for j in range(i + 1, n_agents):
                    k = start + j
                    if pairs[0, k] > radius:
                        continue
                    first[m] = i
                    second[m] = j
                    gx[m] = gx[k]
                    gy[m] = gy[k]
                    hb[m] = hb[k]
                    scale[m] = scale[k]
                    key[m] = i * n_agents + j
                    m += 1
            n_pair_rows = m
            for i in range(n_agents):
                for k in range(n_lim):
                    first[m] = i
                    second[m] = -1
                    gx[m] = lim_a[k, 0]
                    gy[m] = lim_a[k, 1]
                    hb[m] = lim_b[k]
                    scale[m] = 1.0
                    key[m] = n_agents * n_agents + i * n_lim + k
                    m += 1
            for i in range(n_agents):
                x0[2 * i] = u_nom[e, i, 0]
                x0[2 * i + 1] = u_nom[e, i, 1]
            q = np.int64(0)
            if warm:  # the rows of the warm set that exist now, in key order
                for a in range(warm_count[e]):
                    k = np.searchsorted(key[:m], warm_keys[e, a])
                    if k < m and key[k] == warm_keys[e, a]:
                        active[q] = k
                        q += 1
            if m == 0:
                code[e] = 0
                for c in range(n):
                    x[c] = x0[c]
            else:
                result, q = qp_project(
                    first, second, gx, gy, hb, m, x0, x, active, lam, chol, r, w, slack0, near, max_iter, q
                )
                code[e] = result
            worst = 0.0
            for i in range(n_agents):
                u_out[e, i, 0] = x[2 * i]
                u_out[e, i, 1] = x[2 * i + 1]
                margin[e, i] = np.inf
                n_rows[e, i] = 0
                n_active[e, i] = 0
            for k in range(m):
                excess = qp_row_dot(first, second, gx, gy, k, x) - hb[k]
                worst = max(worst, excess)
                if k < n_pair_rows:
                    i = first[k]
                    j = second[k]
                    value = -excess * scale[k]
                    bound = hb[k] * scale[k]
                    margin[e, i] = min(margin[e, i], value)
                    margin[e, j] = min(margin[e, j], value)
                    n_rows[e, i] += 1
                    n_rows[e, j] += 1
                    if abs(value) <= ACTIVE * (1.0 + abs(bound)):
                        n_active[e, i] += 1
                        n_active[e, j] += 1
            max_violation[e] = worst
            if worst > QP_CERTIFY:  # the rows' half of the certificate (qp_project checked the multipliers)
                code[e] = 3
            if with_margin:
                env_margin[e] = kept_pairs_margin(pairs, u_out, e, t_c, t_gain, sampled, gamma, r_s, mass, radius)
            if warm:
                warm_count[e] = q if code[e] == 0 else 0
                for a in range(q):
                    warm_keys[e, a] = key[active[a]]


# ----- the relax fallback: damped Newton on each robot without a solution -----


def relax_value(ax, ay, bb, m, weight, ux, uy, u0x, u0y):
    """The relax objective ``F`` at ``u`` of unit rows ``k < m`` (in order, as the numpy path)."""
    f, _, _, _, _, _ = relax_start(ux, uy, u0x, u0y)
    for k in range(m):
        f = relax_penalty(f, relax_excess(ax[k], ay[k], bb[k], ux, uy, True), weight)
    return f


def relax_rows(ax, ay, bb, m, weight, u0x, u0y):
    """The minimiser of ``|u - u0|^2 + weight sum_{k < m} max(0, a_k . u - b_k)^2`` (unit rows):
    :meth:`cbf_marl.backends.numpy.NumpyBackend.relax`'s damped Newton, step for step (a row
    that does not apply adds exactly nothing there, so leaving it out gives the same bits)."""
    ux = u0x
    uy = u0y
    for _ in range(RELAX_ITERATIONS):
        f, g0, g1, h00, h01, h11 = relax_start(ux, uy, u0x, u0y)
        for k in range(m):
            excess = relax_excess(ax[k], ay[k], bb[k], ux, uy, True)
            f = relax_penalty(f, excess, weight)
            g0, g1, h00, h01, h11 = relax_row(ax[k], ay[k], excess, weight, g0, g1, h00, h01, h11)
        d0, d1 = newton_2x2(h00, h01, h11, g0, g1)
        slope = g0 * d0 + g1 * d1
        size = 1.0
        first = RELAX_HALVINGS - 1
        for h in range(RELAX_HALVINGS):
            trial = relax_value(ax, ay, bb, m, weight, ux + size * d0, uy + size * d1, u0x, u0y)
            if trial <= f + ARMIJO * size * slope:
                first = h
                break
            if h < RELAX_HALVINGS - 1:
                size *= 0.5
        nx = ux + size * d0
        ny = uy + size * d1
        same = first == 0
        for k in range(m):
            if not same:
                break
            before = relax_excess(ax[k], ay[k], bb[k], ux, uy, True) > 0.0
            after = relax_excess(ax[k], ay[k], bb[k], nx, ny, True) > 0.0
            same = before == after
        tiny = max(abs(d0), abs(d1)) <= 1e-15 * (1.0 + max(abs(ux), abs(uy)))
        ux = nx
        uy = ny
        if same or tiny:
            break
    return ux, uy


@kernel
def relax(u0, a_hat, b_hat, mask, weight, u_out):
    """:func:`relax_rows` of each robot's rows ``(R, M, 2)``, ``(R, M)``, ``mask``."""
    n_robots, n_cols = mask.shape
    for block in prange((n_robots + BLOCK - 1) // BLOCK):
        ax = np.empty(n_cols)
        ay = np.empty(n_cols)
        bb = np.empty(n_cols)
        for r in range(block * BLOCK, min(n_robots, (block + 1) * BLOCK)):
            m = take_rows(a_hat, b_hat, mask, r, ax, ay, bb)
            u_out[r, 0], u_out[r, 1] = relax_rows(ax, ay, bb, m, weight, u0[r, 0], u0[r, 1])
