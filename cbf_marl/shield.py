"""The CBF safety layer on the batched engine: sense, build rows, solve every QP, step.

:class:`CBFShield` maps what the robots sense and the policy's actions (``u_nom``) to safe
inputs for every robot of every env at once. :class:`ShieldedEngine` couples it to a
:class:`~cbf_marl.engine.RendezvousEngine` and keeps episode statistics
(:class:`~cbf_marl.stats.ShieldStats`); its :meth:`~ShieldedEngine.step` is the only place a
shielded step happens. The PettingZoo env (and so :class:`~cbf_marl.wrappers.SafetyFilter`),
the SB3 VecEnv and the experiments all step through it.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import warnings
from collections.abc import Sequence

import numpy as np

from cbf_marl import backends, cbf, centralized, qp, schemes
from cbf_marl import liveness as liveness_module
from cbf_marl import sources as sources_module
from cbf_marl._formulas import violation
from cbf_marl._validation import check_choice, check_count, check_number, check_positive, check_tolerance
from cbf_marl.backends.base import FallbackPolicy, WarmStart
from cbf_marl.cbf import Constraints, norm
from cbf_marl.engine import RendezvousEngine, Sensed, StepResult
from cbf_marl.errors import GuaranteeWarning, InvalidArgumentError
from cbf_marl.params import CBFParams
from cbf_marl.report import ShieldReport, fallback_codes
from cbf_marl.sources import Source
from cbf_marl.stats import ShieldStats

__all__ = [
    "BROADCAST_CERTIFICATE",
    "CENTRALIZED",
    "CERTIFICATE_SCHEMES",
    "SHARED_CERTIFICATE",
    "CBFShield",
    "ShieldOutput",
    "ShieldedEngine",
    "filter_schemes",
    "step_report",
]

CENTRALIZED = "centralized"
"""The scheme name of the centralized QP (:mod:`cbf_marl.centralized`): not decentralized."""


SHARED_CERTIFICATE = "shared_certificate"
"""The scheme whose rows split every pair's slack evenly around the least-effort joint input, which
every robot computes from the same sensed swarm (no messages; docs/liveness.md, "A shared certificate")."""
BROADCAST_CERTIFICATE = "broadcast_certificate"
"""The same split around the centralized QP's solution for the reference inputs every robot
broadcasts (one round of messages a step, none lost; docs/liveness.md, "One round of messages")."""
CERTIFICATE_SCHEMES = (SHARED_CERTIFICATE, BROADCAST_CERTIFICATE)


def filter_schemes() -> tuple[str, ...]:
    """Schemes a filter accepts: ``"none"`` (actions pass unchanged, still measured), every
    registered (decentralized) scheme, the two shared-certificate splits and ``"centralized"``
    (one QP per env, the reference)."""
    return ("none", *schemes.names(), *CERTIFICATE_SCHEMES, CENTRALIZED)


def sampled_params(params: CBFParams, dt: float, discrete_time: bool) -> CBFParams:
    """``params`` for a filter whose inputs are held over ``dt``: the sampled-data rows (10-D)
    when ``discrete_time`` (the library's default), the paper's continuous-time rows when False.

    Raises :class:`~cbf_marl.errors.InvalidArgumentError` for a non-bool ``discrete_time``, or
    when the proof of (10-D) does not cover ``dt`` (``dt <= T_c`` and ``gamma dt <= 1``)."""
    if not isinstance(discrete_time, (bool, np.bool_)):
        raise InvalidArgumentError(f"discrete_time must be True or False, got {discrete_time!r}")
    if not discrete_time:
        return params.continuous
    try:
        return params.replace(dt=dt)
    except InvalidArgumentError as error:
        raise InvalidArgumentError(f"{error}; pass discrete_time=False for the paper's continuous-time rows") from None


def noise_margin(params: CBFParams, eps_p: float, eps_v: float) -> float:
    """How much a pair's condition (10-D) measured with position noise ``eps_p`` and velocity
    noise ``eps_v`` (each a bound on the length) can exceed the true one along a fixed frame,
    as a distance: ``eps_p + (T_c + 1/gamma) eps_v`` (the condition's value changes by at most
    ``gamma eps_p + (1 + gamma T_c) eps_v``)."""
    return eps_p + (params.t_c + 1.0 / params.gamma) * eps_v


def _check_noise_bound(noise_bound) -> tuple[float, float]:
    try:
        values = np.asarray(noise_bound, dtype=float) if np.ndim(noise_bound) == 1 else None
    except (TypeError, ValueError):
        values = None
    if values is None or values.shape != (2,) or not np.isfinite(values).all() or (values < 0).any():
        raise InvalidArgumentError(
            f"noise_bound must be (eps_p, eps_v): two finite numbers >= 0 (m, m/s), got {noise_bound!r}"
        )
    return float(values[0]), float(values[1])


class ShieldOutput:
    """One filtered step for every robot of every env.

    Attributes:
        u: ``(B, N, 2)`` inputs to apply.
        u_nominal: ``(B, N, 2)`` the policy's actions.
        result: the :class:`~cbf_marl.qp.QPResult` (feasibility, violation, status, ...).
        margin: ``(B, N)`` decentralized margin ``min_j (b_ij - a_ij . u_i)`` with the applied
            input (``+inf`` for a robot with no rows); under ``"centralized"``, the robot's
            lowest (10) over its pairs.
        correction: ``(B, N)`` ``|u - u_nom|`` (computed on first use).
        fallback_used: ``(B, N)`` bool, robots whose input came from ``on_infeasible``.
        constraints: the rows the robots used (including input-limit rows); built on first
            use when the compiled path did not need them (under ``"centralized"``: the
            ``measure_scheme`` rows, for reference).
    """

    reference: centralized.CentralizedResult | None = None
    """The centralized QP's result when the scheme is ``"centralized"``."""
    u_reference: np.ndarray | None = None
    """``(B, N, 2)`` what the QP was asked for when a liveness method changed it (else None:
    the policy's actions, :attr:`u_nominal`)."""
    clipped: np.ndarray | None = None
    """``(B, N)`` robots whose fallback input left ``u_max``'s limit and was scaled onto it
    (None: none this step)."""
    centralized_margin: np.ndarray | None = None
    """``(B,)`` each env's lowest (10) over its pairs (within the sensing radius) with ``u`` on
    the true state, when the compiled shield computed it with the inputs (at most 64 robots);
    else None, and :class:`ShieldedEngine` computes it."""

    def __init__(self, u, u_nominal, result, margin, fallback_used, constraints=None, build=None):
        self.u = u
        self.u_nominal = u_nominal
        self.result = result
        self.margin = margin
        self.fallback_used = fallback_used
        self._constraints = constraints
        self._build = build

    @functools.cached_property
    def correction(self) -> np.ndarray:
        return norm(self.u - self.u_nominal)

    _certify = None  # how :attr:`certified` is computed, set by the shield (None: not known)

    @functools.cached_property
    def certified(self) -> np.ndarray | None:
        """``(B, N)`` bool: Theorem 2's certificate held for the robot this step, on what it
        sensed: its brake input ``-brake_gain v_i`` satisfied every one of its rows (within
        ``tol``), so the state was where the theorem guarantees a solution (False: a condition
        was left, e.g. a pair outside its safe set, a speed outside the speed set, or a scheme
        the brake does not certify). Computed on first use (from the rows where the back end
        did not give it with the step)."""
        return None if self._certify is None else self._certify()

    @property
    def constraints(self) -> Constraints:
        if self._constraints is None:
            self._constraints = self._build()
        return self._constraints


class CBFShield:
    """Every robot's decentralized CBF QP, batched over robots and envs.

    A shield is configuration only (no state, no reference to an env), so it copies, pickles
    and travels to worker processes as it is.

    Args:
        scheme: a registered scheme (:mod:`cbf_marl.schemes`): ``"asymmetric"`` (42, default),
            ``"symmetric"`` (17), ``"speed_ratio"`` (44)-(45); ``"shared_certificate"`` (every
            pair's slack split evenly around the least-effort joint input, which every robot
            computes from the whole swarm's exact state: always feasible in the safe set, no
            cruise limit, no messages) or ``"broadcast_certificate"`` (the same around the
            centralized QP's solution for the reference inputs every robot broadcasts, one round
            of messages a step); ``"centralized"``; or ``"none"`` (actions pass
            unchanged; rows of ``measure_scheme`` are still built, solved and reported, for baselines).
        params: CBF parameters.
        solver: ``"exact"`` or a qpsolvers back end (see :func:`cbf_marl.qp.solve`).
        tol: no-solution threshold (>= 0).
        on_infeasible: ``"relax"``, ``"brake"``, ``"nominal"`` or ``"raise"``.
        neighbors: None (every robot, as the paper), a sensing radius (m, on sensed distances)
            or a bool mask ``(B, N, N)``.
        u_max: input limit ``|u_i| <= u_max`` as extra rows (a 16-gon inscribed in the disc,
            :class:`~cbf_marl.sources.InputLimit`, the last source), or an ``InputLimit``
            (``InputLimit(box=(ax, ay))``: ``|u_x| <= ax``, ``|u_y| <= ay``), or one value per
            robot (a team of different robots, :class:`~cbf_marl.sources.RobotInputLimits`). Every input the filter
            outputs stays inside it: a fallback's input that leaves it is scaled onto it
            (counted in :attr:`ShieldOutput.clipped`); ``on_infeasible="raise"`` raises instead.
        speed_limit: with ``u_max``, also keep each robot's speed where Theorem 2's brake input
            is inside the limit (:class:`~cbf_marl.sources.SpeedLimit`, before the limit):
            then a brake-certified split (asymmetric, need_share) has a solution within the
            limit at every state of the safe set (Theorem 2-U, docs/guarantees.md), at the
            price of a top speed ``u_max cos(pi/16) / brake_gain``; a start faster than that is
            an :class:`~cbf_marl.errors.UnsafeStateError`. False: the limit alone (no scheme
            guaranteed feasible). Default True.
        sources: more constraint sources (:mod:`cbf_marl.sources`: :class:`~cbf_marl.sources.StateSource`
            and :class:`~cbf_marl.sources.SharedSource` objects) whose rows every robot's QP
            keeps beside its pair rows; their rows come after the pair rows, in this order.
        measure_scheme: the rows reported under ``scheme="none"``.
        cost_every: every this many steps of each env (from its first), solve the centralized
            QP on the same state on the side (not applied) and record the cost of
            decentralization (:class:`~cbf_marl.stats.ShieldStats`); 0 (default) never.
        liveness: a liveness method (:mod:`cbf_marl.liveness`): ``"none"`` (default, the paper's
            filter), ``"right_hand"``, ``"roundabout"`` or ``"detour"``: it changes only the
            reference input each QP is asked for, never a row, so every guarantee of the scheme
            holds as without it.
        dt: the sampling period of the inputs' zero-order hold, s, for the sampled-data rows
            (10-D) that keep every pair at least ``r_s`` apart between samples too
            (docs/guarantees.md; needs ``dt <= T_c`` and ``gamma dt <= 1``); None (default)
            keeps ``params.dt`` (None: the paper's continuous-time rows (10)).
        intervention_penalty: ``lam >= 0``: every robot's reward loses ``lam |u - u_nom|^2``, the
            squared correction the shield made to its action, so a policy can learn to need the
            shield less (a shield-aware reward); 0 (default) leaves the task's reward as it is.
        predict_delay: with an env whose commands reach the robots ``control_delay`` steps
            late, build every robot's rows on the state its command will meet (the present
            state advanced by the commands in flight, :meth:`~cbf_marl.engine.RendezvousEngine.ahead`)
            instead of the present one: then Theorem 2-D (and 2-O, 2-U) holds as without the
            delay (Theorem 2-K, docs/guarantees.md). It assumes each robot knows the commands in
            flight of the robots it has rows for (its own, and its neighbours' by one message a
            step or a common estimator). Default False: the paper's filter, rows on the present
            state. The shielded step reads it; a :class:`CBFShield` called directly filters the
            :class:`~cbf_marl.engine.Sensed` it is given.
        noise_bound: ``(eps_p, eps_v)``, a bound on the sensing noise of each relative position
            (m) and velocity (m/s) a robot measures (the scenario's ``noise="bounded"``): every
            pair row is built for ``r_s + eps_p + (T_c + 1/gamma) eps_v``, by which one robot's
            measured pair condition can exceed the true one along its frame (docs/guarantees.md,
            "Noise"). A measured envelope, not a theorem: the two robots of a pair measure
            different frames. None (default): rows on the measurement as it is.
        field_of_view: degrees in (0, 360] (None: every direction): robot i senses robot j only
            within the sector of that angle about its direction of motion (a robot at rest
            senses every direction). Responsibility rule: where i senses j and j cannot sense i
            (i judges it from j's sensed velocity), i takes the whole pair condition, assuming j
            brakes: its row becomes ``a_ij . u <= b_ij + b_ji - a_ji . u_j^brake``. Every QP keeps
            a solution in the safe set (the brake input satisfies the new row); the pair
            condition holds where the unseeing robot pushes toward i no more than its brake input
            would (docs/guarantees.md, "Field of view"). Rows and QP on the composed path.
        frame_velocity: a velocity ``w`` every robot of an env knows, m/s: ``(wx, wy)`` (a
            formation's commanded velocity), or ``"mean"``, each env's mean velocity this step
            (one broadcast per env and step, from whoever sees every robot: not decentralized).
            The rows are built in the frame moving at ``w`` (each robot's own velocity taken as
            ``v_i - w``, relative velocities unchanged), so a pair's two rows still add up to
            twice (10-D) and the certificate is the brake toward ``w``, ``-K (v_i - w)``: a
            brake-certified split (asymmetric, need_share) keeps a solution in the safe set, for
            any ``w``, changing or not, and its cruise limit holds for speeds relative to ``w``, so
            a file moving at ``w`` is free (docs/liveness.md, "Beyond the brake certificate").
            None (default): the paper's frame, ``w = 0``. Not with ``u_max``, obstacles or
            ``field_of_view`` (their certificates are the brake in the ground frame). Rows and QP
            on the composed path. The centralized QP's rows depend only on relative states, so it
            is the same in every frame (under ``"none"`` the measured rows take the frame).
        compute: ``"auto"`` (compiled kernels when numba is installed), ``"numpy"`` (the
            reference: no compiled code at all) or ``"numba"``. With ``"numba"``, solver
            ``"exact"``, a scheme other than ``"none"`` and ``neighbors`` None or a radius, rows
            and QP run fused in one kernel; otherwise rows come from numpy and the QP from
            :func:`cbf_marl.qp.solve` with the same ``compute``.
    """

    predict_delay = False  # a shield pickled before the option existed predicts nothing
    frame_velocity = None  # ... and builds its rows in the ground frame

    def __init__(
        self,
        scheme: str = "asymmetric",
        params: CBFParams | None = None,
        *,
        solver: str = "exact",
        tol: float = 1e-6,
        on_infeasible: str = "relax",
        neighbors: float | np.ndarray | None = None,
        u_max: float | Sequence[float] | sources_module.InputLimit | sources_module.RobotInputLimits | None = None,
        measure_scheme: str = "asymmetric",
        cost_every: int = 0,
        liveness: str = "none",
        dt: float | None = None,
        intervention_penalty: float = 0.0,
        compute: str = "auto",
        sources: Sequence[Source] | None = None,
        speed_limit: bool = True,
        predict_delay: bool = False,
        noise_bound: tuple[float, float] | None = None,
        field_of_view: float | None = None,
        frame_velocity=None,
    ):
        self.scheme = check_choice("scheme", scheme, filter_schemes())
        self.measure_scheme = schemes.get(measure_scheme).name
        if not isinstance(params, CBFParams):
            raise InvalidArgumentError(f"params must be a CBFParams, got {type(params).__name__}")
        self.params = params if dt is None else params.replace(dt=dt)
        self.noise_bound = None
        if noise_bound is not None:
            self.noise_bound = _check_noise_bound(noise_bound)
            self.params = self.params.replace(r_s=self.params.r_s + noise_margin(self.params, *self.noise_bound))
        self.intervention_penalty = check_number("intervention_penalty", intervention_penalty, minimum=0.0)
        if self.scheme == CENTRALIZED:
            self.solver = centralized.check_solver(solver)
        else:
            self.solver = qp.check_solver(solver)
        self.cost_every = check_count("cost_every", cost_every, 0, "steps; 0: never")
        self.tol = check_tolerance(tol)
        self.on_infeasible = qp.check_fallback(on_infeasible)
        if isinstance(neighbors, np.ndarray):
            if neighbors.dtype != bool or neighbors.ndim not in (2, 3) or neighbors.shape[-1] != neighbors.shape[-2]:
                raise InvalidArgumentError(
                    "neighbors: a mask must be a bool array (N, N) or (B, N, N), "
                    f"got dtype {neighbors.dtype} and shape {neighbors.shape}"
                )
        elif neighbors is not None:
            check_positive("neighbors (sensing radius)", neighbors)
        self.neighbors = neighbors
        limits = (sources_module.InputLimit, sources_module.RobotInputLimits)
        if u_max is not None and not isinstance(u_max, limits):
            u_max = sources_module.RobotInputLimits(u_max) if np.ndim(u_max) else check_positive("u_max", u_max)
        self.u_max = u_max
        if not isinstance(speed_limit, (bool, np.bool_)):
            raise InvalidArgumentError(f"speed_limit must be True or False, got {speed_limit!r}")
        self.speed_limit = bool(speed_limit) and self.u_max is not None
        if not isinstance(predict_delay, (bool, np.bool_)):
            raise InvalidArgumentError(f"predict_delay must be True or False, got {predict_delay!r}")
        self.predict_delay = bool(predict_delay)
        limit: tuple[Source, ...] = ()
        if self.u_max is not None:
            bound = u_max if isinstance(u_max, limits) else sources_module.InputLimit(u_max)
            limit = (sources_module.SpeedLimit(bound), bound) if self.speed_limit else (bound,)
        self._set_sources(sources_module.check_sources(sources) + limit)
        self._check_radius()
        self.policy = FallbackPolicy(self.on_infeasible, self.tol, qp.RELAX_WEIGHT, self.params.brake_gain)
        """What a robot without a solution gets (:class:`~cbf_marl.backends.base.FallbackPolicy`)."""
        self.backend = backends.resolve(compute)
        self.compute = self.backend.name
        self.liveness = liveness_module.get(liveness).name
        if self.scheme == "none" and self.liveness != "none":
            raise InvalidArgumentError(f"liveness {liveness!r} needs a filter: scheme 'none' passes actions unchanged")
        self.field_of_view = None
        if field_of_view is not None:
            self.field_of_view = check_number("field_of_view", field_of_view, minimum=0.0, strict=True)
            if self.field_of_view > 360.0 or self.scheme == CENTRALIZED:
                raise InvalidArgumentError(
                    f"field_of_view must be in (0, 360] degrees, for a decentralized scheme; got {field_of_view!r}"
                    f" with scheme {self.scheme!r}"
                )
        self.frame_velocity = None
        if frame_velocity is not None:
            self.frame_velocity = _check_frame_velocity(frame_velocity, self)
        if self.scheme in CERTIFICATE_SCHEMES:
            _check_shared_certificate(self)
        self.fused = (  # rows and QP in one pass of the back end, where it has one
            solver == "exact" and self.scheme not in ("none", CENTRALIZED, *CERTIFICATE_SCHEMES)
            and not isinstance(neighbors, np.ndarray) and self.field_of_view is None and self.frame_velocity is None
        )  # fmt: skip

    @property
    def row_scheme(self) -> str:
        """The scheme whose per-robot rows are built (``measure_scheme`` when ``scheme`` is
        ``"none"`` or ``"centralized"``; the shared certificates shift the symmetric rows)."""
        if self.scheme in CERTIFICATE_SCHEMES:
            return "symmetric"
        return self.measure_scheme if self.scheme in ("none", CENTRALIZED) else self.scheme

    @property
    def dt(self) -> float | None:
        """The sampling period the rows are built for (``params.dt``), or None: continuous time."""
        return self.params.dt

    @property
    def radius(self) -> float | None:
        """The sensing radius, or None (every robot, or a mask)."""
        return None if self.neighbors is None or isinstance(self.neighbors, np.ndarray) else float(self.neighbors)

    def input_bound(self, n_agents: int) -> np.ndarray:
        """``(N,)`` the largest ``|u|`` each robot's input limit admits (``inf`` without one)."""
        bound = self._limit
        if bound is None:
            return np.full(n_agents, np.inf)
        if isinstance(bound, sources_module.RobotInputLimits):
            bound.offsets(n_agents)  # one value per robot, or an error naming u_max
            return bound.largest_each()
        return np.full(n_agents, bound.largest)

    def _check_radius(self) -> None:
        """Warn (:class:`~cbf_marl.errors.GuaranteeWarning`) when a sensing radius is below what
        Theorem 2-R needs with the speed rows (:meth:`~cbf_marl.sources.SpeedLimit.sensing_radius`)."""
        speed = next((s for s in self.sources if isinstance(s, sources_module.SpeedLimit)), None)
        if speed is None or self.radius is None:
            return
        needed = speed.sensing_radius(self.params)
        if self.radius < needed:
            warnings.warn(
                f"neighbors: a sensing radius of {self.radius:g} m is below the {needed:.4g} m that Theorem 2-R "
                f"needs with {speed.limit.label} (r_s + 2 v_max (T_c + dt) + u_max dt^2 / m): a robot first "
                "sensed inside it may already be outside the safe set",
                GuaranteeWarning,
                stacklevel=3,
            )

    def _set_sources(self, sources: tuple[Source, ...]) -> None:
        self.sources = sources
        """The sources of every robot's rows after its pair rows (``u_max``'s input limit last)."""
        limits = [s for s in sources if isinstance(s, (sources_module.InputLimit, sources_module.RobotInputLimits))]
        self._limit = limits[-1] if limits else None
        """The input limit every output keeps (``u_max``'s, or one given in ``sources``), or None."""
        self._shared = sources_module.shared_rows(sources)
        self._has_own = any(isinstance(x, sources_module.StateSource) for x in sources)

    def with_sources(self, extra: Sequence[Source]) -> CBFShield:
        """A copy of this shield that keeps the rows of ``extra`` too (after its own sources,
        before ``u_max``'s input limit)."""
        twin = copy.copy(self)
        kinds = (sources_module.InputLimit, sources_module.RobotInputLimits, sources_module.SpeedLimit)
        limit = tuple(s for s in self.sources if isinstance(s, kinds))
        own = tuple(s for s in self.sources if not isinstance(s, kinds))
        twin._set_sources(own + sources_module.check_sources(extra) + limit)
        if twin.frame_velocity is not None:
            _check_frame_velocity(twin.frame_velocity, twin)
        return twin

    def reference(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        u_nominal: np.ndarray,
        warm: WarmStart | None = None,
        on_infeasible: str | None = None,
        env_margin: bool = False,
    ) -> centralized.CentralizedResult:
        """The centralized QP of every env on the true state ``(B, N, 2)`` (what
        ``scheme="centralized"`` applies and ``cost_every`` measures against), started from
        ``warm`` (the back end's ``warm_start``; speed only) when given; ``on_infeasible``
        (default the shield's) what an env without a solution gets; ``env_margin``: with each
        env's lowest (10) at its input (``CentralizedResult.env_margin``)."""
        if isinstance(self.neighbors, np.ndarray):
            raise InvalidArgumentError("neighbors: the centralized QP takes a sensing radius or None, not a mask")
        solver = self.solver if self.scheme == CENTRALIZED else centralized.DEFAULT_SOLVER
        own = (
            sources_module.own_rows(self.sources, positions, velocities, self.params, self.backend)
            if self._has_own
            else None
        )
        return centralized.solve(
            u_nominal, positions, velocities, self.params, radius=self.radius,
            limit_rows=self._shared, solver=solver, tol=self.tol,
            on_infeasible=self.on_infeasible if on_infeasible is None else on_infeasible,
            compute=self.backend, warm=warm, own_rows=own, env_margin=env_margin,
        )  # fmt: skip

    def constraints(self, sensed: Sensed, u_nominal: np.ndarray | None = None) -> Constraints:
        """Every robot's rows from what it senses: its pair rows, then every source's.
        ``u_nominal (B, N, 2)``: the reference inputs the robots broadcast, which
        ``scheme="broadcast_certificate"``'s rows need (no other scheme reads it)."""
        return self._rows(sensed, certificate=self._certificate(sensed, u_nominal))

    def _certificate(
        self, sensed: Sensed, u_reference: np.ndarray | None, warm: WarmStart | None = None
    ) -> np.ndarray | None:
        """``(B, N, 2)`` the joint input the rows of a shared-certificate scheme are split around
        (None for every other scheme): the centralized QP of every env for zero inputs (the least
        effort: coasting where it is safe) or, ``"broadcast_certificate"``, for the broadcast
        reference inputs. Where the QP has no solution (outside the safe set) its least violation.
        ``warm``: where the joint QP starts (speed only)."""
        if self.scheme not in CERTIFICATE_SCHEMES:
            return None
        if sensed.p_noise is not None:
            raise InvalidArgumentError(
                f"scheme {self.scheme!r} needs every robot to sense the same exact state, and the env's sensing has "
                "noise (each robot would compute its own certificate)"
            )
        if self.scheme == BROADCAST_CERTIFICATE:
            if u_reference is None:
                raise InvalidArgumentError(
                    "scheme 'broadcast_certificate': the rows need the reference inputs the robots broadcast "
                    "(u_nominal), got None"
                )
        else:
            u_reference = np.zeros_like(sensed.positions)
        return self.reference(sensed.positions, sensed.velocities, u_reference, warm, on_infeasible="relax").u

    def _rows(
        self,
        sensed: Sensed,
        env_idx: np.ndarray | None = None,
        robot_idx: np.ndarray | None = None,
        own=None,
        certificate: np.ndarray | None = None,
    ):
        """The rows of every robot (dense layout, ``(B, N, M)``), or of the robots
        ``(env_idx[r], robot_idx[r])`` only (``(R, M)``): the one builder of the composed path.
        ``certificate``: the shared certificate's joint input (dense layout only).
        Pair rows of :attr:`row_scheme` from what each robot senses, then the state sources' rows
        (``own``, every robot's, when the caller has them; else :func:`cbf_marl.sources.own_rows`),
        then the shared sources' rows."""
        n_agents = sensed.v_self.shape[-2]
        if env_idx is None:
            p_rel, v_rel, v_self, self_index = sensed.p_rel, sensed.v_rel, sensed.v_self, None
            mask = np.broadcast_to(~np.eye(n_agents, dtype=bool), p_rel.shape[:-1])
            if isinstance(self.neighbors, np.ndarray):
                mask = np.broadcast_to(self.neighbors, p_rel.shape[:-1]) & mask
        else:
            rows_r = np.arange(env_idx.size)
            positions, velocities = sensed.positions[env_idx], sensed.velocities[env_idx]
            p_rel = positions - positions[rows_r, robot_idx][:, None]
            v_self = velocities[rows_r, robot_idx]
            v_rel = velocities - v_self[:, None]
            if sensed.p_noise is not None:
                p_rel = p_rel + sensed.p_noise[env_idx, robot_idx]
                v_rel = v_rel + sensed.v_noise[env_idx, robot_idx]
            mask = np.ones(p_rel.shape[:-1], dtype=bool)
            mask[rows_r, robot_idx] = False
            if isinstance(self.neighbors, np.ndarray):
                full = np.broadcast_to(self.neighbors, (*sensed.positions.shape[:-2], n_agents, n_agents))
                mask &= full[env_idx, robot_idx]
            self_index = robot_idx
        if self.radius is not None:
            mask = mask & (cbf.norm(p_rel) <= self.radius)
        v_frame = v_self if self.frame_velocity is None else v_self - self._frame(sensed, env_idx)
        rows = cbf.rows(
            p_rel, v_rel, v_frame, mask, scheme=self.row_scheme, params=self.params, on_coincident="fixed",
            self_index=self_index, compute=self.backend,
        )  # fmt: skip
        if self.field_of_view is not None:
            rows = self._field_of_view(rows, p_rel, v_rel, v_self, mask)
        if certificate is not None:
            assert env_idx is None, "a shared certificate's rows come in the dense layout"
            rows = around_certificate(rows, certificate)
        if self._has_own:
            if own is None:
                own = sources_module.own_rows(
                    self.sources, sensed.positions, sensed.velocities, self.params, self.backend
                )
            assert own is not None
            if env_idx is not None:
                own = type(own)(own.a[env_idx, robot_idx], own.b[env_idx, robot_idx], own.mask[env_idx, robot_idx])
            rows = rows.append(own.a, own.b, own.mask)
        if self._shared is not None:
            rows = rows.append(*self._shared)
        return rows

    def _frame(self, sensed: Sensed, env_idx: np.ndarray | None) -> np.ndarray:
        """The frame's velocity broadcast to the rows' robots: ``(2,)``, or with ``"mean"`` each
        env's mean velocity, ``(B, 1, 2)`` (``(R, 2)`` for the robots ``env_idx``)."""
        if not isinstance(self.frame_velocity, str):
            return self.frame_velocity
        mean = sensed.velocities.mean(axis=-2, keepdims=True)
        return mean if env_idx is None else mean[env_idx, 0]

    def _field_of_view(self, rows: Constraints, p_rel, v_rel, v_self, mask) -> Constraints:
        """The pair rows under :attr:`field_of_view` (``(..., M)`` candidates of each row robot):
        only the neighbours the robot senses, and the whole condition of the pairs whose other
        robot cannot sense it (its row as this robot estimates it, mirrored, at its brake input)."""
        half = np.cos(np.radians(self.field_of_view) / 2.0)
        d = norm(p_rel)
        n = p_rel / np.where(d > 0.0, d, 1.0)[..., None]
        v_own = np.broadcast_to(v_self[..., None, :], p_rel.shape)
        v_other = v_own + v_rel  # each neighbour's velocity as the robot senses it
        own_sees = _sees(v_own, n, half)
        one_sided = mask & own_sees & ~_sees(v_other, -n, half)
        flat = (-1, 1, 2)
        mirror = cbf.rows(
            (-p_rel).reshape(flat), (-v_rel).reshape(flat), v_other.reshape(-1, 2), one_sided.reshape(-1, 1),
            scheme=self.row_scheme, params=self.params, on_coincident="fixed", compute=self.backend,
        )  # fmt: skip
        a_other = mirror.a.reshape(p_rel.shape)
        brake_other = cbf.brake_input(v_other, self.params)
        whole = rows.b + mirror.b.reshape(mask.shape) - np.einsum("...k,...k->...", a_other, brake_other)
        kept = mask & own_sees
        return Constraints(
            a=np.where(kept[..., None], rows.a, 0.0), b=np.where(one_sided, whole, np.where(kept, rows.b, 0.0)),
            mask=kept, brake=rows.brake, row_norm=rows.row_norm,
        )  # fmt: skip

    def _solve(self, u_nominal: np.ndarray, rows: Constraints) -> qp.QPResult:
        return qp.solve(
            u_nominal, rows, solver=self.solver, tol=self.tol, on_infeasible=self.on_infeasible, compute=self.backend
        )

    def __call__(self, sensed: Sensed, u_nominal: np.ndarray, warm: WarmStart | None = None) -> ShieldOutput:
        """Filter ``u_nominal (B, N, 2)`` given ``sensed``: every robot's QP is asked for the
        liveness method's reference input (the policy's action under ``"none"``); the
        correction is measured from the policy's action. ``warm``: where the centralized QP
        starts (``scheme="centralized"``, or a shared certificate's joint QP; speed only)."""
        u_ref = liveness_module.reference(self.liveness, sensed, u_nominal, self.params, self.radius, self.backend)
        out = self._filter(sensed, u_ref, warm)
        if self._limit is not None and self.scheme not in ("none", CENTRALIZED) and out.fallback_used.any():
            self._bound(out, sensed)
        if u_ref is not u_nominal:
            out.u_nominal, out.u_reference = u_nominal, u_ref
        return out

    def _bound(self, out: ShieldOutput, sensed: Sensed) -> None:
        """Scale the fallbacks' inputs that leave the input limit onto it (never a silent excess),
        and redo what depends on them: the margins of those robots (their rows only) and, where
        the back end computed it, their envs' (10)."""
        u, clipped = self._limit.clip(out.u, out.fallback_used)
        if not clipped.any():
            return
        env_idx, robot_idx = np.nonzero(clipped)
        margin = out.margin.copy()
        margin[env_idx, robot_idx] = _margin(self._rows(sensed, env_idx, robot_idx), u[env_idx, robot_idx])
        out.u, out.clipped, out.margin = u, clipped, margin
        out.__dict__.pop("correction", None)
        if out.centralized_margin is not None:
            out.centralized_margin = self._env_margin(out.centralized_margin.copy(), sensed, u, env_idx)

    def _env_margin(self, env_margin: np.ndarray, sensed: Sensed, u: np.ndarray, env_idx: np.ndarray) -> np.ndarray:
        """``env_margin (B,)`` with the lowest (10) of the envs in ``env_idx`` redone for the inputs ``u``."""
        envs = np.unique(env_idx)
        env_margin[envs] = cbf.centralized_margin(
            sensed.positions[envs], sensed.velocities[envs], u[envs], self.params,
            compute=self.backend, radius=self.radius,
        )  # fmt: skip
        return env_margin

    def _filter(self, sensed: Sensed, u_nominal: np.ndarray, warm: WarmStart | None) -> ShieldOutput:
        if self.scheme == CENTRALIZED:
            return self._call_centralized(sensed, u_nominal, warm)
        if self.fused:
            fused = self._call_fused(sensed, u_nominal)
            if fused is not None:
                return fused
        rows = self._rows(sensed, certificate=self._certificate(sensed, u_nominal, warm))
        result = self._solve(u_nominal, rows)
        u = u_nominal if self.scheme == "none" else result.u
        fallback_used = np.zeros(result.feasible.shape, dtype=bool) if self.scheme == "none" else ~result.feasible
        out = ShieldOutput(u, u_nominal, result, _margin(rows, u), fallback_used, constraints=rows)
        out._certify = lambda: _brake_violation(rows) <= self.tol
        return out

    def _call_centralized(self, sensed: Sensed, u_nominal: np.ndarray, warm: WarmStart | None) -> ShieldOutput:
        """One QP per env; every robot of an env shares its feasibility and status. The margin
        is each robot's lowest (10) over its pairs; each env's comes with the QP (the frames its
        rows were built from)."""
        ref = self.reference(sensed.positions, sensed.velocities, u_nominal, warm, env_margin=True)
        shape = ref.margin.shape
        feasible = np.broadcast_to(ref.feasible[:, None], shape).copy()
        result = qp.QPResult.build(
            ref.u, feasible, np.broadcast_to(ref.max_violation[:, None], shape).copy(), ref.n_rows, ref.n_active,
            self.on_infeasible, np.broadcast_to(ref.status[:, None], shape).copy(),
        )  # fmt: skip
        out = ShieldOutput(ref.u, u_nominal, result, ref.margin, ~feasible, build=lambda: self.constraints(sensed))
        out.reference = ref
        out.centralized_margin = ref.env_margin
        # every pair's (10-D) holds at the brake inputs where both robots' shares do (measure_scheme's rows)
        out._certify = lambda: _brake_violation(out.constraints) <= self.tol
        return out

    def _call_fused(self, sensed: Sensed, u_nominal: np.ndarray) -> ShieldOutput | None:
        """The back end's fused step for every robot (None if it has none); the few robots it
        leaves (a least violation its constraint generation does not settle) go through
        :func:`qp.solve` on their rows from :meth:`_rows`."""
        own = None
        if self._has_own:
            own = sources_module.own_rows(self.sources, sensed.positions, sensed.velocities, self.params, self.backend)
        step = self.backend.shield_step(
            sensed.positions, sensed.velocities, sensed.p_noise, sensed.v_noise, u_nominal,
            scheme=schemes.get(self.scheme), params=self.params, radius=self.radius,
            own_rows=own, shared_rows=self._shared, policy=self.policy,
        )  # fmt: skip
        if step is None:
            return None
        u, empty, feasible, max_violation, n_rows, n_active, margin, env_margin, brake_violation = step
        if empty.any():  # polygons the back end left: exact least violation and fallback
            env_idx, robot_idx = np.nonzero(empty)
            rows = self._rows(sensed, env_idx, robot_idx, own)
            sub = self._solve(u_nominal[env_idx, robot_idx], rows)
            u[env_idx, robot_idx] = sub.u
            feasible[env_idx, robot_idx] = sub.feasible
            max_violation[env_idx, robot_idx] = sub.max_violation
            n_active[env_idx, robot_idx] = sub.n_active
            margin[env_idx, robot_idx] = _margin(rows, sub.u)
            if env_margin is not None:  # these envs' inputs changed: their (10) again
                env_margin = self._env_margin(env_margin, sensed, u, env_idx)
        if self.on_infeasible == "raise" and not feasible.all():
            env_idx, robot_idx = np.nonzero(~feasible)
            robots = [(int(e), int(i)) for e, i in zip(env_idx, robot_idx, strict=True)]
            raise qp.infeasible_error(robots, max_violation[env_idx, robot_idx], self.tol)
        result = qp.QPResult.build(u, feasible, max_violation, n_rows, n_active, self.on_infeasible)
        out = ShieldOutput(u, u_nominal, result, margin, ~feasible, build=lambda: self.constraints(sensed))
        out.centralized_margin = env_margin
        if brake_violation is None:  # a back end without the certificate: from the rows
            out._certify = lambda: _brake_violation(out.constraints) <= self.tol
        else:
            out._certify = lambda: brake_violation <= self.tol
        return out


STILL = 1e-9
"""A robot slower than this (m/s) has no direction of motion: it senses every direction."""


def _check_frame_velocity(value, shield: CBFShield) -> np.ndarray:
    """``frame_velocity`` as a finite ``(2,)`` array or ``"mean"``, for a decentralized shield
    whose every certificate is the pairs' (else a clear error naming what it cannot take)."""
    if isinstance(value, str) and value == "mean":
        w = value
    else:
        try:
            w = None if isinstance(value, str) else np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            w = None
        if w is None or w.shape != (2,) or not np.isfinite(w).all():
            raise InvalidArgumentError(
                f"frame_velocity must be (wx, wy), two finite numbers (m/s), or 'mean'; got {value!r}"
            )
    clashes = [
        name for name, present in (
            ("u_max", shield.u_max is not None),
            ("field_of_view", shield.field_of_view is not None),
            ("state sources (obstacles)", any(
                isinstance(x, sources_module.StateSource)
                and not isinstance(x, (sources_module.SpeedLimit, sources_module.RobotInputLimits))
                for x in shield.sources
            )),
        ) if present
    ]  # fmt: skip
    if clashes:
        raise InvalidArgumentError(
            f"frame_velocity: not with {', '.join(clashes)} (their certificate is the brake in the ground frame, "
            "not toward the frame's velocity)"
        )
    return w


def around_certificate(rows: Constraints, certificate: np.ndarray) -> Constraints:
    """Pair rows ``(..., N, N)`` (robot i's row for robot j in column j) split evenly around a
    joint input ``certificate (..., N, 2)``: ``b_ij' = (S_ij + a_ij . (c_i + c_j)) / 2`` with
    ``S_ij = b_ij + b_ji``, so a pair's two rows still add up to ``S_ij`` and each robot's
    certificate meets its row with half the pair's slack at it, ``(S_ij - a_ij . (c_i - c_j)) / 2``.
    The rows' certificate (:attr:`Constraints.brake`) becomes ``certificate``
    (docs/liveness.md, "A shared certificate")."""
    both = certificate[..., :, None, :] + certificate[..., None, :, :]
    pair_sum = rows.b + np.swapaxes(rows.b, -1, -2)
    b = 0.5 * (pair_sum + np.einsum("...k,...k->...", rows.a, both))
    return dataclasses.replace(rows, b=np.where(rows.mask, b, 0.0), brake=certificate)


def _check_shared_certificate(shield: CBFShield) -> None:
    """A shared-certificate scheme needs every robot to know the whole swarm's state: no sensing
    radius or mask, no field of view, no input limit (whose fallbacks are redone per robot) and no
    noise bound (a clear error naming each). A frame changes nothing: the symmetric rows and the
    joint QP depend on relative states only, as the centralized QP's."""
    clashes = [
        name for name, present in (
            ("neighbors (every robot must sense every robot)", shield.neighbors is not None),
            ("field_of_view", shield.field_of_view is not None),
            ("u_max", shield.u_max is not None),
            ("noise_bound", shield.noise_bound is not None),
        ) if present
    ]  # fmt: skip
    if clashes:
        raise InvalidArgumentError(
            f"scheme {shield.scheme!r}: not with {', '.join(clashes)} (every robot computes the same certificate "
            "from the same exact state of the whole swarm)"
        )


def _sees(velocity: np.ndarray, toward: np.ndarray, half: float) -> np.ndarray:
    """``(...)`` a robot moving at ``velocity (..., 2)`` senses the unit direction ``toward``:
    within ``acos(half)`` of its direction of motion, or it is at rest."""
    speed = norm(velocity)
    return (speed <= STILL) | (np.einsum("...k,...k->...", velocity, toward) >= half * speed)


def _brake_violation(rows: Constraints) -> np.ndarray:
    """``(..., N)`` the worst violation of each robot's rows, each scaled to a unit normal, by
    its brake input (:attr:`Constraints.brake`, :func:`cbf_marl.cbf.brake_input`; ``-inf`` with
    no rows): the composed path's counterpart of the compiled kernel's ``brake_violation``."""
    brake = rows.brake
    size = norm(rows.a)
    excess = violation(rows.a[..., 0], rows.a[..., 1], rows.b, brake[..., None, 0], brake[..., None, 1])
    return np.where(rows.mask, excess / np.where(size > 0.0, size, 1.0), -np.inf).max(axis=-1, initial=-np.inf)


def _margin(rows: Constraints, u: np.ndarray) -> np.ndarray:
    """``min_j (b_j - a_j . u)`` over each robot's rows (``+inf`` with none)."""
    slack = -violation(rows.a[..., 0], rows.a[..., 1], rows.b, u[..., None, 0], u[..., None, 1])
    return np.where(rows.mask, slack, np.inf).min(axis=-1, initial=np.inf)


def step_report(
    out: ShieldOutput,
    shield: CBFShield,
    stats: ShieldStats,
    centralized_margin: np.ndarray,
    cost_ratio: np.ndarray | None,
    dt: float,
    start_h: np.ndarray,
) -> ShieldReport:
    """The :class:`~cbf_marl.report.ShieldReport` of one shielded step ``out`` of every robot:
    the episode's totals so far (``stats``), each env's lowest (10) ``centralized_margin (B,)``,
    its cost ratio ``(B,)`` (None: not measured), the step ``dt`` (s) and each robot's smallest
    ECBF at the episode's start ``start_h (B, N)``. Every filtered env reports through it."""
    res = out.result
    shape = res.feasible.shape
    centralized = np.repeat(centralized_margin[:, None], shape[1], axis=1)
    ratio = np.full(shape[0], np.nan) if cost_ratio is None else cost_ratio
    first = stats.first_no_solution_step
    times = np.where(first < 0, np.nan, first * dt) if (first >= 0).any() else np.full(shape, np.nan)
    return ShieldReport(
        feasible=res.feasible, max_violation=res.max_violation, n_rows=res.n_rows, n_active=res.n_active,
        correction=out.correction, margin=out.margin, fallback=fallback_codes(out.fallback_used, res.fallback),
        status=res.status, centralized_margin=centralized, pair_condition_broken=centralized < -shield.tol,
        no_solution_steps=stats.no_solution_steps,
        first_no_solution_time=times,
        cost_ratio=np.repeat(ratio[:, None], shape[1], axis=1), min_h=start_h, in_safe_set=start_h >= 0.0,
        u_limit=np.broadcast_to(shield.input_bound(shape[1]), shape).copy(),
        clipped=np.zeros(shape, dtype=bool) if out.clipped is None else out.clipped,
        certified=out.certified,
    )  # fmt: skip


class ShieldedEngine:
    """A :class:`RendezvousEngine` whose every step goes through a :class:`CBFShield` (or, with
    ``shield=None``, applies the inputs as given). The one place a shielded step happens.

    ``step(u_nominal)`` checks the inputs, senses, filters, records the centralized margin (10)
    of the filtered inputs on the true state they will be applied at (the present one, or with
    ``predict_delay`` the one after the commands in flight; the paper's Figs. 5-7: over every pair, or with a
    sensing radius over the pairs within it, the pairs that have rows), steps the engine and
    updates :attr:`stats`.
    """

    def __init__(self, engine: RendezvousEngine, shield: CBFShield | None):
        if shield is not None and not isinstance(shield, CBFShield):
            raise InvalidArgumentError(f"shield must be a CBFShield or None, got {type(shield).__name__}")
        self.engine = engine
        self.shield = shield
        self._active = shield
        """The shield that steps: ``shield`` with the scenario's obstacles among its sources."""
        obstacles = engine.scenario.obstacles
        if shield is not None and obstacles is not None and not any(s is obstacles for s in shield.sources):
            self._active = shield.with_sources([obstacles])
        if shield is not None and shield.predict_delay and engine.scenario.actuator_lag:
            warnings.warn(
                f"predict_delay: the actuator's lag ({engine.scenario.actuator_lag:g} s) blends each command "
                "with the last ones, so the state the rows are put on is not the one the robot meets "
                "(Theorem 2-K assumes no lag)",
                GuaranteeWarning,
                stacklevel=2,
            )
        self.stats = ShieldStats(engine.n_envs, engine.n_agents)
        self.last: ShieldOutput | None = None
        self.last_centralized: np.ndarray | None = None
        self.last_cost_ratio: np.ndarray | None = None  # (B,) NaN where not measured this step
        uses_qp = shield is not None and (shield.scheme == CENTRALIZED or shield.cost_every > 0)
        self.warm = shield.backend.warm_start(engine.n_envs, engine.n_agents) if uses_qp else None
        """Where each env's centralized QP starts (its last active rows), forgotten on reset."""
        shares = shield is not None and shield.scheme in CERTIFICATE_SCHEMES
        self.certificate_warm = shield.backend.warm_start(engine.n_envs, engine.n_agents) if shares else None
        """Where a shared certificate's joint QP starts (apart from the cost measurement's QP, another problem)."""

    def reset(self, seeds=None, env_ids=None, **state) -> None:
        self.engine.reset(seeds, env_ids, **state)
        if self.shield is not None:  # a start outside a source's safe set is an error naming it
            envs = slice(None) if env_ids is None else np.asarray(env_ids, dtype=np.intp)
            for source in self.shield.sources:  # (the scenario's obstacles: the engine checked them)
                if isinstance(source, sources_module.StateSource):
                    source.check_start(self.engine.positions[envs], self.shield.params, self.engine.velocities[envs])
        self.stats.reset(None if env_ids is None else np.asarray(env_ids, dtype=np.intp))
        for warm in (self.warm, getattr(self, "certificate_warm", None)):
            if warm is not None:
                warm.forget(None if env_ids is None else np.asarray(env_ids, dtype=np.intp))

    def step(self, u_nominal: np.ndarray) -> tuple[StepResult, ShieldOutput | None]:
        """One step of every env with the policy's actions ``u_nominal (B, N, 2)``."""
        u_nominal = self.engine.check_inputs(u_nominal)
        if self.shield is None:
            return self.engine.step(u_nominal), None
        engine, shield = self.engine, self._active
        # the state the rows are for: the present one, or with predict_delay the one the command meets
        sensed = engine.sense_ahead() if shield.predict_delay else engine.sense()
        warm = self.warm if shield.scheme == CENTRALIZED else getattr(self, "certificate_warm", None)
        out = shield(sensed, u_nominal, warm)
        if shield.cost_every:
            self._measure_cost(sensed, u_nominal, out)
        margin = out.centralized_margin
        if margin is None:
            margin = cbf.centralized_margin(
                sensed.positions, sensed.velocities, out.u, shield.params, compute=shield.backend, radius=shield.radius
            )
        result = engine.apply(out.u)
        if shield.intervention_penalty:
            result = result._replace(rewards=result.rewards - shield.intervention_penalty * out.correction**2)
        stats = self.stats
        stats.update(out.result.feasible, out.fallback_used, margin, result.nearest_distance, shield.tol, out.clipped)
        self.last, self.last_centralized = out, margin
        return result, out

    def report(self, start_h: np.ndarray) -> ShieldReport:
        """The last step's :class:`~cbf_marl.report.ShieldReport` of every robot, with each
        robot's smallest ECBF at the episode's start ``start_h (B, N)``."""
        assert self.last is not None and self.shield is not None and self.last_centralized is not None, "no step yet"
        return step_report(
            self.last, self.shield, self.stats, self.last_centralized, self.last_cost_ratio,
            self.engine.scenario.dt, start_h,
        )  # fmt: skip

    def _measure_cost(self, sensed: Sensed, u_nominal: np.ndarray, out: ShieldOutput) -> None:
        """The cost of decentralization of the envs due this step: the scheme's total correction
        over the centralized QP's on the same state (solved on the side, not applied)."""
        assert self.shield is not None
        due = np.flatnonzero(self.stats.steps % self.shield.cost_every == 0)
        self.last_cost_ratio = np.full(u_nominal.shape[0], np.nan)
        if not due.size:
            return
        step = out.u[due] - u_nominal[due]
        cost = np.einsum("bnk,bnk->b", step, step)
        if out.reference is not None:  # the scheme is the centralized QP itself
            reference = out.reference.correction[due]
        else:
            assert self.warm is not None
            warm = self.warm.take(due)
            reference = self._active.reference(
                sensed.positions[due], sensed.velocities[due], u_nominal[due], warm
            ).correction
            self.warm.put(due, warm)
        self.last_cost_ratio[due] = self.stats.record_cost(due, cost, reference)
