"""What a PETS planning step at mbrl-lib's cart-pole settings cannot go below on this CPU.

The step (CEM 500 x 5 iterations, 20 particles, horizon 15, a 5-member ensemble of
200-wide MLPs with 3 hidden layers and SiLU) is 75 forwards of the ensemble on 10 000
rows (2 000 per member). This times, alone and at the step's shapes in bfloat16, the
four batched products of one forward (``torch.baddbmm``, as ``ProbabilisticEnsemble``'s
inference path makes them) and its three in-place SiLUs, and multiplies by 75: the
step's arithmetic without any of the planner's own work. Medians of ``--repeats`` calls.

Run: ``python benchmarks/pets_step_floor.py [--threads 2] [--seed 0]``.
"""

from __future__ import annotations

import argparse
from functools import partial

import torch
import torch.nn.functional as F
from models import median_ms  # benchmarks/models.py

MEMBERS, ROWS = 5, 2_000  # 500 candidates x 20 particles, shared by the 5 members
LAYERS = [(6, 200), (200, 200), (200, 200), (200, 8)]  # cart-pole: 5 features + 1 action in, 4 x 2 out
FORWARDS = 5 * 15  # iterations x horizon


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--float32", action="store_true", help="in float32 instead of bfloat16")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(args.seed)
    dtype = torch.float32 if args.float32 else torch.bfloat16

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen).to(dtype)

    print(f"{args.threads} threads, {dtype}, {MEMBERS} members x {ROWS} rows, median of {args.repeats}")
    with torch.inference_mode():
        products = 0.0
        for d_in, d_out in LAYERS:
            h, w, b = randn(MEMBERS, ROWS, d_in), randn(MEMBERS, d_in, d_out), randn(MEMBERS, 1, d_out)
            out = torch.empty(MEMBERS, ROWS, d_out, dtype=dtype)
            ms = median_ms(partial(torch.baddbmm, b, h, w, out=out), args.repeats, warmup=10)
            gflops = 2 * MEMBERS * ROWS * d_in * d_out / ms / 1e6
            print(f"  product {d_in:3d} -> {d_out:3d}: {ms:6.3f} ms ({gflops:4.0f} GFLOPS)")
            products += ms
        act = randn(MEMBERS, ROWS, 200)
        silu = median_ms(lambda: F.silu(act, inplace=True), args.repeats, warmup=10)
        print(f"  in-place SiLU on {MEMBERS} x {ROWS} x 200: {silu:6.3f} ms")
    forward = products + 3 * silu
    print(f"one forward: products {products:.3f} ms + 3 SiLUs {3 * silu:.3f} ms = {forward:.3f} ms")
    print(
        f"x {FORWARDS} forwards per planning step: products {FORWARDS * products / 1e3:.3f} s, "
        f"SiLUs {FORWARDS * 3 * silu / 1e3:.3f} s, together {FORWARDS * forward / 1e3:.3f} s"
    )


if __name__ == "__main__":
    main()
