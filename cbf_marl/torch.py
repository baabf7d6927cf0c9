"""The shield on torch tensors (CPU or CUDA), and a differentiable safety layer.

The formulas are the library's own: every function of :mod:`cbf_marl._formulas` and every
scheme's right-hand side (:mod:`cbf_marl.schemes`) runs here as it stands, its code object
re-bound to globals in which the four numpy functions it calls (``maximum``, ``minimum``,
``sqrt``, ``any``) are torch's (:data:`F`). So the rows on tensors are the same definition as
the numpy and numba ones, not a copy; the glue around them (relative states, masks, the exact
projection's enumeration) is written once here, batched over envs and robots with no Python
loop over either.

* :func:`pair_rows`, :func:`limit_rows`, :func:`project`, :func:`filter_inputs`: the shield's
  pipeline on ``(B, N, 2)`` tensors, on their device, float64 by default (float32 allowed:
  agreement with the float64 reference to about 1e-4 relative, stated in docs/adapters.md).
* :class:`SafetyLayer`: the filter as an ``nn.Module`` with gradients of the filtered input with
  respect to the nominal input and the state, by implicit differentiation of the projection's
  KKT conditions on its active set (docs/adapters.md, "A differentiable safety layer").
* ``compute="torch"`` (:class:`cbf_marl.backends.torch.TorchBackend`) runs the shield's rows and
  exact projection through these functions.
"""

from __future__ import annotations

import types
from typing import NamedTuple

import numpy as np

from cbf_marl import _formulas, schemes
from cbf_marl.errors import InvalidArgumentError, MissingDependencyError
from cbf_marl.params import CBFParams

try:
    import torch
    from torch import nn
except ImportError as error:  # pragma: no cover - torch is in the train extra
    raise MissingDependencyError("cbf_marl.torch needs torch", extra="train") from error

__all__ = [
    "F", "SafetyLayer", "SafetyOutput", "all_rows", "brake_within", "filter_inputs", "limit_rows", "lowest_h",
    "obstacle_rows", "pair_rows", "project", "rhs", "solve_rows",
]  # fmt: skip


def _tensor(x):
    return x if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=torch.float64)


class _TorchUfuncs:
    """The numpy functions the formulas call, on tensors (a python float becomes a 0-d tensor,
    which torch takes beside a tensor on any device)."""

    @staticmethod
    def maximum(a, b):
        return torch.maximum(_tensor(a), _tensor(b))

    @staticmethod
    def minimum(a, b):
        return torch.minimum(_tensor(a), _tensor(b))

    @staticmethod
    def sqrt(a):
        """The square root (of squared lengths, never negative), with gradient 0 at 0 where
        torch's is infinite (the formulas use a length that may be 0 only where a factor 0
        discards it, and 0 times infinity would be NaN)."""
        a = _tensor(a)
        positive = a > 0
        return torch.where(positive, torch.sqrt(torch.where(positive, a, torch.ones_like(a))), torch.zeros_like(a))

    @staticmethod
    def any(a):
        return bool(torch.any(_tensor(a)))


def _rebind(functions: dict, extra_globals: dict) -> dict:
    """Each function of ``functions`` with its code run against ``extra_globals`` (which the
    re-bound functions themselves join, so they call one another)."""
    space = dict(extra_globals)
    for name, function in functions.items():
        space[name] = types.FunctionType(function.__code__, space, name, function.__defaults__, function.__closure__)
    return space


def _formula_functions(module) -> dict:
    return {
        name: value
        for name, value in vars(module).items()
        if isinstance(value, types.FunctionType) and value.__module__ == module.__name__
    }


_SPACE = _rebind(_formula_functions(_formulas), {**vars(_formulas), "np": _TorchUfuncs})
F = types.SimpleNamespace(**{name: _SPACE[name] for name in _formula_functions(_formulas)})
"""Every function of :mod:`cbf_marl._formulas`, running on tensors (the same code objects)."""

_RHS = _rebind(
    {spec.name: spec.rhs for spec in schemes.all_schemes()},
    {**vars(schemes), **{name: _SPACE[name] for name in _formula_functions(_formulas)}, "np": _TorchUfuncs},
)


