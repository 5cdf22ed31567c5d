"""Milliseconds per SAC update (Hopper's sizes, batch 256): mbplan against autograd and SB3.

Times, on the same fixed random batches (11-D observations, 3-D actions, SB3's 256-256
networks), interleaved round by round so drift on a shared machine hits all alike:

- ``mbplan``: :class:`mbplan.agents.SACLearner`, the hand-written gradients;
- ``mbplan-bf16``: the same, eager, with ``bfloat16=True`` (hidden-to-hidden products in
  bfloat16: fast with AMX, emulated and slow on a CPU without native bfloat16);
- ``mbplan-compiled``: the same with ``compile=True`` (the update as one
  ``torch.compile`` graph; compiled before timing starts);
- ``mbplan-compiled-bf16``: compiled, with ``bfloat16=True`` (hidden-to-hidden
  products in bfloat16);
- ``autograd``: :class:`mbplan.agents.sac.AutogradSACLearner`, the same losses and
  order with autograd's gradients (what ``SACLearner`` did before);
- ``sb3`` (when Stable-Baselines3 is installed, the ``bench`` extra): ``SAC.train`` of
  SB3 with the same sizes, per gradient step (it samples its own replay buffer of
  the same transitions each step, which the others do not: ~0.1 ms here).

Prints the median of each and the ratios. ``--profile`` adds a ``torch.profiler`` table
of mbplan's update.

Run: ``python benchmarks/sac_update.py [--threads 2] [--rounds 11] [--profile]``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch

from mbplan.agents.sac import AutogradSACLearner, SACConfig, SACLearner
from mbplan.buffer import TransitionBatch

OBS_DIM, ACT_DIM, BATCH = 11, 3, 256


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


class Learner:
    """An mbplan learner: ``run(n)`` does ``n`` updates over the fixed batches."""

    def __init__(self, learner: SACLearner, data: list[TransitionBatch]) -> None:
        self.learner, self.data, self.i = learner, data, 0

    def run(self, n: int) -> None:
        for _ in range(n):
            self.learner.update(self.data[self.i % len(self.data)])
            self.i += 1


class SB3:
    """SB3's SAC on a Hopper-v5 shell, its buffer filled with the same transitions."""

    def __init__(self, data: list[TransitionBatch], seed: int) -> None:
        import gymnasium as gym
        from stable_baselines3 import SAC as SB3SAC
        from stable_baselines3.common.logger import configure

        env = gym.make("Hopper-v5")
        self.model = SB3SAC("MlpPolicy", env, seed=seed, device="cpu", learning_starts=0)
        self.model.set_logger(configure(None, []))
        scale = env.action_space.high
        for b in data:
            for j in range(BATCH):
                self.model.replay_buffer.add(
                    b.obs[j : j + 1], b.next_obs[j : j + 1], b.action[j : j + 1] * scale,
                    b.reward[j : j + 1], b.terminated[j : j + 1], [{}],
                )  # fmt: skip

    def run(self, n: int) -> None:
        self.model.train(gradient_steps=n, batch_size=BATCH)


def ms_per_update(variant: Any, n: int) -> float:
    t0 = time.perf_counter()
    variant.run(n)
    return (time.perf_counter() - t0) / n * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=11)
    p.add_argument("--updates", type=int, default=50, help="updates per round and variant")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-sb3", action="store_true", help="leave SB3 out")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--no-compiled", action="store_true", help="leave the compiled variant out")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    data = batches(50, args.seed)
    variants: dict[str, Any] = {
        "mbplan": Learner(SACLearner(OBS_DIM, ACT_DIM, SACConfig(compile=False), args.seed), data),
        "mbplan-bf16": Learner(
            SACLearner(OBS_DIM, ACT_DIM, SACConfig(compile=False, bfloat16=True), args.seed), data
        ),
        "mbplan-compiled": Learner(SACLearner(OBS_DIM, ACT_DIM, SACConfig(compile=True), args.seed), data),
        "mbplan-compiled-bf16": Learner(
            SACLearner(OBS_DIM, ACT_DIM, SACConfig(compile=True, bfloat16=True), args.seed), data
        ),
        "autograd": Learner(AutogradSACLearner(OBS_DIM, ACT_DIM, SACConfig(compile=False), args.seed), data),
    }
    if args.no_compiled:
        del variants["mbplan-compiled"], variants["mbplan-compiled-bf16"]
    if not args.no_sb3:
        try:
            variants["sb3"] = SB3(data, args.seed)
        except ImportError:
            print("stable-baselines3 not installed (pip install -e '.[bench]'): SB3 left out")
    for v in variants.values():
        ms_per_update(v, 20)  # warm up
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.rounds):
        for name, v in variants.items():
            times[name].append(ms_per_update(v, args.updates))
    med = {k: float(np.median(v)) for k, v in times.items()}
    for name, m in med.items():
        print(
            f"{name:20s}: {m:.2f} ms per update "
            f"(median of {args.rounds} rounds of {args.updates}, {args.threads} threads)"
        )
    for name in med:
        if name != "mbplan":
            print(f"{name} / mbplan: {med[name] / med['mbplan']:.2f}x")
    if args.profile:
        from torch import profiler

        with profiler.profile(activities=[profiler.ProfilerActivity.CPU]) as prof:
            ms_per_update(variants["mbplan"], 50)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
