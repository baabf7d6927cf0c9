"""The obstacle stress set: random worlds (discs, walls, a box), random robot counts and gains,
every brake-certified scheme with and without liveness, counted exactly.

Theorem 2-O (docs/guarantees.md) says that behind the asymmetric or need_share rows every QP
has a solution whenever the state is in the safe set, with any number of obstacles and
neighbours, and the lemma that the held step never brings a robot closer than ``r_s`` to another
or than its clearance to an obstacle. This runs that claim on worlds nobody chose:
``python benchmarks/stress_obstacles.py`` prints the counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbf_marl.engine import RendezvousEngine
from cbf_marl.scenarios import free_points, make_scenario
from cbf_marl.shield import CBFShield, ShieldedEngine, sampled_params
from cbf_marl.sources import Obstacles

STRESS_SCHEMES = ("asymmetric", "need_share")
STRESS_LIVENESS = ("none", "roundabout", "detour")


@dataclass(frozen=True)
class World:
    """One random world: robots, gain, obstacles and each env's starts and goals."""

    seed: int
    n_agents: int
    gamma: float
    obstacles: Obstacles
    starts: np.ndarray  # (B, N, 2)
    goals: np.ndarray  # (B, N, 2)


def random_world(seed: int, n_envs: int = 4) -> World:
    """A world from ``seed``: N in [3, 50], gamma log-uniform in [0.3, 20], 0-8 discs and 0-4
    walls at random in a box, each env's starts (at rest, so in the safe set) and goals at least
    ``2 r_s`` apart and ``r_s`` from every obstacle (retried with fewer obstacles if they do not fit)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 51))
    gamma = float(math.exp(rng.uniform(math.log(0.3), math.log(20.0))))
    r_s = make_scenario("random_goals").cbf.r_s
    side = 0.6 * math.sqrt(n) + 1.0
    half = side / 2
    n_circles, n_walls = int(rng.integers(0, 9)), int(rng.integers(0, 5))
    while True:
        circles = np.column_stack([rng.uniform(-half, half, (n_circles, 2)), rng.uniform(0.03, 0.25, n_circles)])
        starts = rng.uniform(-half, half, (n_walls, 2))
        walls = np.column_stack([starts, starts + rng.normal(0.0, 0.4, (n_walls, 2))])
        box = (-half - 0.3, -half - 0.3, half + 0.3, half + 0.3)
        obstacles = Obstacles(circles=circles, segments=walls, box=box)
        try:
            points = [free_points(n, side, 2.0 * r_s, obstacles, r_s, rng) for _ in range(2 * n_envs)]
        except ValueError:  # no room: fewer obstacles
            n_circles, n_walls = max(0, n_circles - 2), max(0, n_walls - 1)
            continue
        return World(seed, n, gamma, obstacles, np.stack(points[:n_envs]), np.stack(points[n_envs:]))


def run_world(world: World, scheme: str, liveness: str, steps: int = 400, compute: str = "auto") -> dict:
    """``steps`` of the world's envs behind ``scheme`` + ``liveness`` with the PD input: the
    robot-steps without a solution, the pairs' and obstacles' exact closest approaches between
    the samples, and the steps with a robot closer than ``r_s`` or the clearance."""
    scenario = make_scenario(
        "random_goals", n_agents=world.n_agents, gamma=world.gamma, obstacles=world.obstacles, max_cycles=steps
    )
    n_envs = world.starts.shape[0]
    engine = RendezvousEngine(scenario, n_envs, compute=compute)
    shield = CBFShield(scheme, sampled_params(scenario.cbf, scenario.dt, True), liveness=liveness, compute=compute)
    shielded = ShieldedEngine(engine, shield)
    shielded.reset(list(range(n_envs)), positions=world.starts, goals=world.goals)
    no_solution = collisions = 0
    closest, obstacle_closest = np.inf, np.inf
    for _ in range(steps):
        result, out = shielded.step(scenario.nominal_input(engine.positions, engine.velocities, engine.goals))
        no_solution += int((~out.result.feasible).sum())
        collisions += int(result.collision.any(axis=-1).sum())
        closest = min(closest, float(result.nearest_distance.min()))
        obstacle_closest = min(obstacle_closest, float(result.obstacle_distance.min()))
    return {
        "world": world.seed, "n_agents": world.n_agents, "gamma": world.gamma, "scheme": scheme,
        "liveness": liveness, "envs": n_envs, "steps": steps, "circles": len(world.obstacles.circles),
        "walls": len(world.obstacles.segments), "no_solution_robot_steps": no_solution,
        "collision_env_steps": collisions, "min_distance_over_r_s": closest / scenario.cbf.r_s,
        "min_obstacle_distance_over_r_o": obstacle_closest / world.obstacles.clearance(scenario.cbf),
        "success": float(engine.success().mean()),
    }  # fmt: skip


def stress(worlds: int = 40, seed: int = 0, steps: int = 400, n_envs: int = 4, compute: str = "auto") -> list[dict]:
    """:func:`run_world` for ``worlds`` worlds (seeds ``seed``, ``seed + 1``, ...) with every
    scheme of :data:`STRESS_SCHEMES` and method of :data:`STRESS_LIVENESS`."""
    rows = []
    for w in range(seed, seed + worlds):
        world = random_world(w, n_envs)
        rows += [run_world(world, s, m, steps, compute) for s in STRESS_SCHEMES for m in STRESS_LIVENESS]
    return rows


__all__ = ["STRESS_LIVENESS", "STRESS_SCHEMES", "World", "random_world", "run_world", "stress"]
