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
of mbplan's update. ``--floor`` adds the update's floor on this CPU: the time its matrix
products take (those of a ``torch.profiler`` trace of mbplan's eager update, re-run alone
on fresh operands of their shapes: :class:`Products`), what the rest of the update costs
beyond them, and the floor of an
env step of MBPO at ``--gradient-steps`` updates; ``--record FILE`` appends those figures
to a CSV with the CPU, the command, date and commit. ``--env`` takes the sizes of another
env (InvertedPendulum-v5: 4-D observations, 1-D actions).

Run: ``python benchmarks/sac_update.py [--threads 2] [--rounds 11] [--profile] [--floor]
[--env Hopper-v5] [--record benchmarks/data/floors.csv]``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch
from records import steal_jiffies, steal_pct

from mbplan.agents.sac import AutogradSACLearner, SACConfig, SACLearner
from mbplan.buffer import TransitionBatch

BATCH = 256
OBS_DIM, ACT_DIM, ENV = 11, 3, "Hopper-v5"  # --env sets them
#: The matrix products of an update: what its floor counts.
#: (``aten::linear`` and ``aten::matmul`` call these, so are not counted twice.)
PRODUCTS = ("aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm", "aten::addbmm")
#: How many tensor operands each takes (an ``out=`` tensor in a trace comes after them).
OPERANDS = {"aten::mm": 2, "aten::bmm": 2, "aten::addmm": 3, "aten::baddbmm": 3, "aten::addbmm": 3}


def batches(
    n: int, seed: int, obs_dim: int | None = None, act_dim: int | None = None
) -> list[TransitionBatch]:
    """``n`` random batches of ``BATCH`` transitions (``obs_dim``, ``act_dim``: default --env's)."""
    rng = np.random.default_rng(seed)
    nx, nu = obs_dim or OBS_DIM, act_dim or ACT_DIM
    return [
        TransitionBatch(
            obs=rng.standard_normal((BATCH, nx), dtype=np.float32),
            action=rng.uniform(-1, 1, (BATCH, nu)).astype(np.float32),
            next_obs=rng.standard_normal((BATCH, nx), dtype=np.float32),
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

        env = gym.make(ENV)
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
    p.add_argument("--no-bf16", action="store_true", help="leave the bfloat16 variants out")
    p.add_argument("--env", default="Hopper-v5", help="the env whose sizes the networks take")
    p.add_argument(
        "--floor", action="store_true", help="the update's products alone, and an MBPO step's floor"
    )
    p.add_argument("--gradient-steps", type=int, default=20, help="G, for the MBPO step's floor")
    p.add_argument("--record", default=None, help="append the floor figures to this CSV")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    global OBS_DIM, ACT_DIM, ENV
    import gymnasium as gym

    shell = gym.make(args.env)
    OBS_DIM, ACT_DIM, ENV = shell.observation_space.shape[0], shell.action_space.shape[0], args.env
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
    if args.no_bf16:
        variants = {k: v for k, v in variants.items() if "bf16" not in k}
    if not args.no_sb3:
        try:
            variants["sb3"] = SB3(data, args.seed)
        except ImportError:
            print("stable-baselines3 not installed (pip install -e '.[bench]'): SB3 left out")
    if args.floor:
        variants["products"] = Products(variants["mbplan"])
    for v in variants.values():
        ms_per_update(v, 20)  # warm up
    before = steal_jiffies()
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
    if args.floor:
        flop = variants["products"].flop
        floor(med, flop, steal_pct(before, steal_jiffies()), args)


class Products:
    """The matrix products of some work, alone: ``run(n)`` does ``n`` times the work's products.

    The products and their shapes come from a ``torch.profiler`` trace of the work (``learner``'s
    eager update, or with :meth:`of` any function); each is called as often per unit of work
    as in the trace, on fresh contiguous operands of its shapes (so no transposed view slows
    it): the work's arithmetic, without the rest of it. Timed in the rounds beside the
    variants.
    """

    def __init__(self, learner: Learner | None = None, n: int = 10) -> None:
        self.calls: list[tuple[Any, list[torch.Tensor], int]] = []
        self.flop = 0.0  # per unit of work
        if learner is not None:
            learner.run(5)
            self._trace(lambda: learner.run(n), n)

    @classmethod
    def of(cls, work: Any) -> Products:
        """The products of one call of ``work()``."""
        products = cls()
        products._trace(work, 1)
        return products

    def _trace(self, work: Any, n: int) -> None:
        from torch import profiler

        with profiler.profile(activities=[profiler.ProfilerActivity.CPU], record_shapes=True) as prof:
            work()
        for e in prof.key_averages(group_by_input_shape=True):
            if e.key not in PRODUCTS:
                continue
            shapes = [list(sh) for sh in e.input_shapes if isinstance(sh, list | tuple) and len(sh) > 0]
            operands = [torch.randn(*sh) for sh in shapes[: OPERANDS[e.key]]]
            count = max(1, round(e.count / n))
            self.calls.append((getattr(torch.ops.aten, e.key.removeprefix("aten::")), operands, count))
            a, b = operands[-2], operands[-1]  # the two factors (a bias comes first)
            self.flop += count * 2 * a.numel() * b.shape[-1]

    def run(self, n: int) -> None:
        with torch.inference_mode():
            for _ in range(n):
                for op, operands, count in self.calls:
                    for _ in range(count):
                        op(*operands)


def floor(med: dict[str, float], flop: float, steal: float, args: argparse.Namespace) -> None:
    """The update against its matrix products alone, and an MBPO env step's floor at G updates."""
    from records import append_rows

    from mbplan.speed import cpu_description

    update_ms, products = med["mbplan"], med["products"]
    gflops = flop / (products * 1e-3) / 1e9
    cpu = cpu_description()
    g = args.gradient_steps
    print(f"{cpu['cpu']} (family/model {cpu['cpu_family_model']}, {cpu['cpu_kind']}), {args.threads} threads")
    print(f"floor: the update's products alone {products:.2f} ms ({gflops:.0f} GFLOPS); the update "
          f"{update_ms:.2f} ms, {update_ms / products:.2f}x its products; steal {steal:.1f}%")  # fmt: skip
    print(f"MBPO at G = {g}: the updates' floor {g * products:.0f} ms per env step "
          f"({g * update_ms:.0f} ms as they run)")  # fmt: skip
    if args.record:
        settings = f"{args.env} sizes ({OBS_DIM} obs, {ACT_DIM} actions), 256-256 networks, batch {BATCH}"
        rows = [
            dict(what=f"SAC update ({name})", figure="update / its products alone", ms=f"{ms:.2f}",
                 floor_ms=f"{products:.2f}", ratio=f"{ms / products:.2f}")
            for name, ms in med.items() if name != "products"
        ]  # fmt: skip
        rows.append(dict(what=f"MBPO env step, {g} updates (eager)", figure="G x (update / products)",
                         ms=f"{g * update_ms:.1f}", floor_ms=f"{g * products:.1f}",
                         ratio=f"{update_ms / products:.2f}"))  # fmt: skip
        append_rows(args.record, rows, settings=settings, dtype="float32 (bf16 rows: bfloat16)",
                    steal_pct=f"{steal:.1f}", gflops=f"{gflops:.0f}")  # fmt: skip


if __name__ == "__main__":
    main()