def rhs(scheme: str):
    """The right-hand side of ``scheme``'s rows (:mod:`cbf_marl.schemes`), running on tensors."""
    return _RHS[schemes.get(scheme).name]


def _stack(x, y):
    return torch.stack([_tensor(x), _tensor(y)], dim=-1)


def _check_state(**tensors) -> tuple[torch.device, torch.dtype]:
    """One device and one floating dtype for every tensor, shapes ``(..., N, 2)``: else one clear error."""
    devices = {name: t.device for name, t in tensors.items()}
    dtypes = {name: t.dtype for name, t in tensors.items()}
    for name, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise InvalidArgumentError(f"{name} must be a torch tensor, got {type(t).__name__}")
        if t.ndim < 2 or t.shape[-1] != 2:
            raise InvalidArgumentError(f"{name} must have shape (..., N, 2), got {tuple(t.shape)}")
        if not t.is_floating_point():
            raise InvalidArgumentError(f"{name} must be a floating tensor, got {t.dtype}")
    if len(set(devices.values())) > 1 or len(set(dtypes.values())) > 1:
        got = ", ".join(f"{name} {t.dtype} on {t.device}" for name, t in tensors.items())
        raise InvalidArgumentError(f"tensors must share one device and dtype, got {got}")
    shapes = {name: tuple(t.shape) for name, t in tensors.items()}
    if len(set(shapes.values())) > 1:
        raise InvalidArgumentError(f"tensors must have one shape (..., N, 2), got {shapes}")
    first = next(iter(tensors.values()))
    return first.device, first.dtype


def sensed_rows(p_rel, v_rel, v_self, mask, scheme: str, params: CBFParams):
    """``(a (..., N, M, 2), b (..., N, M))`` of ``scheme`` from relative states ``(..., N, M, 2)``
    (the tensors' twin of :func:`cbf_marl.backends.numpy.scheme_rows`, on the same formulas;
    ``b`` zero where masked; no coincident pair where ``mask``)."""
    t_c, t_gain, sampled, gamma, r_s, mass = params.terms()
    zero = torch.zeros((), dtype=p_rel.dtype, device=p_rel.device)
    # masked pairs get a harmless stand-in, p = (1, 0) and v = 0 (finite values and gradients
    # everywhere: a square root at 0 has none), and their rows are zeroed after
    px, py = torch.where(mask, p_rel[..., 0], zero + 1.0), torch.where(mask, p_rel[..., 1], zero)
    vx, vy = torch.where(mask, v_rel[..., 0], zero), torch.where(mask, v_rel[..., 1], zero)
    d = F.distance(px, py)
    nx, ny = F.unit(px, py, d)
    d, nx, ny, bend = F.frame(px, py, vx, vy, d, nx, ny, t_c, sampled)
    b = rhs(scheme)(d, nx, ny, vx, vy, v_self[..., :, None, 0], v_self[..., :, None, 1], bend, t_c, gamma, r_s)
    a = (2.0 * t_gain / mass) * _stack(nx, ny)
    return torch.where(mask[..., None], a, zero), torch.where(mask, b, zero)


def pair_rows(positions, velocities, params: CBFParams, scheme: str = "asymmetric", radius: float | None = None):
    """Every robot's pair rows from the true state ``(B, N, 2)`` (every other robot, or those
    within ``radius``): ``(a (B, N, N, 2), b (B, N, N), mask (B, N, N))``. Coincident robots
    (closer than :data:`~cbf_marl._formulas.COINCIDENT`) get no row (no direction exists)."""
    p_rel = positions[..., None, :, :] - positions[..., :, None, :]
    v_rel = velocities[..., None, :, :] - velocities[..., :, None, :]
    n = positions.shape[-2]
    with torch.no_grad():  # which pairs have rows: no gradient
        d = F.distance(p_rel[..., 0], p_rel[..., 1])
        mask = ~torch.eye(n, dtype=torch.bool, device=positions.device) & (d >= _formulas.COINCIDENT)
        if radius is not None:
            mask = mask & (d <= radius)
    a, b = sensed_rows(p_rel, v_rel, velocities, mask, scheme, params)
    return a, b, mask


