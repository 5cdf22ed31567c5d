"""Ensemble forward throughput, float32 against bfloat16, batched against a member loop.

The network is PETS's: 5 members x 3 hidden layers x 200 units (SiLU), inputs of a
cart-pole-sized model (state 5 + action 1), trained briefly on Pendulum data so the
bfloat16 error is measured on a real model. For each batch size the script times

- mbplan's batched ``predict`` (one ``baddbmm`` per layer for all members, into
  reused buffers),
- the same weights run member by member through ``torch.nn.functional.linear`` (the
  Python loop over members that batching avoids), in the same run,

in float32 and in bfloat16, and reports predictions per second (rows x members) and
the one-step error of bfloat16 against float32.

Run: ``python benchmarks/models.py [--quick] [--out results.json]``.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

import mbplan
from mbplan.models import DynamicsModel, ProbabilisticEnsemble


def trained_pendulum_ensemble(seed: int = 0) -> tuple[ProbabilisticEnsemble, torch.Tensor]:
    """A 5 x 3 x 200 ensemble fit for a few epochs on random Pendulum transitions."""
    task = mbplan.make_task("Pendulum-v1")
    env = task.make_env()
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(2000):
        a = env.action_space.sample()
        nxt, _, term, trunc, _ = env.step(a)
        rows.append((obs, a, nxt))
        obs = nxt if not (term or trunc) else env.reset()[0]
    o, a, n = (np.array(c) for c in zip(*rows, strict=True))
    ens = ProbabilisticEnsemble(4, 3, num_members=5, hidden=200, depth=3, seed=seed)
    model = DynamicsModel(ens, 3, 1)
    model.fit(o, a, n, epochs=20, patience=5)
    return ens, model.inputs(torch.as_tensor(o), torch.as_tensor(a))


def member_loop(ens: ProbabilisticEnsemble, x: torch.Tensor) -> torch.Tensor:
    """The same network, one member at a time (the baseline batching avoids)."""
    outs = []
    for e in range(ens.num_members):
        h = x
        for i, (w, b) in enumerate(zip(ens.weights, ens.biases, strict=True)):
            h = F.linear(h, w[e].T, b[e, 0])
            if i < len(ens.weights) - 1:
                h = F.silu(h)
        outs.append(h)
    return torch.stack(outs)


def median_ms(fn: Callable[[], Any], reps: int, warmup: int = 2) -> float:
    """Median milliseconds of ``reps`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    sizes = [10_000, 50_000] if args.quick else [10_000, 50_000, 100_000, 200_000]
    reps = 3 if args.quick else 7
    torch.manual_seed(0)  # only the synthetic query rows below; the models use their own seeds
    ens32, data_inputs = trained_pendulum_ensemble()
    ens16 = copy.deepcopy(ens32).to(torch.bfloat16)  # for the member loop
    ens_bf16 = copy.deepcopy(ens32)
    ens_bf16.inference_dtype = torch.bfloat16  # float32 parameters, bfloat16 forward
    machine = dict(python=platform.python_version(), torch=torch.__version__, threads=torch.get_num_threads())
    print(f"machine: {machine}; ensemble 5 x 3 x 200, in=4, out=3")
    results: dict[str, Any] = {"machine": machine, "rows": {}}
    e = ens32.num_members
    for n in sizes:
        idx = torch.randint(0, data_inputs.shape[0], (n,), generator=torch.Generator().manual_seed(n))
        x32 = data_inputs[idx]
        xn32 = ((x32 - ens32.x_mean) / ens32.x_std).unsqueeze(0).expand(e, -1, -1).contiguous()
        xn16 = xn32.to(torch.bfloat16)
        with torch.no_grad():
            # predict() includes the normalisation; the loop gets normalised inputs for free.
            timings = {
                "batched f32": median_ms(lambda x=x32: ens32.predict(x), reps),
                "batched bf16": median_ms(lambda x=x32: ens_bf16.predict(x), reps),
                "member loop f32": median_ms(lambda x=xn32[0]: member_loop(ens32, x), reps),
                "member loop bf16": median_ms(lambda x=xn16[0]: member_loop(ens16, x), reps),
            }
            m32, _ = ens32.predict(x32)
            m16, _ = ens_bf16.predict(x32)
        scale = m32.std(dim=(0, 1))
        rel_err = float(((m16.float() - m32).abs() / scale).mean())
        row = {k: {"ms": v, "predictions_per_s": n * e / (v / 1e3)} for k, v in timings.items()}
        row["bf16_mean_abs_error_over_target_std"] = rel_err
        results["rows"][str(n)] = row
        print(f"\nbatch {n:,} rows:")
        for k, v in timings.items():
            print(f"  {k:18s} {v:9.2f} ms   {n * e / (v / 1e3) / 1e6:7.2f} M predictions/s")
        print(f"  bf16 vs f32 one-step error: {rel_err:.4f} of the next-state std")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
