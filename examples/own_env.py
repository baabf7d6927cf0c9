"""Your own env behind the safety filter: point masses with damping, in 40 lines of env.

Run it: ``python examples/own_env.py`` (it passes PettingZoo's API test behind the filter and
prints the closest two robots came, against the safe distance)."""

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from cbf_marl.adapters import Dynamics, DynamicsAdapter
from cbf_marl.sources import RobotInputLimits


class Discs(ParallelEnv):
    """N discs pushed by a bounded force toward the origin; v <- 0.9 v + a dt, then p <- p + v dt."""

    metadata = {"name": "discs_v0"}

    def __init__(self, n=4, dt=0.1, damping=0.1, size=0.1, max_steps=100):
        self.possible_agents = [f"disc_{k}" for k in range(n)]
        self.dt, self.damping, self.size, self.max_steps = dt, damping, size, max_steps
        self.spaces = spaces.Box(-np.inf, np.inf, (4,), np.float64), spaces.Box(-1.0, 1.0, (2,), np.float64)

    def observation_space(self, agent):
        return self.spaces[0]  # position and velocity

    def action_space(self, agent):
        return self.spaces[1]  # an acceleration, m/s^2

    def reset(self, seed=None, options=None):
        rng = np.random.default_rng(seed)
        self.agents, self.steps = list(self.possible_agents), 0
        angles = 2 * np.pi * np.arange(len(self.agents)) / len(self.agents) + rng.uniform(0, 0.1)
        self.p, self.v = 1.5 * np.stack([np.cos(angles), np.sin(angles)], -1), np.zeros((len(self.agents), 2))
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        u = np.array([actions[a] for a in self.agents])
        self.v = (1 - self.damping) * self.v + np.clip(u, -1, 1) * self.dt  # damping, then the input
        self.p = self.p + self.v * self.dt  # semi-implicit Euler, as VMAS moves bodies
        self.steps += 1
        done = self.steps >= self.max_steps
        rewards = {a: -float(np.hypot(*self.p[k])) for k, a in enumerate(self.agents)}
        out = (self._obs(), rewards, dict.fromkeys(self.agents, False), dict.fromkeys(self.agents, done))
        infos = {a: {} for a in self.agents}
        if done:
            self.agents = []
        return (*out, infos)

    def _obs(self):
        return {a: np.concatenate([self.p[k], self.v[k]]) for k, a in enumerate(self.agents)}

    def cbf_adapter(self):
        return DiscsAdapter()


class DiscsAdapter(DynamicsAdapter):
    """What the filter needs to know about Discs (every method reads the env it is given)."""

    name = "discs"

    def dynamics(self, env):
        return Dynamics(dt=env.dt, damping=env.damping, integrator="semi_implicit")

    def state(self, env, agents):
        rows = [env.possible_agents.index(a) for a in agents]
        return env.p[rows], env.v[rows]

    def to_input(self, env, agents, actions):
        return np.array([actions[a] for a in agents], dtype=np.float64)

    def to_action(self, env, agents, inputs, actions):
        return {a: inputs[k] for k, a in enumerate(agents)}

    def input_limit(self, env, agents):
        return RobotInputLimits(np.ones(len(agents)), box=True)  # the action box

    def safe_distance(self, env, agents):
        return 2 * env.size


if __name__ == "__main__":
    from pettingzoo.test import parallel_api_test

    from cbf_marl.wrappers import SafetyFilter

    parallel_api_test(SafetyFilter(Discs()), num_cycles=200)
    env = SafetyFilter(Discs(n=6))
    obs, infos = env.reset(seed=0)
    closest = np.inf
    while env.agents:  # every disc pushes straight for the origin; the filter keeps them apart
        obs, rewards, terminations, truncations, infos = env.step({a: -obs[a][:2] for a in env.agents})
        closest = min([closest] + [info["nearest_distance"] for info in infos.values()])
    print(f"closest approach {closest:.4f} m, safe distance {env.shield.params.r_s:g} m")