def limit_rows(limit, velocities, params: CBFParams, speed_limit: bool = True):
    """The rows of an input limit (:class:`~cbf_marl.sources.InputLimit` or
    :class:`~cbf_marl.sources.RobotInputLimits`) and, with ``speed_limit``, its speed rows
    (:class:`~cbf_marl.sources.SpeedLimit`, on the damped velocity): ``(a (B, N, K, 2), b (B, N, K))``."""
    normals, offsets = limit.offsets(velocities.shape[-2])
    a = torch.as_tensor(normals, dtype=velocities.dtype, device=velocities.device)
    c = torch.as_tensor(offsets, dtype=velocities.dtype, device=velocities.device)
    batch = velocities.shape[:-1]
    a_rows = a.expand(*batch, *a.shape)
    b_rows = c.expand(*batch, a.shape[0])
    if not speed_limit:
        return a_rows, b_rows
    keep = params.keep * velocities
    b_speed = F.speed_row_bound(a[:, 0], a[:, 1], c, keep[..., 0, None], keep[..., 1, None], params.brake_gain,
                                params.speed_gain)  # fmt: skip
    return torch.cat([a_rows, a_rows], dim=-2), torch.cat([b_speed, b_rows], dim=-1)


def _line_interval(fx, fy, tx, ty, a, b, rows, slack):
    """The interval ``[t_lo, t_hi]`` of the line ``f + t (tx, ty)`` (``(R,)`` each) that the rows
    ``a (R, K, 2)``, ``b (R, K)`` where ``rows (R, K)`` leave, and whether it is non-empty
    (:func:`cbf_marl.backends.numpy._line_interval` on tensors)."""
    inf = torch.tensor(float("inf"), dtype=a.dtype, device=a.device)
    alpha, beta = F.line_cut(a[..., 0], a[..., 1], b, fx[:, None], fy[:, None], tx[:, None], ty[:, None])
    parallel = alpha.abs() <= _formulas.PARALLEL
    ratio = beta / torch.where(parallel, torch.ones_like(alpha), alpha)
    t_hi = torch.where(rows & (alpha > _formulas.PARALLEL), ratio, inf).amin(dim=-1)
    t_lo = torch.where(rows & (alpha < -_formulas.PARALLEL), ratio, -inf).amax(dim=-1)
    blocked = (rows & parallel & (beta < -slack[:, None])).any(dim=-1)
    return t_lo, t_hi, ~blocked & (t_lo <= t_hi + slack)


def lowest_h(positions, velocities, params: CBFParams):
    """``(B, N)`` each robot's smallest ECBF (8), ``d + T_c v_ij . n - r_s``, over its pairs
    (``inf`` alone): :func:`cbf_marl.cbf.lowest_h` on tensors, through the same formula."""
    p_rel = positions[..., None, :, :] - positions[..., :, None, :]
    v_rel = velocities[..., None, :, :] - velocities[..., :, None, :]
    eye = torch.eye(positions.shape[-2], dtype=torch.bool, device=positions.device)
    px = torch.where(eye, torch.ones_like(p_rel[..., 0]), p_rel[..., 0])  # self-pairs: any direction, left out
    py = torch.where(eye, torch.zeros_like(p_rel[..., 1]), p_rel[..., 1])
    d = F.distance(px, py)
    nx, ny = F.unit(px, py, d)
    _, barrier = F.drift_and_barrier(d, nx, ny, v_rel[..., 0], v_rel[..., 1], 0.0, params.t_c, params.r_s)
    return torch.where(eye, torch.full_like(barrier, float("inf")), barrier).amin(dim=-1)


