"""What a PETS planning step cannot go below on this CPU, and how far the step is above it.

The step is many forwards of the ensemble: for each plan call of the planner (N
candidates), H forwards on N x P rows spread over the E members. This times, alone and
at the step's shapes, the batched products of one forward (``torch.baddbmm``, as
``ProbabilisticEnsemble``'s inference path makes them) and its in-place activations,
and adds them up over the step's forwards: the step's arithmetic without any of the
planner's own work (sampling, sorting, the cost, the particles' bookkeeping).

Two settings:

- no ``--env``: mbrl-lib's cart-pole step (CEM 500 x 5 iterations, 20 particles, H 15,
  5 members of 200 x 3 hidden units with SiLU, 6 inputs and 8 outputs): 75 forwards on
  10 000 rows;
- ``--env ID``: the step of ``mbplan train pets --env ID`` as typed (the task's PETS
  defaults, iCEM's decaying population included, the particles this CPU's auto rule
  takes unless ``--particles`` is given): the planner is run once on a
  counting objective to find how many candidates each call scores, and the network's
  sizes are the task's. ``--step`` then also times the step itself (``MPC.act`` of a
  PETS agent whose ensemble was fitted to one random episode) and prints its ratio to
  the floor.

Products and activations are in bfloat16 by default, or in the dtype the run's auto rule
picks for this CPU with ``--auto`` (float32 where bfloat16 is emulated), or float32 with
``--float32``. ``--record FILE`` appends one row per figure to a CSV (what, settings, the
CPU and its vector extensions, the figures, the command, date and commit). Medians of
``--repeats`` calls.

Run: ``python benchmarks/pets_step_floor.py [--env Pendulum-v1 --auto --step] [--threads 2]
[--seed 0] [--record benchmarks/data/floors.csv]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F
from models import median_ms  # benchmarks/models.py
from records import append_rows, steal_jiffies, steal_pct

from mbplan.speed import choose_bfloat16, choose_particles, cpu_description

#: mbrl-lib's cart-pole step: 500 candidates x 20 particles over 5 members, 5 x 15 forwards.
CARTPOLE = dict(
    members=5, particles=20, horizon=15, calls={500: 5}, layers=[(6, 200), (200, 200), (200, 200), (200, 8)]
)


def step_shapes(env: str, seed: int, particles: int | None = None) -> tuple[dict, object]:
    """The PETS step of ``mbplan train pets --env env`` as typed: members, particles (auto on
    this CPU unless given), horizon, the candidates each plan call scores (``{N: calls}``),
    the layers, and the agent's config."""
    import dataclasses

    from mbplan.agents import PETSConfig
    from mbplan.models.ensemble import ensemble_dynamics
    from mbplan.planners import make_planner
    from mbplan.tasks import make_task

    cfg = PETSConfig.for_env(env, seed=seed, particles=particles)
    cfg = dataclasses.replace(cfg, particles=int(choose_particles(cfg.particles, cfg.ensemble_size).value))
    task = make_task(env)
    envi = task.make_env()
    obs_dim, act_dim = envi.observation_space.shape[0], envi.action_space.shape[0]
    ensemble, _ = ensemble_dynamics(task, obs_dim, act_dim, members=cfg.ensemble_size, hidden=cfg.hidden,
                                    depth=cfg.depth, seed=seed, device="cpu")  # fmt: skip
    layers = [(int(w.shape[1]), int(w.shape[2])) for w in ensemble.weights]
    planner = make_planner(cfg.planner, envi.action_space, samples=cfg.population, iterations=cfg.iterations,
                           elite_fraction=cfg.elite_fraction, seed=seed)  # fmt: skip
    calls: Counter[int] = Counter()
    gen = torch.Generator().manual_seed(seed)

    def counting(actions: torch.Tensor) -> torch.Tensor:
        calls[actions.shape[0]] += 1
        return torch.rand(actions.shape[0], generator=gen)

    # the second plan is the steady state: it carries elites kept from the first
    first = planner.plan(counting, horizon=cfg.horizon)
    planner.advance(1)
    calls.clear()
    planner.plan(counting, warm_start=first.actions, horizon=cfg.horizon)
    shapes = dict(members=cfg.ensemble_size, particles=cfg.particles, horizon=cfg.horizon, calls=dict(calls),
                  layers=layers)  # fmt: skip
    return shapes, cfg


