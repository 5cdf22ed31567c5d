"""mbplan's SAC against Stable-Baselines3's SAC, same hyperparameters, same seeds.

Both use SB3's defaults (Adam 3e-4, batch 256, tau 0.005, gamma 0.99, one update per
env step after 100 random steps (``--learning-starts``), automatic entropy tuning to
-dim(A), 256-256 ReLU networks). Every ``--eval-every`` steps each is evaluated the same
way: the mean return of ``--eval-episodes`` deterministic episodes on a separate env with
fixed seeds. Runs go one after another (never two at once: on 2 cores two torch processes
slow each other down tenfold), mbplan then SB3 for each seed.

Run: ``python benchmarks/sac.py [--env Pendulum-v1] [--steps 8000] [--seeds 0 1 2]
[--learning-starts 100] [--out runs/bench_sac]`` (needs the ``bench`` extra:
``pip install -e '.[bench]'``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from mbplan.agents import SAC, SACConfig
from mbplan.agents.sac import evaluate


def run_mbplan(
    env_id: str, steps: int, seed: int, every: int, episodes: int, starts: int, out: Path
) -> dict[str, Any]:
    cfg = SACConfig(
        env=env_id,
        total_steps=steps,
        seed=seed,
        eval_every=every,
        eval_episodes=episodes,
        learning_starts=starts,
        compile=False,
    )  # eager, as its figures were measured
    t0 = time.perf_counter()
    summary = SAC(cfg, out / f"mbplan_seed{seed}", quiet=True).train()
    return dict(steps=summary["eval_steps"], returns=summary["eval_returns"], wall_s=time.perf_counter() - t0)


def run_sb3(env_id: str, steps: int, seed: int, every: int, episodes: int, starts: int) -> dict[str, Any]:
    from stable_baselines3 import SAC as SB3SAC

    env = gym.make(env_id)
    eval_env = gym.make(env_id)
    # SB3's defaults, but for the random steps (its default, 100, is ``--learning-starts``'s)
    model = SB3SAC("MlpPolicy", env, seed=seed, verbose=0, device="cpu", learning_starts=starts)
    space = env.action_space
    assert isinstance(space, gym.spaces.Box)
    t0 = time.perf_counter()
    out_steps, out_returns = [], []
    done_steps = 0
    while done_steps < steps:
        model.learn(every, reset_num_timesteps=False)
        done_steps += every
        ret = evaluate(
            eval_env,
            lambda o: model.predict(o, deterministic=True)[0],
            episodes,
            10_000 + seed * 100,
            lambda a: np.asarray(a, dtype=np.float32),
        )
        out_steps.append(done_steps)
        out_returns.append(ret)
    return dict(steps=out_steps, returns=out_returns, wall_s=time.perf_counter() - t0)


def first_reaching(steps: list[int], returns: list[float], level: float) -> int | None:
    return next((s for s, r in zip(steps, returns, strict=True) if r >= level), None)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--steps", type=int, default=8000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument(
        "--learning-starts", type=int, default=100, help="uniform random steps before the first update, both"
    )
    p.add_argument("--level", type=float, default=-200.0, help="report the first eval at or above this")
    p.add_argument("--out", type=Path, default=Path("runs/bench_sac"))
    args = p.parse_args()
    results: dict[str, Any] = {"env": args.env, "runs": {}}
    for seed in args.seeds:
        common = (args.env, args.steps, seed, args.eval_every, args.eval_episodes, args.learning_starts)
        mine = run_mbplan(*common, args.out)
        peer = run_sb3(*common)
        results["runs"][seed] = {"mbplan": mine, "sb3": peer}
        for name, r in (("mbplan", mine), ("sb3", peer)):
            hit = first_reaching(r["steps"], r["returns"], args.level)
            print(
                f"seed {seed} {name:6s}: "
                + " ".join(f"{x:7.1f}" for x in r["returns"])
                + f" | >= {args.level:g} at {hit} steps; {1e3 * r['wall_s'] / args.steps:.1f} ms/step",
                flush=True,
            )
    for name in ("mbplan", "sb3"):
        finals = [results["runs"][s][name]["returns"][-1] for s in args.seeds]
        print(f"{name}: final eval return mean {np.mean(finals):.1f} (seeds {finals})")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
