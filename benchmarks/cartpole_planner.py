"""PETS's ceiling on the cart-pole swing-up: each planner through the TRUE dynamics.

PETS plans through a learned ensemble; with the cart-pole's own equations in its place,
what is left is the planner. A planner setting that does not swing the cart-pole up and
hold it with a perfect model cannot do so through a learned one. Each setting plays
``--episodes`` MPC episodes (``MPC.for_model(task.dynamics, task.cost, planner, H)``,
the env reset with seeds ``seed, seed + 1, ...``, the planner seeded once); an episode is
solved as ``benchmarks/pets.py`` judges PETS's (``swing_up_held``: mean step cost over
the last second, 10 steps, below 0.1).

Run: ``OMP_NUM_THREADS=1 python benchmarks/cartpole_planner.py [--only NAME ...]
[--episodes 5] [--seed 0] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from pets import swing_up_held

from mbplan import MPC
from mbplan.planners import CEM, ICEM
from mbplan.tasks import make_task

ENV = "mbplan/CartPoleSwingUp-v0"
#: name -> (planner class, its keywords, horizon). PETS's cart-pole default is the first.
SETTINGS: dict[str, tuple[type, dict[str, Any], int]] = {
    "icem200": (ICEM, dict(num_samples=200, iterations=5), 25),
    "icem500": (ICEM, dict(num_samples=500, iterations=5), 25),
    "icem200_i10": (ICEM, dict(num_samples=200, iterations=10), 25),
    "icem200_h40": (ICEM, dict(num_samples=200, iterations=5), 40),
    "icem200_white": (ICEM, dict(num_samples=200, iterations=5, noise_beta=0.0), 25),
    "icem200_beta1": (ICEM, dict(num_samples=200, iterations=5, noise_beta=1.0), 25),
    "icem200_mean": (ICEM, dict(num_samples=200, iterations=5, return_best=False), 25),
    "cem200": (CEM, dict(num_samples=200, iterations=5), 25),
    "cem500": (CEM, dict(num_samples=500, iterations=5), 25),
}


def play(name: str, episodes: int, seed: int) -> dict[str, Any]:
    """``episodes`` MPC episodes with setting ``name``: returns, solved flags, ms per plan."""
    cls, kwargs, horizon = SETTINGS[name]
    task = make_task(ENV)
    env = task.make_env()
    low, high = env.action_space.low, env.action_space.high
    planner = cls(low, high, elite_fraction=0.1, seed=seed, **kwargs)
    returns, solved, plan_s = [], [], []
    for e in range(episodes):
        mpc = MPC.for_model(task.dynamics, task.cost, planner, horizon)
        obs, _ = env.reset(seed=seed + e)
        costs, done = [], False
        while not done:
            t0 = time.perf_counter()
            action = mpc.act(obs)
            plan_s.append(time.perf_counter() - t0)
            obs, reward, term, trunc, _ = env.step(action)
            costs.append(-float(reward))
            done = term or trunc
        returns.append(-float(np.sum(costs)))
        solved.append(swing_up_held(costs))
    return dict(returns=returns, solved=solved, plan_ms=1e3 * float(np.median(plan_s)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", choices=sorted(SETTINGS), help="these settings only")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args()
    results = {}
    print(f"{ENV} through the true dynamics, seed {args.seed}, {args.episodes} episodes each:")
    print("| planner | horizon | episode returns | solved | ms per plan |\n|---|---:|---|---:|---:|")
    for name in args.only or list(SETTINGS):
        r = results[name] = play(name, args.episodes, args.seed)
        shown = " ".join(f"{x:.1f}" for x in r["returns"])
        solved = f"{sum(r['solved'])} of {len(r['solved'])}"
        print(f"| {name} | {SETTINGS[name][2]} | {shown} | {solved} | {r['plan_ms']:.0f} |", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