def obstacle_rows(positions, velocities, circles, segments, box, params: CBFParams, r_o: float):
    """Every robot's row for every static obstacle: discs ``circles (K, 3)``, segments
    ``(L, 4)``, then the four walls of ``box`` (4 numbers, or empty), with clearance ``r_o``:
    ``(a (B, N, rows, 2), b (B, N, rows))`` with unit normals, the tensors' twin of
    :func:`cbf_marl.backends.numpy.obstacle_rows` on the same formulas
    (:meth:`cbf_marl.sources.Obstacles.rows`' arithmetic)."""
    t_c, t_gain, sampled, gamma, r_s, mass = params.terms()
    like = {"dtype": positions.dtype, "device": positions.device}
    circles, segments = (torch.as_tensor(np.asarray(x, dtype=np.float64), **like) for x in (circles, segments))
    px, py = positions[..., 0, None], positions[..., 1, None]
    vix, viy = velocities[..., 0, None], velocities[..., 1, None]
    parts = []
    if len(circles):
        ex, ey, d, bend = F.circle_frame(circles[:, 0] - px, circles[:, 1] - py, vix, viy, t_c, sampled)
        clearance = r_o + circles[:, 2]
        parts.append((ex, ey, F.obstacle_row(ex, ey, d, vix, viy, bend, t_c, t_gain, gamma, clearance, mass)[2]))
    if len(segments):
        ax, ay, bx, by = segments[:, 0] - px, segments[:, 1] - py, segments[:, 2] - px, segments[:, 3] - py
        ex, ey, d, bend = F.segment_frame(ax, ay, bx, by, vix, viy, t_c, sampled)
        parts.append((ex, ey, F.obstacle_row(ex, ey, d, vix, viy, bend, t_c, t_gain, gamma, r_o, mass)[2]))
    if len(box):  # left, bottom, right, top: the outward normal and the distance to each wall
        x0, y0, x1, y1 = (float(x) for x in box)
        shape = (*positions.shape[:-1], 4)
        ex = torch.tensor([-1.0, 0.0, 1.0, 0.0], **like).expand(shape)
        ey = torch.tensor([0.0, -1.0, 0.0, 1.0], **like).expand(shape)
        d = torch.cat([px - x0, py - y0, x1 - px, y1 - py], dim=-1)
        parts.append((ex, ey, F.obstacle_row(ex, ey, d, vix, viy, 0.0, t_c, t_gain, gamma, r_o, mass)[2]))
    a = torch.stack([torch.cat([part[k] for part in parts], dim=-1) for k in (0, 1)], dim=-1)
    return a, torch.cat([part[2] for part in parts], dim=-1) / (t_gain / mass)


def project(u0, a, b, mask):
    """Each robot's exact projection of ``u0 (R, 2)`` onto its polygon ``{a . u <= b}`` of unit
    rows ``a (R, K, 2)``, ``b (R, K)`` where ``mask (R, K)``: ``(u (R, 2), found (R,))``, with
    ``found`` False where the polygon is empty (``u`` then the last point tried).

    Seidel's incremental method as :func:`cbf_marl.backends.numpy.project_incremental` runs it:
    while a row is violated at ``u``, take the most violated, project ``u0`` onto its line and
    clip to the interval the rows taken so far leave there (an empty interval: an empty
    polygon). Each pass works on the robots still going, all at once (usually one to three
    passes); the test compares it with the numpy path's brute-force enumeration."""
    n_robots, n_rows = b.shape
    largest_b = torch.where(mask, b.abs(), torch.zeros_like(b)).amax(dim=-1) if n_rows else u0[:, 0] * 0
    # the geometry's round-off allowance, scaled to the dtype's precision (float32: 2^29 times float64's)
    slack = F.round_off(u0[:, 0], u0[:, 1], largest_b) * (torch.finfo(u0.dtype).eps / torch.finfo(torch.float64).eps)
    u = u0.clone()
    found = torch.ones(n_robots, dtype=torch.bool, device=u0.device)
    taken = torch.zeros_like(mask)
    todo = torch.arange(n_robots, device=u0.device)
    for _ in range(n_rows):
        a_t, b_t, m_t, u_t = a[todo], b[todo], mask[todo], u[todo]
        excess = torch.where(m_t, F.violation(a_t[..., 0], a_t[..., 1], b_t, u_t[:, None, 0], u_t[:, None, 1]),
                             torch.full_like(b_t, -float("inf")))  # fmt: skip
        worst, k = excess.max(dim=-1)
        going = worst > slack[todo]
        if not bool(going.any()):
            break
        todo, k = todo[going], k[going]
        a_k = a[todo, k]
        fx, fy = F.foot(a_k[:, 0], a_k[:, 1], b[todo, k], u0[todo, 0], u0[todo, 1])
        tx, ty = -a_k[:, 1], a_k[:, 0]
        t_lo, t_hi, ok = _line_interval(fx, fy, tx, ty, a[todo], b[todo], taken[todo], slack[todo])
        t = F.clip_to_interval(t_lo, t_hi)
        u[todo] = torch.stack([fx + t * tx, fy + t * ty], dim=-1)
        taken[todo, k] = True
        found[todo[~ok]] = False
        todo = todo[ok]
        if todo.numel() == 0:
            break
    return torch.where(found[:, None], u, u0), found


