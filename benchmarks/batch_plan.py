"""Planning for many states at once: mbplan's batched MPPI against a loop and pytorch_mppi.

MPPI on the Pendulum-v1 dynamics, N samples, horizon H, for B states per command, all in
one run with the contenders interleaved round by round:

- ``mbplan plan_batch``: one call for the B states (one rollout of all B x N candidates),
  eager and with the rollout compiled;
- ``mbplan loop``: B unbatched plans, one planner per state (what a user writes without
  a batch), eager and compiled;
- ``pytorch_mppi MPPI_Batched``: pytorch_mppi 0.9's ``command`` for B environments.

Each contender plans from the same B states (angles spread over the circle, at rest),
warm-started from its previous plan as MPC would. The figure is milliseconds per B-state
plan (median over rounds) and states planned per second.

    python benchmarks/batch_plan.py --record benchmarks/data/batch_plan.csv
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from planners import time_interleaved  # the same interleaved timing as the single-state table
from records import append_rows, steal_jiffies, steal_pct

import mbplan
from mbplan import MPPI, RolloutCost

torch._dynamo.config.recompile_limit = 64  # one compile per batch size; none may fall back to eager
torch._dynamo.config.cache_size_limit = 64

TASK = mbplan.make_task("Pendulum-v1")
FIELDS = ["what", "batch", "samples", "horizon", "ms_per_plan", "ms_per_state", "states_per_s", "vs_peer",
          "steal_pct", "cpu", "cpu_family_model", "cpu_kind", "threads", "command", "date",
          "commit"]  # fmt: skip


def starts(b: int) -> torch.Tensor:
    """``(B, 3)`` Pendulum observations: angles spread over the circle, at rest."""
    th = torch.linspace(0.0, 2 * math.pi, b + 1)[:b] + math.pi
    return torch.stack([torch.cos(th), torch.sin(th), torch.zeros(b)], dim=1)


def ours_batched(b: int, n: int, h: int, compiled: bool) -> Callable[[], Any]:
    planner = MPPI([-2.0], [2.0], n, noise_std=1.0, temperature=1.0, seed=0)
    rollout = RolloutCost(TASK.dynamics, TASK.cost, compile=compiled)
    x = starts(b)
    plan = {"warm": None}

    def run() -> Any:
        r = planner.plan_batch(lambda a: rollout(x, a), plan["warm"], horizon=h, batch=b)
        plan["warm"] = torch.cat([r.actions[:, 1:], r.actions[:, -1:]], dim=1)  # MPC's shift
        return r

    return run


def ours_loop(b: int, n: int, h: int, compiled: bool) -> Callable[[], Any]:
    planners = [MPPI([-2.0], [2.0], n, noise_std=1.0, temperature=1.0, seed=i) for i in range(b)]
    rollout = RolloutCost(TASK.dynamics, TASK.cost, compile=compiled)
    x = starts(b)
    warm: list[torch.Tensor | None] = [None] * b

    def run() -> Any:
        for i, p in enumerate(planners):
            r = p.plan(rollout.objective(x[i]), warm[i], horizon=h)
            warm[i] = torch.cat([r.actions[1:], r.actions[-1:]])
        return warm

    return run


def peer_batched(b: int, n: int, h: int) -> Callable[[], Any]:
    from pytorch_mppi import MPPI_Batched

    peer = MPPI_Batched(
        TASK.dynamics, lambda x, u: TASK.cost(x, u, x), 3, torch.tensor([[1.0]]), b,
        num_samples=n, horizon=h, lambda_=1.0, u_min=torch.tensor([-2.0]), u_max=torch.tensor([2.0]),
    )  # fmt: skip
    x = starts(b)
    return lambda: peer.command(x)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32, 128])
    p.add_argument("--samples", type=int, default=1024)
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--no-compiled", action="store_true", help="eager contenders only")
    p.add_argument("--record", type=Path, help="append the rows to this CSV")
    args = p.parse_args()
    torch.manual_seed(0)  # pytorch_mppi draws from the global generator
    n, h = args.samples, args.horizon
    rows = []
    for b in args.batches:
        fns = {
            "mbplan plan_batch (eager)": ours_batched(b, n, h, False),
            "mbplan loop of B plans (eager)": ours_loop(b, n, h, False),
            "pytorch_mppi MPPI_Batched": peer_batched(b, n, h),
        }
        if not args.no_compiled:
            fns["mbplan plan_batch (compiled)"] = ours_batched(b, n, h, True)
            fns["mbplan loop of B plans (compiled)"] = ours_loop(b, n, h, True)
        rounds = max(3, args.rounds if b <= 32 else args.rounds // 3)
        before = steal_jiffies()
        ms = time_interleaved(fns, rounds)  # 3 warm-up calls each: a compiled one compiles there
        stolen = steal_pct(before, steal_jiffies())  # the host's share of this CPU while it ran
        peer = ms["pytorch_mppi MPPI_Batched"]
        for what, t in ms.items():
            row = dict(what=what, batch=b, samples=n, horizon=h, ms_per_plan=round(t, 3),
                       ms_per_state=round(t / b, 4), states_per_s=round(1e3 * b / t, 1),
                       vs_peer=round(peer / t, 2), steal_pct=stolen)  # fmt: skip
            rows.append(row)
            print(f"B={b:4d}  {what:36s} {t:9.2f} ms  {t / b:7.3f} ms/state  {peer / t:5.2f}x the peer",
                  flush=True)  # fmt: skip
    if args.record:
        append_rows(args.record, rows, FIELDS)


if __name__ == "__main__":
    main()
