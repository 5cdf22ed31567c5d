"""Does a pessimistic value below 0 make value-guided MPC dive on Hopper? A diagnostic.

Hopper's episode ends when it falls, and a terminated rollout's terminal value is 0,
while a pessimistic learned ``V = mean - k std`` can be below 0 where the members
disagree: a plan that falls can then score better than one that lives on into states
the value is unsure of. This loads a ``mbplan train vmpc --model simulator`` run's
checkpoint and plays its MPC controller from the evaluation seeds twice, with the
value as trained and with ``V`` floored at 0 (the value of falling), and prints each
episode's length and return, and how often the planned ``V(x_H)`` was below 0.

    python benchmarks/vmpc_value_floor.py RUN_DIR [--episodes 4]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from vmpc_play import load_run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--episodes", type=int, default=4)
    args = parser.parse_args()
    agent = load_run(args.run)
    print(f"{args.run}: checkpoint at {agent.steps} env steps")
    seed0 = agent.eval_seed
    for floor in (False, True):
        for i in range(args.episodes):
            mpc = agent.evaluation_mpc(agent.config.seed + 90_000 + i)
            value = mpc.rollout.terminal_cost
            below = []

            def terminal(x: torch.Tensor, value=value, below=below, floor=floor) -> torch.Tensor:
                c = value(x)  # -V
                below.append(float((c > 0).double().mean()))
                return torch.clamp(c, max=0.0) if floor else c

            mpc.rollout.terminal_cost = terminal
            ep = agent.play_mpc(mpc, seed0 + i)
            print(
                f"V floored at 0: {floor!s:5}  seed {seed0 + i}: {len(ep.rewards):4d} steps, "
                f"return {ep.total:7.1f}, share of x_H with V < 0: {np.mean(below):.3f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