def unit_rows(a, b, mask):
    """Rows scaled to unit normals (rows with a zero normal are masked out): ``(a_hat, b_hat, mask)``."""
    size = F.distance(a[..., 0], a[..., 1])  # (the shim's square root has gradient 0 at 0)
    usable = mask & (size.detach() > 0)
    scale = torch.where(usable, size, torch.ones_like(size))
    return a / scale[..., None], b / scale, usable


def all_rows(positions, velocities, params, scheme, limit=None, speed_limit=True, radius=None, obstacles=None):
    """Every robot's unit rows in the shield's order: its pair rows, the obstacles' rows, then
    (with ``limit``) the speed rows and the limit's: ``(a (B, N, K, 2), b (B, N, K), mask)``."""
    a, b, mask = pair_rows(positions, velocities, params, scheme, radius)
    extra = []
    if obstacles is not None:  # a cbf_marl.sources.Obstacles
        box = () if obstacles.box is None else obstacles.box
        extra.append(obstacle_rows(positions, velocities, obstacles.circles, obstacles.segments, box, params,
                                   obstacles.clearance(params)))  # fmt: skip
    if limit is not None:
        extra.append(limit_rows(limit, velocities, params, speed_limit))
    for a_x, b_x in extra:
        a, b = torch.cat([a, a_x], dim=-2), torch.cat([b, b_x], dim=-1)
        mask = torch.cat([mask, torch.ones(b_x.shape, dtype=torch.bool, device=b.device)], dim=-1)
    return unit_rows(a, b, mask)


class SafetyOutput(NamedTuple):
    """What :func:`filter_inputs` returns: ``u (B, N, 2)`` the filtered inputs, ``feasible (B, N)``
    (the robot's polygon was not empty), and the unit rows ``a (B, N, K, 2)``, ``b (B, N, K)``,
    ``mask (B, N, K)`` they came from."""

    u: torch.Tensor
    feasible: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    mask: torch.Tensor


def filter_inputs(
    positions,
    velocities,
    u_nominal,
    params: CBFParams,
    *,
    scheme: str = "asymmetric",
    limit=None,
    speed_limit: bool = True,
    radius: float | None = None,
    obstacles=None,
    on_infeasible: str = "brake",
    tol: float = 1e-6,
) -> SafetyOutput:
    """Every robot's decentralized CBF QP on tensors ``(B, N, 2)``, on their device: the pair
    rows of ``scheme``, the rows of ``obstacles`` (a :class:`~cbf_marl.sources.Obstacles`), then
    (with ``limit``) the speed rows and the limit's rows, then the exact projection of
    ``u_nominal``. A robot whose polygon is empty gets ``on_infeasible``'s input: ``"brake"``
    (Theorem 2's ``-brake_gain v``, scaled onto the limit) or ``"nominal"`` (the least-violation
    ``"relax"`` is the numpy path's: ``compute="torch"`` runs it there). A polygon that is empty
    but not by more than ``tol`` (unit rows) counts as a solution, as in :func:`cbf_marl.qp.solve`,
    and its robot gets the projection onto the rows relaxed by ``tol`` (the numpy path relaxes
    them by just what they need: the two differ by at most ``tol``)."""
    _check_state(positions=positions, velocities=velocities, u_nominal=u_nominal)
    if on_infeasible not in ("brake", "nominal"):
        raise InvalidArgumentError(f"on_infeasible must be 'brake' or 'nominal' on tensors, got {on_infeasible!r}")
    a, b, mask = all_rows(positions, velocities, params, scheme, limit, speed_limit, radius, obstacles)
    u, found = solve_rows(u_nominal, velocities, a, b, mask, params, limit, on_infeasible, tol)
    return SafetyOutput(u, found, a, b, mask)