def floor_ms(
    shapes: dict, dtype: torch.dtype, repeats: int, gen: torch.Generator
) -> tuple[float, float, float]:
    """The step's products, activations (ms) and the products' GFLOPS, at ``shapes``."""
    e, p, h, layers = shapes["members"], shapes["particles"], shapes["horizon"], shapes["layers"]
    products = acts = flop = 0.0

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen).to(dtype)

    with torch.inference_mode():
        for n, count in sorted(shapes["calls"].items(), reverse=True):
            rows = -(-n * p // e)  # each member's share of the N x P particle rows
            forwards = count * h
            line = []
            for d_in, d_out in layers:
                x, w, b = randn(e, rows, d_in), randn(e, d_in, d_out), randn(e, 1, d_out)
                out = torch.empty(e, rows, d_out, dtype=dtype)
                ms = median_ms(partial(torch.baddbmm, b, x, w, out=out), repeats, warmup=5)
                products += forwards * ms
                flop += forwards * 2 * e * rows * d_in * d_out
                line.append(f"{d_in}->{d_out} {ms:.3f}")
            hidden = [d_out for _, d_out in layers[:-1]]
            act_ms = 0.0
            for width in hidden:
                a = randn(e, rows, width)
                act_ms += median_ms(partial(F.silu, a, inplace=True), repeats, warmup=5)
            acts += forwards * act_ms
            print(f"  N {n:4d} ({rows} rows per member) x {forwards} forwards: products "
                  f"{', '.join(line)} ms; SiLUs {act_ms:.3f} ms")  # fmt: skip
    return products, acts, flop / (products * 1e-3) / 1e9


def step_timer(cfg: object, seed: int) -> Callable[[int], float]:
    """``timer(n)``: the median ms of ``n`` calls of ``MPC.act`` of a PETS agent as typed,
    its ensemble fitted to one random episode, stepping the env between calls."""
    from mbplan.agents import PETS

    agent = PETS(cfg, tempfile.mkdtemp(prefix="pets_floor_"), quiet=True)  # type: ignore[arg-type]
    env = agent.env
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    low, high = env.action_space.low, env.action_space.high
    for _ in range(200):
        a = rng.uniform(low, high).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        agent.buffer.add(obs, a, nxt, float(r), bool(term))
        obs = nxt if not (term or trunc) else env.reset()[0]
    agent.model.fit_buffer(agent.buffer, epochs=20, patience=20, seed=seed)
    agent.mpc.reset()
    state = [torch.as_tensor(env.reset(seed=seed + 1)[0], dtype=torch.float32)]

    def timer(n: int) -> float:
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            u = agent.mpc.act(state[0])
            ts.append(time.perf_counter() - t0)
            state[0] = torch.as_tensor(env.step(np.asarray(u, dtype=np.float32))[0], dtype=torch.float32)
        return float(np.median(ts) * 1e3)

    timer(2)  # warms the buffers and the elites kept
    return timer


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--env", default=None, help="a PETS step as typed for this env (default: mbrl-lib's cart-pole)"
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--float32", action="store_true", help="in float32 instead of bfloat16")
    p.add_argument("--auto", action="store_true", help="in the dtype the run's auto rule picks on this CPU")
    p.add_argument("--step", action="store_true", help="also time the step itself (with --env)")
    p.add_argument("--particles", type=int, default=None, help="P (with --env; default: the run's auto)")
    p.add_argument("--steps", type=int, default=5, help="steps timed per round with --step")
    p.add_argument("--rounds", type=int, default=3, help="rounds of floor (and step) alternated")
    p.add_argument("--record", default=None, help="append the figures to this CSV")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(args.seed)
    if args.auto:
        dtype = torch.bfloat16 if choose_bfloat16(None).value else torch.float32
    else:
        dtype = torch.float32 if args.float32 else torch.bfloat16
    if args.env is None:
        shapes, cfg, what = CARTPOLE, None, "PETS step, mbrl-lib cart-pole (CEM 500 x 5, P 20, H 15)"
    else:
        shapes, cfg = step_shapes(args.env, args.seed, args.particles)
        typed = "as typed" if args.particles is None else f"--particles {args.particles}"
        what = f"PETS step, train pets --env {args.env} {typed}"
    cpu = cpu_description()
    print(f"{cpu['cpu']} (family/model {cpu['cpu_family_model']}, {cpu['cpu_kind']}), "
          f"{args.threads} threads, {dtype}, median of {args.repeats}")  # fmt: skip
    print(f"{shapes['members']} members, {shapes['particles']} particles, H {shapes['horizon']}, "
          f"candidates per call {shapes['calls']}, layers {shapes['layers']}")  # fmt: skip
    settings = (
        f"E {shapes['members']}, P {shapes['particles']}, H {shapes['horizon']}, "
        f"calls {shapes['calls']}, layers {shapes['layers']}"
    )
    timer = None
    if args.step:
        if cfg is None:
            p.error("--step needs --env")
        timer = step_timer(cfg, args.seed)
    # floor and step alternate round by round, so a slower spell of a shared machine hits both
    floors, steps, gflops_all = [], [], []
    before = steal_jiffies()
    for r in range(args.rounds):
        print(f"round {r + 1} of {args.rounds}")
        products, acts, gflops = floor_ms(shapes, dtype, args.repeats, gen)
        floors.append(products + acts)
        gflops_all.append(gflops)
        print(f"  floor per planning step: products {products:.0f} ms ({gflops:.0f} GFLOPS) + "
              f"SiLUs {acts:.0f} ms")  # fmt: skip
        if timer is not None:
            steps.append(timer(args.steps))
            print(f"  the step itself (MPC.act, median of {args.steps}): {steps[-1]:.0f} ms, "
                  f"{steps[-1] / floors[-1]:.2f}x this round's floor")  # fmt: skip
    steal = steal_pct(before, steal_jiffies())
    floor, gflops = float(np.median(floors)), float(np.median(gflops_all))
    print(f"floor per planning step, median of {args.rounds} rounds: {floor:.0f} ms ({gflops:.0f} GFLOPS); "
          f"steal {steal:.1f}% of the CPU time")  # fmt: skip
    rows = [dict(what=what, figure="floor (products + activations)", ms="", floor_ms=f"{floor:.1f}", ratio="",
                 gflops=f"{gflops:.0f}", steal_pct=f"{steal:.1f}")]  # fmt: skip
    if steps:
        ratios = [s / f for s, f in zip(steps, floors, strict=True)]
        step, ratio = float(np.median(steps)), float(np.median(ratios))
        print(f"the step: {step:.0f} ms, {ratio:.2f}x the floor (median of the rounds' ratios)")
        rows.append(dict(what=what, figure=f"MPC.act, median of {args.rounds} rounds of {args.steps}",
                         ms=f"{step:.1f}", floor_ms=f"{floor:.1f}", ratio=f"{ratio:.2f}",
                         gflops=f"{gflops:.0f}", steal_pct=f"{steal:.1f}"))  # fmt: skip
    if args.record:
        append_rows(args.record, rows, settings=settings, dtype=str(dtype).removeprefix("torch."))


if __name__ == "__main__":
    main()
