"""PETS learning runs: episodes to solve and planning time, seed by seed.

Runs ``mbplan train pets`` for each seed in a fresh run directory and reports, per
seed, the episode returns, whether and when the task was solved, and the median
planning time per step. Solved means: for ``mbplan/CartPoleSwingUp-v0`` the mean step
cost over the last second (10 steps) below 0.1; for ``Pendulum-v1`` an episode return
of at least -200.

Run: ``python benchmarks/pets.py --env mbplan/CartPoleSwingUp-v0 --seeds 0 1 2 3 4
[--episodes 10] [--bfloat16] [--out runs/bench_pets]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from mbplan.agents import PETS, PETSConfig


def solved(env: str, agent: PETS, episode_return: float) -> bool:
    """The issue's success criterion for one episode."""
    if env == "mbplan/CartPoleSwingUp-v0":
        data = agent.buffer.get()
        last = -data.reward[-10:]  # the episode just played ends the buffer
        return bool(last.mean() < 0.1)
    return episode_return >= -200.0


def run_seed(env: str, seed: int, episodes: int, out: Path, **overrides: Any) -> dict[str, Any]:
    config = PETSConfig.for_env(env, episodes=1, seed=seed, **overrides)
    agent = PETS(config, out / f"seed{seed}", quiet=True)
    solved_at = None
    for ep in range(episodes):
        agent.config.episodes = ep + 1
        summary = agent.train(resume=ep > 0)
        ok = solved(env, agent, summary["final_return"])
        print(f"  seed {seed} episode {ep}: return {summary['final_return']:.1f}{' (solved)' if ok else ''}",
              flush=True)  # fmt: skip
        if ok and solved_at is None:
            solved_at = ep + 1
    return dict(
        seed=seed,
        returns=agent.returns,
        solved_at_episode=solved_at,
        env_steps=agent.env_steps,
        plan_ms_median=float(np.median(agent.plan_ms)),
        wall_s=agent.wall_s,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="mbplan/CartPoleSwingUp-v0")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--bfloat16", action="store_true")
    parser.add_argument("--planner", default=None)
    parser.add_argument("--out", type=Path, default=Path("runs/bench_pets"))
    args = parser.parse_args()
    results = []
    for seed in args.seeds:
        results.append(run_seed(args.env, seed, args.episodes, args.out, bfloat16=args.bfloat16,
                                planner=args.planner))  # fmt: skip
        print(json.dumps(results[-1]), flush=True)
    n_solved = sum(r["solved_at_episode"] is not None for r in results)
    print(f"\n{args.env}: solved in {n_solved} of {len(results)} seeds within {args.episodes} episodes")
    for r in results:
        print(f"  seed {r['seed']}: solved at episode {r['solved_at_episode']}, "
              f"{r['plan_ms_median']:.0f} ms/step, {r['wall_s']:.0f} s")  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"results_{args.env.replace('/', '_')}.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