def solve_rows(u_nominal, velocities, a, b, mask, params: CBFParams, limit=None, on_infeasible="brake", tol=1e-6):
    """``(u (B, N, 2), found (B, N))``: every robot's exact projection of ``u_nominal`` onto its
    unit rows ``a (B, N, K, 2)``, ``b``, ``mask`` (:func:`all_rows`), a polygon empty by at most
    ``tol`` relaxed by ``tol``, and ``on_infeasible``'s input for the robots left without one."""
    shape, k = u_nominal.shape, b.shape[-1]
    u0, a, b, mask = u_nominal.reshape(-1, 2), a.reshape(-1, k, 2), b.reshape(-1, k), mask.reshape(-1, k)
    u, found = project(u0, a, b, mask)
    if tol > 0 and not bool(found.all()):  # empty by at most tol: the polygon relaxed by tol
        retry = torch.nonzero(~found)[:, 0]
        u_r, found_r = project(u0[retry], a[retry], b[retry] + tol, mask[retry])
        u, found = u.clone(), found.clone()
        u[retry] = torch.where(found_r[:, None], u_r, u[retry])
        found[retry] = found_r
    if not bool(found.all()):
        fallback = u0 if on_infeasible == "nominal" else brake_within(velocities.reshape(-1, 2), params, limit)
        u = torch.where(found[:, None], u, fallback)
    return u.reshape(shape), found.reshape(shape[:-1])


def brake_within(velocities, params: CBFParams, limit=None):
    """Theorem 2's brake input ``-brake_gain v`` of ``velocities (..., N, 2)``, scaled onto the
    input limit where it leaves it (:func:`~cbf_marl._formulas.scale_into`, with its gradient:
    the scale moves with ``v``)."""
    brake = -params.brake_gain * velocities
    if limit is None:
        return brake
    flat = brake.reshape(-1, 2)
    sx, sy = F.scale_into(flat[:, 0], flat[:, 1], _worst(limit, flat))
    return torch.stack([sx, sy], dim=-1).reshape(brake.shape)


def _worst(limit, u):
    """``max_k n_k . u / c_k`` of ``u (R, 2)`` (robot-major over the limit's robots)."""
    normals, offsets = limit.offsets()
    a = torch.as_tensor(normals, dtype=u.dtype, device=u.device)
    c = torch.as_tensor(offsets, dtype=u.dtype, device=u.device)
    ratio = (u @ a.T) / c if c.ndim == 1 else (u.reshape(-1, c.shape[0], 2) @ a.T / c).reshape(-1, a.shape[0])
    return ratio.amax(dim=-1)


