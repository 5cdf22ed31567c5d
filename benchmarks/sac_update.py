"""Milliseconds per SAC update (Hopper's sizes, batch 256), float32 against bfloat16 autocast.

Times ``mbplan.agents.SACLearner.update`` on fixed random batches (11-D observations,
3-D actions, SB3's 256-256 networks), the two variants interleaved round by round so
drift on a shared machine hits both alike; prints the median of each and their ratio.
The autocast variant wraps each update in ``torch.autocast("cpu", torch.bfloat16)``
(products in bfloat16 on AMX, weights and Adam in float32); it is measured here, not
used by the library. ``--profile`` adds a ``torch.profiler`` table of the float32 update.

Run: ``python benchmarks/sac_update.py [--threads 2] [--rounds 7] [--profile]``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch

from mbplan.agents.sac import SACConfig, SACLearner
from mbplan.buffer import TransitionBatch

OBS_DIM, ACT_DIM, BATCH = 11, 3, 256


class AutocastLearner(SACLearner):
    """The same update with its products in bfloat16."""

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return super().update(batch)


def batches(n: int, seed: int) -> list[TransitionBatch]:
    rng = np.random.default_rng(seed)
    return [
        TransitionBatch(
            obs=rng.standard_normal((BATCH, OBS_DIM), dtype=np.float32),
            action=rng.uniform(-1, 1, (BATCH, ACT_DIM)).astype(np.float32),
            next_obs=rng.standard_normal((BATCH, OBS_DIM), dtype=np.float32),
            reward=rng.standard_normal(BATCH).astype(np.float32),
            terminated=np.zeros(BATCH, dtype=bool),
            truncated=np.zeros(BATCH, dtype=bool),
        )
        for _ in range(n)
    ]


def ms_per_update(learner: Any, data: list[TransitionBatch], n: int) -> float:
    t0 = time.perf_counter()
    for i in range(n):
        learner.update(data[i % len(data)])
    return (time.perf_counter() - t0) / n * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--updates", type=int, default=50, help="updates per round and variant")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    data = batches(50, args.seed)
    learners = {
        "float32": SACLearner(OBS_DIM, ACT_DIM, SACConfig(), args.seed),
        "bfloat16 autocast": AutocastLearner(OBS_DIM, ACT_DIM, SACConfig(), args.seed),
    }
    for learner in learners.values():
        ms_per_update(learner, data, 20)  # warm up
    times: dict[str, list[float]] = {k: [] for k in learners}
    for _ in range(args.rounds):
        for name, learner in learners.items():
            times[name].append(ms_per_update(learner, data, args.updates))
    med = {k: float(np.median(v)) for k, v in times.items()}
    for name, m in med.items():
        print(f"{name:18s}: {m:.2f} ms per update (median of {args.rounds} rounds, {args.threads} threads)")
    print(f"float32 / autocast: {med['float32'] / med['bfloat16 autocast']:.2f}x")
    if args.profile:
        from torch import profiler

        learner = learners["float32"]
        with profiler.profile(activities=[profiler.ProfilerActivity.CPU]) as prof:
            ms_per_update(learner, data, 50)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
