"""MuJoCo as the model: rollout throughput, and MPC returns at two compute budgets.

1. Physics steps per second for N action sequences of H env steps from one state:
   :class:`mbplan.models.MujocoSimulator` (``mujoco.rollout``) with 1 and 2 threads,
   against the obvious alternative, stepping a copy of the Gymnasium env in a Python
   loop (``set_state`` then ``env.step`` per action). Medians over interleaved rounds.
2. Closed-loop MPC in the real env with the simulator as the model (CEM, the nominal
   kept as a candidate) for ``HalfCheetah-v5`` (1000 steps) and ``Hopper-v5`` (up to
   1000 steps, ends when it falls), at a small and a large budget, for one seed or
   several (``--seeds``: a closed loop of 1000 replans carries every rounding into the
   return, so one seed's return is one draw; BENCHMARKS.md quotes the median).

Run: ``python benchmarks/simulator.py [--quick] [--seeds S ...] [--out results.json]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from itertools import product
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch

from mbplan import CEM, MPC
from mbplan.models import MujocoSimulator
from mbplan.tasks import make_task

ENVS = ("HalfCheetah-v5", "Hopper-v5")
BUDGETS = {
    "small": dict(num_samples=32, horizon=15, iterations=2),
    "large": dict(num_samples=128, horizon=20, iterations=3),
}


def python_loop(env: gym.Env, sim: MujocoSimulator, start: np.ndarray, actions: np.ndarray) -> None:
    """The peer: reset a copy of the env to ``start`` and ``env.step`` each action."""
    for seq in actions:
        sim.set_state(env, start)
        for a in seq:
            env.unwrapped.step(a)


def throughput(env_id: str, n: int, h: int, rounds: int, seed: int) -> dict[str, Any]:
    env = gym.make(env_id)
    env.reset(seed=seed)
    for _ in range(5):
        env.step(env.action_space.sample())
    sims = {t: MujocoSimulator(env, nthread=t) for t in (1, 2)}
    start = sims[1].get_state(env)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(env.action_space.low, env.action_space.high, size=(n, h, sims[1].nu))
    peer_env = gym.make(env_id)
    peer_env.reset(seed=seed)
    n_peer = max(1, n // 8)  # the loop is slow; time a slice and scale per step
    fs = sims[1].frame_skip
    times: dict[str, list[float]] = {"rollout_1thread": [], "rollout_2threads": [], "python_env_loop": []}
    for _ in range(rounds):
        for t, sim in sims.items():
            t0 = time.perf_counter()
            sim.rollout_numpy(start, actions)
            key = f"rollout_{t}thread" + ("s" if t > 1 else "")
            times[key].append((time.perf_counter() - t0) / (n * h * fs))
        t0 = time.perf_counter()
        python_loop(peer_env, sims[1], start, actions[:n_peer])
        times["python_env_loop"].append((time.perf_counter() - t0) / (n_peer * h * fs))
    per_step = {k: float(np.median(v)) for k, v in times.items()}
    result: dict[str, Any] = {k: 1.0 / v for k, v in per_step.items()}
    result["speedup_2threads_vs_loop"] = per_step["python_env_loop"] / per_step["rollout_2threads"]
    result["speedup_1thread_vs_loop"] = per_step["python_env_loop"] / per_step["rollout_1thread"]
    return result


def mpc_episode(env_id: str, budget: dict[str, int], steps: int, seed: int) -> dict[str, Any]:
    task = make_task(env_id)
    env = task.make_env(max_episode_steps=steps)
    sim = MujocoSimulator(env, nthread=2)
    planner = CEM.from_space(
        env.action_space,
        num_samples=budget["num_samples"],
        iterations=budget["iterations"],
        init_std=0.5,
        seed=seed,
        keep_nominal=True,
    )
    mpc = MPC.for_model(
        sim,
        task.physics_cost,
        planner,
        budget["horizon"],
        terminated=task.physics_terminated if task.can_terminate else None,
    )
    env.reset(seed=seed)
    mpc.reset()
    ret, n, done = 0.0, 0, False
    t0 = time.perf_counter()
    while not done:
        _, reward, terminated, truncated, _ = env.step(mpc.act(sim.get_state(env)))
        ret += float(reward)
        n += 1
        done = terminated or truncated
    return dict(
        env=env_id,
        **budget,
        episode_return=ret,
        steps=n,
        fell=bool(terminated),
        plan_ms_median=float(np.median(mpc.plan_ms)),
        wall_s=time.perf_counter() - t0,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true", help="fewer rounds, 200-step episodes")
    p.add_argument("--seed", type=int, default=0, help="the throughput's seed and the MPC's, unless --seeds")
    p.add_argument("--seeds", type=int, nargs="+", help="the MPC episodes' seeds (default: --seed)")
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args()
    torch.manual_seed(args.seed)
    rounds, steps = (3, 200) if args.quick else (7, 1000)
    results: dict[str, Any] = dict(
        machine=f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads",
        seed=args.seed,
        seeds=args.seeds or [args.seed],
        # the physics' version: another MuJoCo rounds the contacts otherwise, and a closed
        # loop of 1000 replans carries that into the return (HalfCheetah, BENCHMARKS.md)
        versions=dict(mujoco=mujoco.__version__, gymnasium=gym.__version__, torch=torch.__version__),
        throughput={},
        mpc=[],
    )
    print("physics steps per second (N=256 sequences x H=20 env steps from one state)")
    for env_id in ENVS:
        r = throughput(env_id, 256, 20, rounds, args.seed)
        results["throughput"][env_id] = r
        print(
            f"  {env_id:15s} rollout 1 thread {r['rollout_1thread'] / 1e3:7.1f} k/s, "
            f"2 threads {r['rollout_2threads'] / 1e3:7.1f} k/s, python env loop "
            f"{r['python_env_loop'] / 1e3:7.1f} k/s -> {r['speedup_2threads_vs_loop']:.2f}x"
        )
    print(f"MPC with the simulator as the model, CEM, seeds {results['seeds']}, MuJoCo {mujoco.__version__}")
    for seed, env_id, (name, budget) in product(results["seeds"], ENVS, BUDGETS.items()):
        r = mpc_episode(env_id, budget, steps, seed)
        r["budget"], r["seed"] = name, seed
        results["mpc"].append(r)
        print(
            f"  seed {seed} {env_id:15s} {name:5s} N={budget['num_samples']:3d} H={budget['horizon']} "
            f"iters={budget['iterations']}: return {r['episode_return']:8.1f} over {r['steps']} steps"
            f"{' (fell)' if r['fell'] else ''}, plan {r['plan_ms_median']:.1f} ms/step, "
            f"{r['wall_s']:.0f} s",
            flush=True,
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
