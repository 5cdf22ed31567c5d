"""Many states at once through the PETS ensemble: batched CEM and iCEM against a loop and the floor.

A 5 x 3 x 200 SiLU ensemble fitted to random Pendulum-v1 transitions, planned through
with PETS's trajectory sampling (TS-inf, P particles) over horizon H, for B states:

- ``plan_batch``: one call for the B states; each planner iteration rolls all
  B x N x P particles through one ensemble forward per step;
- ``loop``: B unbatched plans, one planner and one sampler per state (what a user writes
  without a batch).

Both are warm-started from their previous plans as MPC would, timed interleaved round by
round. The floor is the arithmetic those plans cannot avoid: the ensemble's batched
products and activations alone at the batched call's shapes
(``pets_step_floor.floor_ms``). Figures are per state: a B-state plan's milliseconds / B.

    python benchmarks/batch_pets.py --record benchmarks/data/floors.csv
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import torch
from models import trained_pendulum_ensemble  # benchmarks/models.py
from pets_step_floor import floor_ms
from planners import time_interleaved
from records import append_rows, steal_jiffies, steal_pct

import mbplan
from mbplan.models import DynamicsModel
from mbplan.rollout import TrajectorySampler
from mbplan.types import STATE_SEED_STRIDE

TASK = mbplan.make_task("Pendulum-v1")
LAYERS = [(4, 200), (200, 200), (200, 200), (200, 6)]  # 3 inputs + 1 action; mean and log-variance of 3


def planner(name: str, population: int, iterations: int, seed: int) -> mbplan.Planner:
    cls = mbplan.ICEM if name == "icem" else mbplan.CEM
    return cls([-2.0], [2.0], population, iterations=iterations, seed=seed)


def contenders(
    model: DynamicsModel, name: str, b: int, population: int, iterations: int, particles: int, horizon: int
) -> dict[str, Callable[[], Any]]:
    """The batched call and the loop, each keeping its warm starts between calls."""
    g = torch.Generator().manual_seed(0)
    angles = torch.rand(b, generator=g) * 6.2832 - 3.1416
    states = torch.stack([angles.cos(), angles.sin(), torch.zeros(b)], dim=1)

    def sampler(seed: int) -> TrajectorySampler:
        return TrajectorySampler(model, TASK.cost, num_particles=particles, seed=seed)

    batched_planner, batched_sampler = planner(name, population, iterations, 0), sampler(0)
    warm: list[Any] = [None] * b

    def batched() -> None:
        result = batched_planner.plan_batch(lambda a: batched_sampler(states, a), warm, horizon=horizon)
        warm[:] = list(torch.roll(result.actions, -1, dims=1).unbind(0))

    singles = [
        (planner(name, population, iterations, STATE_SEED_STRIDE * i), sampler(STATE_SEED_STRIDE * i))
        for i in range(b)
    ]
    loop_warm: list[Any] = [None] * b

    def loop() -> None:
        for i, (pl, sa) in enumerate(singles):
            result = pl.plan(lambda a, s=sa, x=states[i]: s(x, a), loop_warm[i], horizon=horizon)
            loop_warm[i] = torch.roll(result.actions, -1, dims=0)

    return {"plan_batch": batched, "loop": loop}


def calls_of(name: str, population: int, iterations: int, horizon: int) -> dict[int, int]:
    """How many candidates each of a plan's objective calls scores (iCEM's decay)."""
    counts: dict[int, int] = {}

    def count(actions: torch.Tensor) -> torch.Tensor:
        counts[actions.shape[0]] = counts.get(actions.shape[0], 0) + 1
        return actions.pow(2).sum(dim=(1, 2))

    planner(name, population, iterations, 0).plan(count, horizon=horizon)
    return counts


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--population", type=int, default=200)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--particles", type=int, default=20)
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--planners", nargs="+", default=["cem", "icem"], choices=["cem", "icem"])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=5, help="calls per floor figure")
    p.add_argument("--record", help="append the rows to this CSV (benchmarks/data/floors.csv)")
    args = p.parse_args()
    b, n, it, pp, h = args.batch, args.population, args.iterations, args.particles, args.horizon
    ens, _ = trained_pendulum_ensemble(0)
    model = DynamicsModel(ens, 3, 1)
    rows = []
    for name in args.planners:
        calls = calls_of(name, n, it, h)
        shapes = dict(
            members=5, particles=pp, horizon=h, layers=LAYERS, calls={b * k: c for k, c in calls.items()}
        )
        products, acts, gflops = floor_ms(
            shapes, torch.float32, args.repeats, torch.Generator().manual_seed(1)
        )
        floor = (products + acts) / b
        before = steal_jiffies()
        ms = time_interleaved(contenders(model, name, b, n, it, pp, h), args.rounds, warmup=1)
        stolen = round(steal_pct(before, steal_jiffies()), 1)
        settings = f"B {b}, {name} {n} x {it}, calls {calls}, P {pp}, H {h}, E 5, layers {LAYERS}"
        what = f"PETS ensemble, {b} Pendulum states, {name.upper()} {n} x {it}, P {pp}, H {h}"
        rows.append(
            dict(
                what=what,
                settings=settings,
                figure="floor per state (products + activations)",
                ms="",
                floor_ms=round(floor, 1),
                ratio="",
                gflops=round(gflops),
                steal_pct=stolen,
            )
        )
        for contender, t in ms.items():
            per_state = t / b
            ratio = round(per_state / floor, 2)
            rows.append(dict(what=what, settings=settings, figure=f"{contender}, ms per state",
                             ms=round(per_state, 1), floor_ms=round(floor, 1), ratio=ratio,
                             gflops=round(gflops), steal_pct=stolen))  # fmt: skip
            print(f"{name:5s} {contender:10s} {per_state:8.1f} ms per state ({t:.0f} ms per {b}-state plan), "
                  f"{per_state / floor:.2f}x the floor {floor:.1f} ms", flush=True)  # fmt: skip
        print(f"{name:5s} loop / plan_batch: {ms['loop'] / ms['plan_batch']:.2f}x", flush=True)
    if args.record:
        append_rows(args.record, rows, dtype="float32", threads=torch.get_num_threads())


if __name__ == "__main__":
    main()