class SafetyLayer(nn.Module):
    """The decentralized CBF filter as a differentiable layer: ``u = layer(positions,
    velocities, u_nominal)`` on ``(B, N, 2)`` tensors, with gradients of ``u`` with respect to
    all three.

    The forward pass solves every robot's QP exactly (:func:`filter_inputs`, no gradient), reads
    its active rows at the solution (within :data:`~cbf_marl._formulas.ACTIVE`), and recomputes
    the solution from them with autograd on: ``u = u0`` with none; ``u0`` projected onto the
    row's line with one; the two lines' crossing with two (the KKT conditions on the active
    set, solved in closed form). So the gradient is the implicit derivative of the projection
    (zero with respect to ``u_nominal`` at a vertex; the tangent projector on an edge). Where a
    robot has no solution its input is the fallback's: ``"brake"`` (default, gradient that of
    ``-brake_gain v`` with respect to ``v``, none with respect to ``u_nominal``) or
    ``"nominal"``. At a degenerate point (a row active with a zero multiplier, or three rows
    through one vertex) the gradient is one of the one-sided derivatives.

    Args:
        params: the CBF parameters (a sampling ``dt`` for the discrete-time rows).
        scheme: a registered scheme (default ``"asymmetric"``).
        limit: an input limit (:class:`~cbf_marl.sources.InputLimit`), or None.
        speed_limit: with ``limit``, keep the speed rows (Theorem 2-U).
        radius: a sensing radius (m), or None (every robot).
        obstacles: static obstacles (:class:`~cbf_marl.sources.Obstacles`), or None.
        on_infeasible: ``"brake"`` or ``"nominal"``.
    """

    def __init__(self, params: CBFParams, scheme: str = "asymmetric", *, limit=None, speed_limit: bool = True,
                 radius: float | None = None, obstacles=None, on_infeasible: str = "brake"):  # fmt: skip
        super().__init__()
        if not isinstance(params, CBFParams):
            raise InvalidArgumentError(f"params must be a CBFParams, got {type(params).__name__}")
        if on_infeasible not in ("brake", "nominal"):
            raise InvalidArgumentError(
                f"on_infeasible must be 'brake' or 'nominal' in the layer, got {on_infeasible!r}"
            )
        self.params, self.scheme = params, schemes.get(scheme).name
        self.limit, self.speed_limit, self.radius, self.on_infeasible = limit, speed_limit, radius, on_infeasible
        self.obstacles = obstacles

    def solve(self, positions, velocities, u_nominal) -> SafetyOutput:
        """The filtered inputs with gradients, and the rows and feasibility they came from."""
        _check_state(positions=positions, velocities=velocities, u_nominal=u_nominal)
        a, b, mask = all_rows(
            positions, velocities, self.params, self.scheme, self.limit, self.speed_limit, self.radius, self.obstacles
        )  # fmt: skip  (once, with their gradients)
        with torch.no_grad():  # the exact solution, on the same rows
            u_star, found = solve_rows(u_nominal.detach(), velocities.detach(), a.detach(), b.detach(), mask,
                                       self.params, self.limit, self.on_infeasible)  # fmt: skip
        u = _active_set_solution(u_star, u_nominal, a, b, mask)
        if not bool(found.all()):
            brake = brake_within(velocities, self.params, self.limit)
            fallback = u_nominal if self.on_infeasible == "nominal" else brake
            u = torch.where(found[..., None], u, fallback)
        return SafetyOutput(u, found, a, b, mask)

    def forward(self, positions, velocities, u_nominal):
        return self.solve(positions, velocities, u_nominal).u


def _active_set_solution(u_star, u0, a, b, mask):
    """``u`` recomputed with autograd from the active rows at the exact solution ``u_star``:
    none (``u0``), one (``u0`` projected onto its line) or two (the lines' crossing; with more,
    the two most violated at ``u0``, if their normals are not parallel)."""
    with torch.no_grad():
        gap = F.violation(a[..., 0], a[..., 1], b, u_star[..., None, 0], u_star[..., None, 1])
        active = mask & (gap.abs() <= _formulas.ACTIVE * (1.0 + b.abs()))
        excess = F.violation(a[..., 0], a[..., 1], b, u0[..., None, 0], u0[..., None, 1])
        order = torch.where(active, excess, torch.full_like(excess, -float("inf"))).argsort(dim=-1, descending=True)
        first, second = order[..., :1], order[..., 1:2] if a.shape[-2] > 1 else order[..., :1]
        count = active.sum(dim=-1)
    a1, b1 = a.gather(-2, first[..., None].expand(*first.shape, 2))[..., 0, :], b.gather(-1, first)[..., 0]
    a2, b2 = a.gather(-2, second[..., None].expand(*second.shape, 2))[..., 0, :], b.gather(-1, second)[..., 0]
    det = F.cross2(a1[..., 0], a1[..., 1], a2[..., 0], a2[..., 1])
    vertex = (count >= 2) & (det.detach().abs() > 1e-9)
    edge = (count >= 1) & ~vertex
    fx, fy = F.foot(a1[..., 0], a1[..., 1], b1, u0[..., 0], u0[..., 1])
    det = torch.where(vertex, det, torch.ones_like(det))
    cx = (b1 * a2[..., 1] - b2 * a1[..., 1]) / det
    cy = (a1[..., 0] * b2 - a2[..., 0] * b1) / det
    crossing, on_edge = torch.stack([cx, cy], dim=-1), torch.stack([fx, fy], dim=-1)
    return torch.where(vertex[..., None], crossing, torch.where(edge[..., None], on_edge, u0))
