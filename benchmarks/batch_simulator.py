"""MuJoCo as the model for many states at once: B physics states in one ``mujoco.rollout`` call.

HalfCheetah-v5, CEM (N samples, H steps, K iterations, the nominal plan kept) planned
through ``SequenceRolloutCost`` over ``MujocoSimulator`` from B mid-motion physics
states: ``plan_batch`` (each iteration rolls all B x N sequences in one call of MuJoCo's
thread pool) against B unbatched plans in a loop (one planner per state, N sequences per
call). Both warm-started from their previous plans, timed interleaved round by round.

    python benchmarks/batch_simulator.py --record benchmarks/data/batch_simulator.csv
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch
from planners import time_interleaved
from records import append_rows, steal_jiffies, steal_pct

import mbplan
from mbplan import CEM, SequenceRolloutCost
from mbplan.models import MujocoSimulator
from mbplan.types import STATE_SEED_STRIDE

FIELDS = ["what", "batch", "samples", "horizon", "iterations", "ms_per_plan", "ms_per_state", "vs_loop",
          "sim_threads", "steal_pct", "cpu", "cpu_family_model", "cpu_kind", "threads", "command", "date",
          "commit"]  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--samples", type=int, default=128)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--sim-threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--record", type=Path, help="append the rows to this CSV")
    args = p.parse_args()
    b, n, h, k = args.batch, args.samples, args.horizon, args.iterations
    task = mbplan.make_task(args.env)
    envs = [task.make_env() for _ in range(b)]
    for i, env in enumerate(envs):  # B states mid-motion
        env.reset(seed=i)
        env.action_space.seed(i)
        for _ in range(50):
            env.step(env.action_space.sample())
    sim = MujocoSimulator(envs[0], nthread=args.sim_threads)
    states = torch.as_tensor(np.stack([sim.get_state(e) for e in envs]))
    rollout = SequenceRolloutCost(sim, task.physics_cost)
    space = envs[0].action_space

    def planner(seed: int) -> CEM:
        return CEM.from_space(space, num_samples=n, iterations=k, init_std=0.5, seed=seed, keep_nominal=True)

    batched_planner = planner(0)
    warm: list[Any] = [None] * b

    def batched() -> None:
        result = batched_planner.plan_batch(lambda a: rollout(states, a), warm, horizon=h)
        warm[:] = list(torch.roll(result.actions, -1, dims=1).unbind(0))

    singles = [planner(STATE_SEED_STRIDE * i) for i in range(b)]
    loop_warm: list[Any] = [None] * b

    def loop() -> None:
        for i, pl in enumerate(singles):
            result = pl.plan(lambda a, x=states[i]: rollout(x, a), loop_warm[i], horizon=h)
            loop_warm[i] = torch.roll(result.actions, -1, dims=0)

    before = steal_jiffies()
    ms = time_interleaved({"plan_batch": batched, "loop of B plans": loop}, args.rounds, warmup=1)
    stolen = round(steal_pct(before, steal_jiffies()), 1)
    rows = []
    for what, t in ms.items():
        rows.append(dict(what=f"mbplan {what}, {args.env} simulator", batch=b, samples=n, horizon=h,
                         iterations=k, ms_per_plan=round(t, 1), ms_per_state=round(t / b, 2),
                         vs_loop=round(ms["loop of B plans"] / t, 2), sim_threads=args.sim_threads,
                         steal_pct=stolen))  # fmt: skip
        print(f"{what:16s} {t:8.1f} ms per {b}-state plan, {t / b:7.2f} ms per state", flush=True)
    print(f"loop / plan_batch: {ms['loop of B plans'] / ms['plan_batch']:.2f}x")
    sim.close()
    if args.record:
        append_rows(args.record, rows, FIELDS, threads=torch.get_num_threads())


if __name__ == "__main__":
    main()
