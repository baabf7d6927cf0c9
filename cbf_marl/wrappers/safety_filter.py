"""``SafetyFilter``: every action through the robot's own decentralized CBF QP."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from cbf_marl import adapters
from cbf_marl._validation import check_choice
from cbf_marl.adapters import DynamicsAdapter
from cbf_marl.envs.rendezvous import RendezvousEnv
from cbf_marl.errors import GuaranteeWarning, InvalidArgumentError
from cbf_marl.params import CBFParams
from cbf_marl.report import ShieldReport
from cbf_marl.shield import CBFShield, sampled_params
from cbf_marl.wrappers.adapted import AdaptedShield


class SafetyFilter(BaseParallelWrapper):
    """Project every agent's action through its decentralized CBF QP, and report.

    Each step the policy's actions are the nominal inputs ``u_nom``. Every robot builds its
    rows from what it senses (relative positions and velocities, its own velocity, with the
    scenario's sensing noise), all robots' QPs are solved at once, and the robots get the
    filtered inputs. Robots whose QP had no solution get ``on_infeasible``'s input and are
    drawn red.

    The filter acts where the inputs reach the robots: it installs its
    :class:`~cbf_marl.shield.CBFShield` into the ``rendezvous_v0`` env at the bottom of the
    stack (:meth:`~cbf_marl.envs.rendezvous.RendezvousEnv.install_shield`) and holds nothing
    else. So any PettingZoo wrappers between see and may change the policy's actions (they are
    checked against the action space there), the filtered inputs are never clipped or checked
    against it (Theorem 2's brake can be large), and every copy of the stack (``deepcopy``,
    ``pickle``, ``cloudpickle``, SuperSuit's and Ray's workers) filters as the original does.

    On any other PettingZoo parallel env (mpe2's, your own) the filter works through a dynamics
    adapter (:mod:`cbf_marl.adapters`, docs/adapters.md): it reads each robot's state, filters the
    accelerations the actions ask for and hands the env the actions that give the filtered ones,
    in its own ``step``; ``infos`` gain the same report, and ``nearest_distance`` and
    ``collision`` from the env's own positions (on the straight path of its step).

    Args:
        env: a ``rendezvous_v0`` parallel env, possibly wrapped, or another PettingZoo parallel
            env with an adapter; not yet filtered.
        scheme: a registered scheme (``"asymmetric"``, default; ``"symmetric"``,
            ``"speed_ratio"``, ...) or ``"none"``.
        params: CBF parameters; None takes the scenario's.
        discrete_time: True (default): the sampled-data rows (10-D) for the env's step ``dt``,
            which keep every pair at least ``r_s`` apart between samples as well
            (docs/guarantees.md); False: the paper's continuous-time rows (10), which the
            zero-order hold lets dip below ``r_s`` by a discrete-time amount.
        infos: ``"nested"`` (default: ``infos[agent]["cbf"]`` below) or ``"flat"``: the same keys
            and values as ``cbf_<key>`` entries of ``infos[agent]``, all numbers or bools (``status``
            its :class:`~cbf_marl.qp.Status` code, ``fallback`` its index in
            :data:`cbf_marl.qp.FALLBACKS` or -1, a missing number NaN), for clients that make
            tensors of infos (TorchRL). Both are views of one :class:`cbf_marl.report.ShieldReport`,
            as are the SB3 VecEnv's infos.
        shield_options: the :class:`~cbf_marl.shield.CBFShield`'s keywords, passed on as they
            are: ``solver`` (``"exact"`` or a qpsolvers back end), ``on_infeasible`` (``"relax"``,
            ``"brake"``, ``"nominal"``, ``"raise"``), ``neighbors`` (None: every robot; a sensing
            radius in m; a bool mask), ``u_max`` (input limit as 16-gon rows, with the speed
            rows of Theorem 2-U unless ``speed_limit=False``), ``tol`` (the no-solution
            threshold), ``cost_every`` (every this many steps, solve the centralized QP on the same
            state on the side and report the cost of decentralization, ``cost_ratio`` below),
            ``liveness`` (a :mod:`cbf_marl.liveness` method: ``"none"``, ``"right_hand"``,
            ``"roundabout"``, ``"detour"``),
            ``intervention_penalty`` (``lam``: each robot's reward loses ``lam |u - u_nom|^2``, the
            shield's squared correction of its action, a shield-aware reward), ``compute``.

        adapter: the :class:`~cbf_marl.adapters.DynamicsAdapter` of an env that is not
            ``rendezvous_v0`` (None: the env's own ``cbf_adapter()``, or the shipped one for mpe2).
            Its dynamics (``dt``, damping, integrator) and action bounds (``u_max``) come from the
            env; ``params`` then sets only ``gamma``, ``t_c`` and ``r_s`` (None: gamma 2,
            ``t_c = dt``, the adapter's safe distance).

    ``infos[agent]["cbf"]`` every step (plain Python types):

    | key | meaning |
    |-----|---------|
    | feasible | the robot's QP had a solution |
    | max_violation | least achievable worst violation of its unit-scaled rows (0 if feasible) |
    | n_rows, n_active | rows, and rows active at the applied input |
    | correction | ``|u - u_nom|`` |
    | margin | decentralized margin ``min_j (b_ij - a_ij . u_i)`` (inf with no rows) |
    | fallback | None, or the ``on_infeasible`` name if the robot's input came from it |
    | status | solver status (``"optimal"``, ``"infeasible"``, ``"solver_error"``, ``"not_found"``) |
    | centralized_margin | min over pairs of (10) with the applied inputs, this step |
    | no_solution_steps | this robot's no-solution steps so far this episode |
    | first_no_solution_time | time (s) of its first no-solution step, or None |
    | pair_condition_broken | the applied inputs broke (10) of some pair this step (below ``-tol``) |
    | cost_ratio | with ``cost_every=k``, every k-th step: total correction over the centralized QP's (else None) |
    | min_h | robot i's smallest ECBF value (8) over its pairs at the episode's start |
    | in_safe_set | ``min_h >= 0``: Theorem 2's invariance starts from states where every pair has ``h >= 0`` |
    | u_limit | the largest ``|u|`` the robot's input limit admits (``u_max``; inf without one) |
    | clipped | its fallback input left the limit and was scaled onto it this step |
    | certified | its brake input satisfied all its rows this step (Theorem 2's certificate held) |

    After ``reset`` the same keys hold the values of a robot with nothing to do yet (feasible,
    no rows, no correction) and the start's ``min_h``; from states outside the safe set robots
    may still dip below r_s. The same totals for the whole episode are in :attr:`stats` (a
    :class:`~cbf_marl.stats.ShieldStats`).
    """

    _adapted: AdaptedShield | None = None  # the state of the filter on an adapted env (None: rendezvous_v0)

    def __init__(
        self,
        env,
        scheme: str = "asymmetric",
        params: CBFParams | None = None,
        *,
        infos: str = "nested",
        discrete_time: bool = True,
        adapter: DynamicsAdapter | None = None,
        **shield_options: Any,
    ):
        if not isinstance(env, ParallelEnv):
            raise InvalidArgumentError(
                f"env must be a PettingZoo ParallelEnv (rendezvous_v0.parallel_env()), got {type(env).__name__}; "
                "for the AEC API, filter the parallel env and convert it with pettingzoo.utils.parallel_to_aec"
            )
        base = env.unwrapped
        if not isinstance(base, RendezvousEnv) or adapter is not None:
            self._init_adapted(env, adapter, scheme, params, infos, discrete_time, shield_options)
            return
        params = sampled_params(base.scenario.cbf if params is None else params, base.scenario.dt, discrete_time)
        n_agents = base.scenario.n_agents
        neighbors = shield_options.get("neighbors")
        if isinstance(neighbors, np.ndarray) and neighbors.shape[-2:] != (n_agents, n_agents):
            raise InvalidArgumentError(
                f"neighbors: a mask must be ({n_agents}, {n_agents}), got shape {neighbors.shape}"
            )
        delay = base.scenario.control_delay
        if delay and "predict_delay" not in shield_options:
            warnings.warn(
                f"the env delays every command by control_delay={delay} steps and the filter puts its rows on "
                "the present state, where no guarantee holds; predict_delay=True puts them on the state the "
                "command will meet (Theorem 2-K), predict_delay=False keeps the paper's filter without this warning",
                GuaranteeWarning,
                stacklevel=2,
            )
        shield = CBFShield(scheme, params, **shield_options)
        super().__init__(env)
        base.install_shield(shield, infos=infos)

    def _init_adapted(self, env, adapter, scheme, params, infos, discrete_time, shield_options) -> None:
        base = env.unwrapped
        if isinstance(base, RendezvousEnv):
            raise InvalidArgumentError(
                "adapter: rendezvous_v0 needs none (the filter installs its shield in the engine)"
            )
        if discrete_time is not True:
            raise InvalidArgumentError(
                f"discrete_time: an adapted env steps in discrete time, its rows are (10-D); got {discrete_time!r}"
            )
        layer = env
        while layer is not base:
            if isinstance(layer, SafetyFilter):
                raise InvalidArgumentError("env: already filtered by a SafetyFilter; wrap the env once")
            layer = getattr(layer, "env", base)
        self._info_format = check_choice("infos", infos, ("nested", "flat"))
        adapter = adapters.find(base) if adapter is None else adapter
        self._adapted = AdaptedShield(adapter, base, scheme, params, shield_options)
        super().__init__(env)

    def reset(self, seed: int | None = None, options: dict | None = None):
        if self._adapted is None:
            return super().reset(seed=seed, options=options)
        observations, infos = self.env.reset(seed=seed, options=options)
        base = self.env.unwrapped
        agents = self._adapted.robots(base)
        report, nearest = self._adapted.reset(base)
        self._add_distances(infos, agents, nearest)
        self._add_infos(infos, agents, report)
        return observations, infos

    def step(self, actions: dict):
        if self._adapted is None:
            return super().step(actions)
        base = self.env.unwrapped
        agents = self._adapted.robots(base)
        filtered, step = self._adapted.filter(base, actions)
        observations, rewards, terminations, truncations, infos = self.env.step(filtered)
        report, nearest = self._adapted.record(base, agents, step)
        self._add_distances(infos, agents, nearest)
        self._add_infos(infos, agents, report)
        return observations, rewards, terminations, truncations, infos

    def _add_distances(self, infos: dict, agents: list[str], nearest) -> None:
        assert self._adapted is not None
        collided = self._adapted.collided(nearest)
        for k, agent in enumerate(agents):
            record = infos.setdefault(agent, {})
            record["nearest_distance"] = float(nearest[k])
            record["collision"] = bool(collided[k])

    def _add_infos(self, infos: dict, agents: list[str], report: ShieldReport) -> None:
        views = report.flat(0) if self._info_format == "flat" else report.nested(0)
        for agent, view in zip(agents, views, strict=True):
            record = infos.setdefault(agent, {})
            if self._info_format == "flat":
                record.update(view)
            else:
                record["cbf"] = view

    @property
    def adapter(self) -> DynamicsAdapter | None:
        """The dynamics adapter of the env this filter guards (None: ``rendezvous_v0``'s own engine)."""
        return None if self._adapted is None else self._adapted.adapter

    @property
    def shield(self) -> CBFShield:
        """The :class:`~cbf_marl.shield.CBFShield` this filter installed."""
        if self._adapted is not None:
            return self._adapted.shield
        shield = self.unwrapped.shield
        assert shield is not None
        return shield

    @property
    def scheme(self) -> str:
        return self.shield.scheme

    @property
    def stats(self):
        """Episode totals (:class:`cbf_marl.stats.ShieldStats`, batch of one)."""
        return self.unwrapped.stats if self._adapted is None else self._adapted.stats
