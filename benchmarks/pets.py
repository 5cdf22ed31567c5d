"""PETS learning runs: episodes to solve and planning time, seed by seed.

Runs ``mbplan train pets`` for each seed in a fresh run directory and reports, per
seed, the episode returns, whether and when the task was solved, and the median
planning time per step. Solved means: for ``mbplan/CartPoleSwingUp-v0`` the mean step
cost over the last second (10 steps) below 0.1; for ``Pendulum-v1`` an episode return
of at least -200. The other envs (Reacher, HalfCheetah, ...) have no such bar; the
issue asks that their returns trend upward, so every seed's returns are also printed
as means of consecutive blocks of five episodes.

Run: ``python benchmarks/pets.py --env mbplan/CartPoleSwingUp-v0 --seeds 0 1 2 3 4
[--episodes 10] [--bfloat16] [--out runs/bench_pets] [--resume]``. ``--resume`` continues
seeds stopped part-way (their folders hold a checkpoint), judging their earlier episodes again.

``--speed`` instead times one planning step at mbrl-lib's cart-pole PETS settings
(5 x 200 x 3 ensemble, population 500, 5 CEM iterations, 20 particles, horizon 15), in
float32 and bfloat16, and with iCEM's smaller decaying population (200, 160, 128, 102, 82:
the setting of the iCEM learning runs),
with a per-op breakdown from ``torch.profiler``.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from mbplan.agents import PETS, PETSConfig
from mbplan.training import STOP_ON

#: The envs the issue gives a solve bar (see :func:`solved`); the rest are judged by trend.
SOLVE_BARS = ("mbplan/CartPoleSwingUp-v0", "Pendulum-v1")


def swing_up_held(step_costs: Any) -> bool:
    """The cart-pole's bar: the mean step cost over an episode's last second (10 steps) below 0.1."""
    return bool(np.mean(np.asarray(step_costs)[-10:]) < 0.1)


def solved(env: str, agent: PETS, ends: list[int], ep: int) -> bool | None:
    """The issue's success criterion for episode ``ep`` of ``agent``'s run (None: the env has none).

    The cart-pole's bar reads the episode's last 10 steps, found by ``ends`` (each episode's
    cumulative ``env_steps``, :func:`episode_ends`): an episode cut by a signal keeps its
    transitions in the buffer, so episodes do not start at fixed rows.
    """
    if env == "mbplan/CartPoleSwingUp-v0":
        return swing_up_held(-agent.buffer.get(np.arange(ends[ep] - 10, ends[ep])).reward)
    if env == "Pendulum-v1":
        return agent.returns[ep] >= -200.0
    return None


def means_of_five(returns: list[float]) -> list[float]:
    """Means of episodes 1-5, 6-10, ... (a last, shorter block included)."""
    return [float(np.mean(returns[i : i + 5])) for i in range(0, len(returns), 5)]


def episode_ends(folder: Path) -> list[int]:
    """Each played episode's cumulative ``env_steps``, from a run folder's ``progress.csv`` ([] if none)."""
    progress = folder / "progress.csv"
    if not progress.exists():
        return []
    with progress.open() as f:
        return [int(row["env_steps"]) for row in csv.DictReader(f)]


def run_seed(env: str, seed: int, episodes: int, out: Path, eval_episodes: int = 0, resume: bool = False,
             **overrides: Any) -> dict[str, Any]:  # fmt: skip
    """Train one seed episode by episode, judging each; ``resume`` continues a stopped seed's folder
    (its earlier episodes judged again from the checkpointed buffer) instead of starting over."""
    folder = out / f"seed{seed}"
    done = len(episode_ends(folder)) if resume and (folder / "checkpoint").exists() else 0
    config = PETSConfig.for_env(env, episodes=max(done, 1), seed=seed, **overrides)
    agent = PETS(config, folder, quiet=True)
    solved_at = None
    judged = 0
    agent.train(resume=done > 0)  # the first episode, or the checkpoint of a stopped seed
    while True:
        ends = episode_ends(folder)
        for ep in range(judged, min(agent.episodes_done, episodes)):
            ok = solved(env, agent, ends, ep)
            print(f"  seed {seed} episode {ep}: return {agent.returns[ep]:.1f}{' (solved)' if ok else ''}",
                  flush=True)  # fmt: skip
            if ok and solved_at is None:
                solved_at = ep + 1
        judged = agent.episodes_done
        if judged >= episodes:
            break
        agent.config.episodes = judged + 1
        agent.train(resume=True)
    # the final controller on fixed starts, as benchmarks/sac.py evaluates SAC (seeds 10000 + 100 s + i)
    evals = agent.evaluate(eval_episodes, seed=10_000 + seed * 100) if eval_episodes else []
    if evals:
        print(
            f"  seed {seed} evaluation: {np.mean(evals):.1f} ({', '.join(f'{r:.1f}' for r in evals)})",
            flush=True,
        )
    return dict(
        seed=seed,
        returns=agent.returns,
        eval_returns=evals,
        solved_at_episode=solved_at,
        env_steps=agent.env_steps,
        plan_ms_median=float(np.median(agent.plan_ms)),
        wall_s=agent.wall_s,
    )


def plan_step_speed(reps: int = 5) -> None:
    """Median seconds per MPC step through an ensemble at mbrl-lib's cart-pole settings."""
    import time

    import torch
    from torch.profiler import ProfilerActivity, profile

    import mbplan
    from mbplan.models import DynamicsModel, ProbabilisticEnsemble

    task = mbplan.make_task("mbplan/CartPoleSwingUp-v0")
    x = np.zeros(4, dtype=np.float32)
    variants = [  # name, bfloat16 forward, planner
        ("float32, CEM 500 x 5", False, mbplan.CEM([-10.0], [10.0], 500, iterations=5, seed=0)),
        ("bfloat16, CEM 500 x 5", True, mbplan.CEM([-10.0], [10.0], 500, iterations=5, seed=0)),
        ("bfloat16, iCEM 200 (decaying) x 5", True, mbplan.ICEM([-10.0], [10.0], 200, iterations=5, seed=0)),
    ]
    for name, bf16, planner in variants:
        ens = ProbabilisticEnsemble(
            5 + 1, 4, 5, 200, 3, seed=0, inference_dtype=torch.bfloat16 if bf16 else None
        )
        model = DynamicsModel(ens, 4, 1, preprocess=task.preprocess)
        mpc = mbplan.MPC.for_model(model, task.cost, planner, 15, num_particles=20)
        mpc.act(x)
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            mpc.act(x)
            times.append(time.perf_counter() - t0)
        print(f"{name}: {np.median(times):.3f} s per planning step (median of {reps})")
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            mpc.act(x)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=6))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", action="store_true", help="time one planning step and stop")
    parser.add_argument("--env", default="mbplan/CartPoleSwingUp-v0")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--bfloat16", action="store_true")
    parser.add_argument("--planner", default=None)
    parser.add_argument("--population", type=int, default=None)
    parser.add_argument("--iterations", type=int, default=None)
    parser.add_argument("--horizon", type=int, default=None)
    parser.add_argument("--patience", type=int, default=None, help="refit early-stopping patience")
    parser.add_argument("--epochs", type=int, default=None, help="the most epochs per refit")
    parser.add_argument("--stop-on", choices=STOP_ON, default=None, help="early-stopping score")
    parser.add_argument("--max-steps", type=int, default=None, help="episode length (the env's limit)")
    parser.add_argument("--particles", type=int, default=None)
    parser.add_argument("--seed-episodes", type=int, default=None, help="random-action episodes first")
    parser.add_argument("--hidden", type=int, default=None, help="units per hidden layer of each member")
    parser.add_argument("--depth", type=int, default=None, help="hidden layers of each member")
    parser.add_argument("--ensemble-size", type=int, default=None, help="members of the ensemble")
    parser.add_argument("--propagation", default=None, help="tsinf, ts1, expectation, mean")
    parser.add_argument("--holdout-ratio", type=float, default=None, help="refits' holdout share (0: none)")
    parser.add_argument("--risk", type=float, default=None, help="particles' cost-std weight, < 0 optimistic")
    parser.add_argument("--eval-episodes", type=int, default=0, help="evaluate the final controller")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_pets"))
    parser.add_argument("--resume", action="store_true", help="continue seeds stopped part-way")
    args = parser.parse_args()
    if args.speed:
        plan_step_speed()
        return
    results = []
    for seed in args.seeds:
        results.append(run_seed(args.env, seed, args.episodes, args.out, args.eval_episodes, args.resume,
                                bfloat16=args.bfloat16, planner=args.planner, population=args.population,
                                iterations=args.iterations, horizon=args.horizon, patience=args.patience,
                                epochs=args.epochs, max_steps=args.max_steps, stop_on=args.stop_on,
                                particles=args.particles, seed_episodes=args.seed_episodes,
                                hidden=args.hidden, depth=args.depth, ensemble_size=args.ensemble_size,
                                propagation=args.propagation, risk=args.risk,
                                holdout_ratio=args.holdout_ratio))  # fmt: skip
        print(json.dumps(results[-1]), flush=True)
    has_bar = args.env in SOLVE_BARS
    if has_bar:
        n_solved = sum(r["solved_at_episode"] is not None for r in results)
        print(f"\n{args.env}: solved in {n_solved} of {len(results)} seeds within {args.episodes} episodes")
    else:
        print(f"\n{args.env}: no solve bar; returns as means of five episodes")
    for r in results:
        ev = f", evaluation {np.mean(r['eval_returns']):.1f}" if r["eval_returns"] else ""
        head = f"solved at episode {r['solved_at_episode']}" if has_bar else "returns"
        print(f"  seed {r['seed']}: {head}{ev}, means of five "
              + " ".join(f"{m:.1f}" for m in means_of_five(r["returns"]))
              + f", {r['plan_ms_median']:.0f} ms/step, {r['wall_s']:.0f} s")  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    # merged by seed with what another process (other seeds, same --out) wrote there
    path = args.out / f"results_{args.env.replace('/', '_')}.json"
    kept = json.loads(path.read_text()) if path.exists() else []
    mine = {r["seed"] for r in results}
    merged = sorted([r for r in kept if r["seed"] not in mine] + results, key=lambda r: r["seed"])
    path.write_text(json.dumps(merged, indent=2))


if __name__ == "__main__":
    main()
