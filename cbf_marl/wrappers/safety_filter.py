"""``SafetyFilter``: every action through the robot's own decentralized CBF QP."""

from __future__ import annotations

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from cbf_marl import cbf, qp
from cbf_marl.envs.rendezvous import RendezvousEnv
from cbf_marl.params import CBFParams
from cbf_marl.shield import CBFShield, ShieldedEngine


class SafetyFilter(BaseParallelWrapper):
    """Project every agent's action through its decentralized CBF QP, and report.

    Each step the policy's actions are the nominal inputs ``u_nom``. Every robot builds its
    rows from what it senses (relative positions and velocities, its own velocity, with the
    scenario's sensing noise), all robots' QPs are solved at once, and the inner env is
    stepped with the filtered inputs. Robots whose QP had no solution get ``on_infeasible``'s
    input and are drawn red.

    Args:
        env: a ``rendezvous_v0`` parallel env (possibly wrapped).
        scheme: ``"asymmetric"`` (default), ``"symmetric"``, ``"speed_ratio"`` or ``"none"``.
        params: CBF parameters; None takes the scenario's.
        solver: ``"exact"`` (default) or a qpsolvers back end.
        on_infeasible: ``"relax"`` (default), ``"brake"``, ``"nominal"`` or ``"raise"``.
        neighbors: None (every robot), a sensing radius in m, or a bool mask.
        u_max: input limit ``|u| <= u_max`` as extra rows (16-gon), or None.
        tol: no-solution threshold on the least worst violation of unit-scaled rows.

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

    The same totals for the whole episode are in :attr:`stats` (a :class:`ShieldStats`).
    """

    def __init__(
        self,
        env,
        scheme: str = "asymmetric",
        params: CBFParams | None = None,
        solver: str = "exact",
        on_infeasible: str = "relax",
        neighbors: float | np.ndarray | None = None,
        u_max: float | None = None,
        tol: float = 1e-6,
    ):
        base = getattr(env, "unwrapped", None)
        if not isinstance(base, RendezvousEnv):
            raise TypeError(f"SafetyFilter requires a rendezvous_v0 parallel env, got {type(env).__name__}")
        super().__init__(env)
        self.base = base
        params = base.scenario.cbf if params is None else params
        shield = CBFShield(
            scheme, params, solver=solver, tol=tol, on_infeasible=on_infeasible, neighbors=neighbors, u_max=u_max
        )
        self.shielded = ShieldedEngine(base.engine, shield)
        self.scheme = scheme

    @property
    def shield(self) -> CBFShield:
        return self.shielded.shield

    @property
    def stats(self):
        """Episode totals (:class:`cbf_marl.shield.ShieldStats`, batch of one)."""
        return self.shielded.stats

    def reset(self, seed=None, options=None):
        """Reset; ``infos[agent]["cbf"]`` then holds ``min_h``, robot i's smallest ECBF value (8)
        over its pairs, and ``in_safe_set`` (``min_h >= 0``): Theorem 2's invariance starts from
        states where every pair has ``h >= 0``; from others robots may still dip below r_s."""
        observations, infos = self.env.reset(seed=seed, options=options)
        self.shielded.stats.reset()
        engine = self.base.engine
        p_rel, v_rel = cbf.relative_states(engine.positions[0], engine.velocities[0])
        off = ~np.eye(engine.n_agents, dtype=bool)
        values = np.full(off.shape, np.inf)
        values[off] = cbf.h(p_rel[off], v_rel[off], self.shield.params)
        for agent, i in self.base._index.items():
            lowest = float(values[i].min())
            infos[agent]["cbf"] = {"min_h": lowest, "in_safe_set": lowest >= 0.0}
        return observations, infos

    def step(self, actions):
        base = self.base
        if not base.agents:
            return self.env.step(actions)
        u_nominal = base.actions_to_array(actions)
        out, centralized = self.shielded.filter(u_nominal)
        stats = self.shielded.stats
        if self.env is base:  # filtered inputs may leave the policy's action space: step the engine
            observations, rewards, terminations, truncations, infos = base.step_inputs(out.u)
        else:
            filtered = {agent: out.u[0, i].copy() for agent, i in base._index.items() if agent in actions}
            observations, rewards, terminations, truncations, infos = self.env.step(filtered)
        nearest = np.array([[infos[a]["nearest_distance"] for a in base.possible_agents]])
        stats.update(out, centralized, nearest)
        self.shielded.last, self.shielded.last_centralized = out, centralized
        base.flagged[:] = ~out.result.feasible[0]
        res = out.result
        dt = base.scenario.dt
        for agent, i in base._index.items():
            first = int(stats.first_no_solution_step[0, i])
            infos[agent]["cbf"] = {
                "feasible": bool(res.feasible[0, i]),
                "max_violation": float(res.max_violation[0, i]),
                "n_rows": int(res.n_rows[0, i]),
                "n_active": int(res.n_active[0, i]),
                "correction": float(out.correction[0, i]),
                "margin": float(out.margin[0, i]),
                "fallback": res.fallback if out.fallback_used[0, i] else None,
                "status": qp.Status(int(res.status[0, i])).name.lower(),
                "centralized_margin": float(centralized[0]),
                "no_solution_steps": int(stats.no_solution_steps[0, i]),
                "first_no_solution_time": None if first < 0 else first * dt,
            }
        if base.render_mode == "human":
            base.render()
        return observations, rewards, terminations, truncations, infos
