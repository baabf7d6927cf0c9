"""The shield on torch tensors and on VMAS, measured.

    python benchmarks/torch_and_vmas.py [--quick] [--seed 1000]

1. Safety in VMAS's own physics: ``navigation`` with 20 agents, 50 envs from ``--seed`` (one
   batch; every start is in the safe set, as VMAS spawns agents 0.25 m apart), 200 steps of a PD
   push to each agent's goal, with the filter (asymmetric, gamma 2, T_c = dt) and without:
   no-solution robot-steps, envs with a pair closer than r_s (minus 1e-6, VMAS's float32), the
   closest pair minus r_s, envs in which two discs touch without it, agents on their goal.
2. Speed, the same batch: VMAS's own step, the filter on VMAS's tensors (``cbf_marl.torch``,
   CPU, and CUDA where a device exists), and numba's shield on the same states; then the filter
   alone at N = 20, B = 1024 (robot-steps per second), torch CPU against numba. Run it idle and
   with a busy process beside it. Asserts nothing.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import vmas
from bench_qp import best_of

from cbf_marl import torch as ct
from cbf_marl.adapters.vmas import VMASSafetyFilter, nearest_pair, pd_actions
from cbf_marl.engine import Sensed
from cbf_marl.shield import CBFShield


def make(seed, num_envs=50, n_agents=20):
    env = vmas.make_env("navigation", num_envs=num_envs, n_agents=n_agents, device="cpu", continuous_actions=True,
                        seed=seed)  # fmt: skip
    env.reset()
    return env


def on_goals(env) -> float:
    """The fraction of agents within 5 cm of their goal."""
    near = [torch.linalg.vector_norm(a.goal.state.pos - a.state.pos, dim=-1) < 0.05 for a in env.agents]
    return float(torch.stack(near).float().mean())


def safety(seed, steps):
    env = make(seed)
    shield = VMASSafetyFilter(env)
    r_s = shield.params.r_s
    near = torch.full((50,), float("inf"), dtype=torch.float64)
    no_solution = 0
    for _ in range(steps):
        _, _, _, infos = shield.step(pd_actions(env))
        no_solution += sum(int((~info["cbf_feasible"]).sum()) for info in infos)
        near = torch.minimum(near, nearest_pair(env))
    on_goal = on_goals(env)
    alone = make(seed)
    touched = torch.zeros(50, dtype=torch.bool)
    for _ in range(steps):
        alone.step(pd_actions(alone))
        touched |= nearest_pair(alone) < 0.2
    alone_goal = on_goals(alone)
    print(
        "| | no-solution robot-steps | envs below r_s | closest - r_s (m) | envs with discs touching | agents on goal |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    print(
        f"| filtered | {no_solution} | {int((near < r_s - 1e-6).sum())} of 50 | {float(near.min() - r_s):.2e} | "
        f"{int((near < 0.2).sum())} of 50 | {on_goal:.2f} |"
    )
    print(f"| alone | | | | {int(touched.sum())} of 50 | {alone_goal:.2f} |\n", flush=True)


def speed(seed, repeats):
    env = make(seed)
    shield = VMASSafetyFilter(env)
    actions = pd_actions(env)
    positions, velocities = shield.state()
    u = torch.stack(actions, dim=1).double()
    numba = CBFShield("asymmetric", shield.params, u_max=shield.limit, compute="numba")
    p_np, v_np, u_np = positions.numpy(), velocities.numpy(), u.numpy()
    sensed = lambda: Sensed(p_np, v_np, None, None, p_np)  # noqa: E731
    numba(sensed(), u_np)  # compile
    state = [(a.state.pos.clone(), a.state.vel.clone()) for a in env.agents]

    def vmas_step():
        env.step(actions)
        for a, (p, v) in zip(env.agents, state, strict=True):
            a.state.pos, a.state.vel = p.clone(), v.clone()

    rows = [
        ("VMAS's own step (B = 50, N = 20)", best_of(vmas_step, repeats)),
        ("the filter on VMAS's tensors, torch CPU", best_of(lambda: shield.filter(actions), repeats)),
        ("numba's shield on the same states", best_of(lambda: numba(sensed(), u_np), repeats)),
    ]
    if torch.cuda.is_available():
        p, v, uc = positions.cuda(), velocities.cuda(), u.cuda()

        def on_cuda():
            ct.filter_inputs(p, v, uc, shield.params, limit=shield.limit)
            torch.cuda.synchronize()

        rows.append(("the filter, torch CUDA", best_of(on_cuda, repeats)))
    device = f"cuda {torch.cuda.get_device_name()}" if torch.cuda.is_available() else "cpu only (no CUDA device)"
    print(f"device: {device}")
    print(f"| what | ms per step (best of {repeats}) |")
    print("| --- | --- |")
    for name, seconds in rows:
        print(f"| {name} | {1e3 * seconds:.2f} |")
    rng = np.random.default_rng(seed)
    n, b = 20, 1024
    side = np.sqrt(n) * 0.3
    grid = np.stack(np.meshgrid(np.arange(5), np.arange(4)), -1).reshape(-1, 2) * 0.3
    p_big = grid[None] + rng.uniform(-0.02, 0.02, (b, n, 2))
    v_big = rng.normal(0, 0.05, (b, n, 2))
    u_big = rng.normal(0, 1.0, (b, n, 2))
    p_t, v_t, u_t = (torch.as_tensor(x) for x in (p_big, v_big, u_big))
    big = Sensed(p_big, v_big, None, None, p_big)
    numba(big, u_big)
    torch_s = best_of(lambda: ct.filter_inputs(p_t, v_t, u_t, shield.params, limit=shield.limit), repeats)
    numba_s = best_of(lambda: numba(big, u_big), repeats)
    print(
        f"| the filter alone, N = 20, B = 1024 (side {side:.2g} m): torch CPU | {1e3 * torch_s:.1f} ms "
        f"({n * b / torch_s / 1e6:.2f} M robot-steps/s) |"
    )
    print(f"| the same, numba | {1e3 * numba_s:.1f} ms ({n * b / numba_s / 1e6:.2f} M robot-steps/s) |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--quick", action="store_true", help="50 steps, 3 repeats")
    args = parser.parse_args()
    torch.set_num_threads(2)
    safety(args.seed, 50 if args.quick else 200)
    speed(args.seed, 3 if args.quick else 10)


if __name__ == "__main__":
    main()
