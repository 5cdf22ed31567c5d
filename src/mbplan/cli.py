"""The ``mbplan`` command line. All argument parsing lives here.

``mbplan plan``: closed-loop MPC in a real env, with the task's true equations or the
MuJoCo simulator itself as the model.
``mbplan demo``: the lecture's widgets and labs as pictures.
``mbplan train pets``: PETS, learning a probabilistic ensemble and planning through it.
``mbplan train pilco``: PILCO, a GP model and an analytically optimised policy.
``mbplan train sac``: soft actor-critic, model-free, with Stable-Baselines3's defaults.
``mbplan train mbpo``: MBPO, SAC trained on short branched rollouts of an ensemble.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from mbplan.models.simulator import MujocoSimulator
from mbplan.mpc import MPC
from mbplan.planners import PLANNERS, make_planner
from mbplan.plotting import plot_episodes
from mbplan.runs import RunDir, RunError
from mbplan.tasks import MUJOCO_TASKS, TASKS, MujocoTask, find_task, make_task
from mbplan.training import IMPROVEMENT, STOP_ON


def _env_id(env: str) -> str:
    """The task id of ``--env`` (a ``module:attr`` reference is imported and registered)."""
    if ":" not in env:
        return env
    try:
        return make_task(env).env_id
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None


def _reward(env: str, choice: str) -> str:
    """``--reward``: ``auto`` is the task's reward where mbplan has a task for ``env``, else learned."""
    if choice != "auto":
        return choice
    return "task" if find_task(env) is not None else "learned"


def _env_arg(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--env-arg needs KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _add_plan_parser(sub: Any) -> None:
    p = sub.add_parser("plan", help="MPC with the true model (or the simulator) in the real env")
    p.add_argument(
        "--env", required=True, help=f"a task id ({', '.join(sorted(TASKS))}, or registered) or module:attr"
    )
    p.add_argument(
        "--model",
        choices=["auto", "true", "simulator"],
        default="auto",
        help="the task's torch equations ('true') or MuJoCo's own rollouts ('simulator'); "
        "auto picks whichever the env has",
    )
    p.add_argument("--threads", type=int, help="simulator rollout threads (torch's thread count)")
    p.add_argument("--planner", choices=sorted(PLANNERS), default="cem")
    p.add_argument("--samples", type=int, help="N sequences per iteration (task default)")
    p.add_argument("--horizon", type=int, help="H steps planned ahead (task default)")
    p.add_argument("--iterations", type=int, help="refits per plan (CEM 5, iCEM 4, MPPI 1)")
    p.add_argument("--temperature", type=float, help="MPPI's lambda (task default)")
    p.add_argument("--noise-std", type=float, help="CEM's initial / MPPI's noise std (task default)")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--max-steps", type=int, help="steps per episode (the env's time limit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--open-loop", action="store_true", help="plan once, play the plan out")
    p.add_argument("--terminal-cost", action="store_true", help="use the task's cost-to-go as V(x_H)")
    p.add_argument("--replan-every", type=int, default=1)
    p.add_argument("--compile", action="store_true", help="torch.compile the rollout")
    p.add_argument(
        "--env-arg", type=_env_arg, action="append", default=[], help="KEY=VALUE env setting, e.g. push=1.0"
    )
    p.add_argument("--out", type=Path, default=Path("runs/plan"), help="run directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar or per-episode lines")


def _add_demo_parser(sub: Any) -> None:
    from mbplan.demos import DEMOS

    p = sub.add_parser("demo", help="draw the lecture's widgets and labs")
    p.add_argument("name", choices=["all", *DEMOS], help="which demo ('all' for every one)")
    p.add_argument("--out", type=Path, default=Path("runs/demos"), help="folder for the pictures")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--push", type=float, default=None, help="mpc-vs-open-loop: highlighted push std")


def _add_train_parser(sub: Any) -> None:
    p = sub.add_parser("train", help="model-based learning loops")
    algos = p.add_subparsers(dest="algo", required=True)
    pets = algos.add_parser("pets", help="probabilistic ensemble + trajectory sampling + CEM inside MPC")
    pets.add_argument(
        "--env",
        required=True,
        help="a task id (Pendulum-v1, mbplan/CartPoleSwingUp-v0, InvertedPendulum-v5, Reacher-v5, "
        "HalfCheetah-v5, Hopper-v5, or registered) or module:attr",
    )
    pets.add_argument(
        "--episodes", type=int, default=10, help="total episodes, random seed episodes included"
    )
    pets.add_argument("--seed-episodes", type=int, default=None, help="random-action episodes first (1)")
    pets.add_argument("--seed", type=int, default=0)
    pets.add_argument("--horizon", type=int, help="H (per-env default)")
    pets.add_argument("--population", type=int, help="planner samples per iteration (500)")
    pets.add_argument("--iterations", type=int, help="planner iterations per step (5)")
    pets.add_argument("--particles", type=int, help="P particles per sequence (20)")
    pets.add_argument("--ensemble-size", type=int, help="E members (5)")
    pets.add_argument("--hidden", type=int, help="hidden units per layer (200)")
    pets.add_argument("--depth", type=int, help="hidden layers (3)")
    pets.add_argument("--epochs", type=int, help="most epochs per model refit (300; cart-pole 2000)")
    pets.add_argument(
        "--patience", type=int, help="refit early-stopping patience in epochs (25; cart-pole 100)"
    )
    pets.add_argument(
        "--stop-on",
        choices=STOP_ON,
        help="holdout score of early stopping (nll; HalfCheetah, Hopper mse)",
    )
    pets.add_argument("--planner", choices=["cem", "icem", "mppi"], default=None)
    pets.add_argument("--propagation", choices=["tsinf", "ts1", "expectation", "mean"], default=None)
    pets.add_argument("--max-steps", type=int, help="steps per episode (the env's limit)")
    pets.add_argument("--bfloat16", action="store_true", default=None, help="plan with a bfloat16 forward")
    pets.add_argument("--device", default="cpu")
    pets.add_argument("--tensorboard", action="store_true", default=None, help="also log to DIR/tensorboard")
    pets.add_argument(
        "--reward",
        choices=("auto", "task", "learned"),
        default="auto",
        help="task: the task's torch reward and termination; learned: both learned from the env's "
        "transitions beside the dynamics; auto (default): task where mbplan has one, else learned",
    )
    pets.add_argument("--out", type=Path, default=Path("runs/pets"))
    pets.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    pets.add_argument("--quiet", action="store_true")

    pilco = algos.add_parser("pilco", help="GP dynamics, moment matching, analytic policy gradients")
    pilco.add_argument(
        "--env",
        required=True,
        help="a task with a pilco_spec (mbplan/CartPoleSwingUp-v0, Pendulum-v1) or module:attr",
    )
    pilco.add_argument("--trials", type=int, default=10, help="policy trials after the random one")
    pilco.add_argument("--seed", type=int, default=0)
    pilco.add_argument("--horizon", type=int, help="steps per trial (cart-pole 40, pendulum 60)")
    pilco.add_argument("--basis-functions", type=int, default=50, help="RBF policy centres")
    pilco.add_argument("--policy", choices=["rbf", "linear"], default="rbf")
    pilco.add_argument("--opt-iterations", type=int, default=100, help="L-BFGS iterations per trial")
    pilco.add_argument("--restarts", type=int, default=0, help="extra L-BFGS runs from random policies")
    pilco.add_argument("--sparse-threshold", type=int, default=240, help="GP turns sparse (FITC) above")
    pilco.add_argument("--num-inducing", type=int, default=120, help="inducing inputs of the sparse GP")
    pilco.add_argument("--stop-when-solved", action="store_true")
    pilco.add_argument("--out", type=Path, default=Path("runs/pilco"))
    pilco.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    pilco.add_argument("--quiet", action="store_true")

    sac = algos.add_parser("sac", help="soft actor-critic (model-free baseline)")
    sac.add_argument(
        "--env", required=True, help="any Gymnasium id with a Box action space, a task id, or module:attr"
    )
    sac.add_argument("--steps", type=int, default=20_000, help="env steps in all")
    sac.add_argument("--seed", type=int, default=0)
    sac.add_argument("--learning-starts", type=int, default=100)
    sac.add_argument("--gradient-steps", type=int, default=1, help="updates per env step")
    sac.add_argument("--eval-every", type=int, default=1000)
    sac.add_argument("--eval-episodes", type=int, default=5)
    sac.add_argument("--max-steps", type=int, help="episode length (the env's limit)")
    sac.add_argument("--device", default="cpu")
    sac.add_argument("--compile", action="store_true", help="torch.compile the update as one graph")
    sac.add_argument("--bfloat16", action="store_true", help="the update's hidden products in bfloat16")
    sac.add_argument("--out", type=Path, default=Path("runs/sac"))
    sac.add_argument("--resume", action="store_true")
    sac.add_argument("--quiet", action="store_true")

    mbpo = algos.add_parser("mbpo", help="SAC on short branched rollouts of a probabilistic ensemble")
    mbpo.add_argument(
        "--env",
        required=True,
        help="a task id (Pendulum-v1, InvertedPendulum-v5, Hopper-v5, HalfCheetah-v5, or registered) "
        "or module:attr",
    )
    mbpo.add_argument("--steps", type=int, help="env steps in all (per-env default)")
    mbpo.add_argument("--seed", type=int, default=0)
    mbpo.add_argument("--learning-starts", type=int, help="random steps before the first model")
    mbpo.add_argument("--gradient-steps", type=int, help="G, SAC updates per env step (20; Pendulum 30)")
    mbpo.add_argument("--real-ratio", type=float, help="share of real data in each SAC batch (0.05)")
    mbpo.add_argument(
        "--model-train-freq", type=int, help="env steps between refits and rollouts (250; Pendulum 100)"
    )
    mbpo.add_argument(
        "--model-stop-on", choices=STOP_ON, help="refits' early-stopping score (mse; Pendulum, IP nll)"
    )
    mbpo.add_argument(
        "--model-min-improvement",
        type=float,
        help="relative holdout gain that resets a refit's patience (0.01)",
    )
    mbpo.add_argument(
        "--model-improvement",
        choices=IMPROVEMENT,
        help="member: any member beats its own best (the paper's code); mean: the members' mean "
        "(member; Pendulum, IP mean)",
    )
    mbpo.add_argument("--model-max-holdout", type=int, help="most holdout rows per refit (5000)")
    mbpo.add_argument("--rollout-batch-size", type=int, help="branches per refit (100000)")
    mbpo.add_argument("--rollout-schedule", type=int, nargs=4, metavar=("EPOCH_A", "EPOCH_B", "K_A", "K_B"),
                      help="k = K_A until EPOCH_A, K_B from EPOCH_B, linear between")  # fmt: skip
    mbpo.add_argument("--retain-epochs", type=int, help="epochs of rollouts the model buffer keeps (1)")
    mbpo.add_argument("--ensemble-size", type=int, help="members (7)")
    mbpo.add_argument("--num-elites", type=int, help="members used in rollouts (5)")
    mbpo.add_argument("--eval-every", type=int, help="env steps between evaluations")
    mbpo.add_argument("--eval-episodes", type=int, default=5)
    mbpo.add_argument("--device", default="cpu")
    mbpo.add_argument("--compile", action="store_true", help="torch.compile the SAC update as one graph")
    mbpo.add_argument("--bfloat16", action="store_true", help="the SAC update's hidden products in bfloat16")
    mbpo.add_argument(
        "--reward",
        choices=("auto", "task", "learned"),
        default="auto",
        help="task: the task's torch reward and termination; learned: both learned from the env's "
        "transitions beside the dynamics; auto (default): task where mbplan has one, else learned",
    )
    mbpo.add_argument("--out", type=Path, default=Path("runs/mbpo"))
    mbpo.add_argument("--resume", action="store_true")
    mbpo.add_argument("--quiet", action="store_true")


def run_train_pets(args: argparse.Namespace) -> dict[str, Any]:
    """Run ``mbplan train pets``; returns the summary."""
    from mbplan.agents import PETS, PETSConfig

    _check_device(args.device)

    def make_agent() -> Any:
        config = PETSConfig.for_env(
            args.env,
            episodes=args.episodes,
            seed_episodes=args.seed_episodes,
            seed=args.seed,
            horizon=args.horizon,
            population=args.population,
            iterations=args.iterations,
            particles=args.particles,
            ensemble_size=args.ensemble_size,
            hidden=args.hidden,
            depth=args.depth,
            epochs=args.epochs,
            patience=args.patience,
            stop_on=args.stop_on,
            reward=_reward(args.env, args.reward),
            planner=args.planner,
            propagation=args.propagation,
            max_steps=args.max_steps,
            bfloat16=args.bfloat16,
            device=args.device,
            tensorboard=args.tensorboard,
        )
        return PETS(config, args.out, quiet=args.quiet)

    summary = _train(make_agent, args.resume)
    if not args.quiet:
        final, best = summary["final_return"], summary["best_return"]
        print(f"final return {final:.1f}, best {best:.1f}; results in {args.out}")
    return summary


def _train(make_agent: Callable[[], Any], resume: bool) -> dict[str, Any]:
    """Build an agent and train it; bad settings exit with their message, Ctrl-C with 130."""
    try:
        summary: dict[str, Any] = make_agent().train(resume=resume)
    except (ValueError, ImportError, gym.error.Error) as err:
        raise SystemExit(f"error: {err}") from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    return summary


def run_train_pilco(args: argparse.Namespace) -> dict[str, Any]:
    """Run ``mbplan train pilco``; returns the summary."""
    from mbplan.agents import PILCO, PILCOConfig

    config = PILCOConfig(
        env=_env_id(args.env),
        trials=args.trials,
        seed=args.seed,
        horizon=args.horizon,
        policy=args.policy,
        basis_functions=args.basis_functions,
        opt_iterations=args.opt_iterations,
        restarts=args.restarts,
        sparse_threshold=args.sparse_threshold,
        num_inducing=args.num_inducing,
        stop_when_solved=args.stop_when_solved,
    )
    summary = _train(lambda: PILCO(config, args.out, quiet=args.quiet), args.resume)
    if not args.quiet:
        result = f"solved at trial {summary['trials_to_solve']}" if summary["solved"] else "not solved"
        print(f"{result}; {summary['experience_s']:.1f} s of experience; results in {args.out}")
    return summary


def run_train_sac(args: argparse.Namespace) -> dict[str, Any]:
    """Run ``mbplan train sac``; returns the summary."""
    from mbplan.agents import SAC, SACConfig

    _check_device(args.device)
    config = SACConfig(
        env=_env_id(args.env),
        total_steps=args.steps,
        seed=args.seed,
        learning_starts=args.learning_starts,
        gradient_steps=args.gradient_steps,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        max_steps=args.max_steps,
        device=args.device,
        compile=args.compile,
        bfloat16=args.bfloat16,
    )
    summary = _train(lambda: SAC(config, args.out, quiet=args.quiet), args.resume)
    if not args.quiet:
        print(f"final evaluation return {summary['final_return']:.1f}; results in {args.out}")
    return summary


def run_train_mbpo(args: argparse.Namespace) -> dict[str, Any]:
    """Run ``mbplan train mbpo``; returns the summary."""
    from mbplan.agents import MBPO, MBPOConfig

    _check_device(args.device)

    def make_agent() -> Any:
        config = MBPOConfig.for_env(
            args.env,
            total_steps=args.steps,
            seed=args.seed,
            learning_starts=args.learning_starts,
            gradient_steps=args.gradient_steps,
            real_ratio=args.real_ratio,
            model_train_freq=args.model_train_freq,
            model_stop_on=args.model_stop_on,
            model_min_improvement=args.model_min_improvement,
            model_improvement=args.model_improvement,
            model_max_holdout=args.model_max_holdout,
            reward=_reward(args.env, args.reward),
            rollout_batch_size=args.rollout_batch_size,
            rollout_schedule=args.rollout_schedule,
            retain_epochs=args.retain_epochs,
            ensemble_size=args.ensemble_size,
            num_elites=args.num_elites,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            device=args.device,
            compile=args.compile,
            bfloat16=args.bfloat16,
        )
        return MBPO(config, args.out, quiet=args.quiet)

    summary = _train(make_agent, args.resume)
    if not args.quiet:
        per_step = summary["s_per_env_step"]
        print(f"final evaluation return {summary['final_return']:.1f}, {per_step:.3f} s per env step; "
              f"results in {args.out}")  # fmt: skip
    return summary


def build_parser() -> argparse.ArgumentParser:
    """The full ``mbplan`` parser."""
    parser = argparse.ArgumentParser(prog="mbplan", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_plan_parser(sub)
    _add_demo_parser(sub)
    _add_train_parser(sub)
    return parser


def run_demo_command(args: argparse.Namespace) -> list[Any]:
    """Run ``mbplan demo``: draw, then print each picture's path and explanation."""
    from mbplan.demos import run_demo

    kwargs = {"push": args.push} if args.push is not None and args.name == "mpc-vs-open-loop" else {}
    if args.push is not None and args.name != "mpc-vs-open-loop":
        raise SystemExit("error: --push belongs to the mpc-vs-open-loop demo")
    _claim(args.out, "demo", reuse=True)  # demos redraw the same pictures into their own folder
    t0 = time.perf_counter()
    demos = run_demo(args.name, args.out, seed=args.seed, **kwargs)
    for d in demos:
        print(f"\n== {d.name}: {', '.join(str(p) for p in d.paths)}\n{d.explanation}")
    print(f"\n{len(demos)} demo(s) drawn in {time.perf_counter() - t0:.1f} s into {args.out}")
    return demos


def _check_device(device: str) -> str:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda asked for, but torch sees no CUDA device")
    if not (device == "cpu" or device.startswith("cuda")):
        raise SystemExit(f"error: unknown --device {device!r}; use cpu or cuda")
    return device


def _claim(out: Path, command: str, reuse: bool = False) -> RunDir:
    """The run folder ``out`` taken for ``command`` under the run-folder rule, or a one-line exit."""
    try:
        run = RunDir(out)
        run.claim(command, reuse=reuse)
    except RunError as err:
        raise SystemExit(f"error: {err}") from None
    return run


def run_plan(args: argparse.Namespace) -> dict[str, Any]:
    """Run ``mbplan plan``; returns the summary it writes."""
    try:
        task = make_task(args.env, **dict(args.env_arg))
        RunDir(args.out).claim("plan", dry_run=True)  # refused before any work
        task.check(task.make_env())
    except (ValueError, TypeError) as err:
        raise SystemExit(f"error: {err}") from None
    model_kind = args.model
    if model_kind == "auto":
        model_kind = "simulator" if isinstance(task, MujocoTask) else "true"
    if model_kind == "simulator" and not isinstance(task, MujocoTask):
        mujoco_ids = ", ".join(t.env_id for t in MUJOCO_TASKS)
        raise SystemExit(f"error: --model simulator needs a MuJoCo env ({mujoco_ids}), got {args.env}")
    if model_kind == "true" and not task.has_dynamics:
        raise SystemExit(f"error: {args.env} has no known dynamics to plan with; try --model simulator")
    has_v = (
        task.has_physics_cost_to_go
        if isinstance(task, MujocoTask) and model_kind == "simulator"
        else (task.has_cost_to_go)
    )
    if args.terminal_cost and not has_v:
        raise SystemExit(f"error: {args.env} has no cost-to-go heuristic for --terminal-cost")
    device = _check_device(args.device)
    d = task.defaults
    settings = dict(
        env=args.env,
        env_kwargs=task.env_kwargs,
        model=model_kind,
        planner=args.planner,
        samples=args.samples or d.get("samples", 500),
        horizon=args.horizon or d.get("horizon", 20),
        iterations=args.iterations or (d.get("iterations") if args.planner == "cem" else None),
        temperature=args.temperature or d.get("temperature", 1.0),
        noise_std=args.noise_std or d.get("noise_std"),
        episodes=args.episodes,
        max_steps=args.max_steps,
        seed=args.seed,
        device=device,
        open_loop=args.open_loop,
        terminal_cost=args.terminal_cost,
        replan_every=args.replan_every,
        compile=args.compile,
    )
    env = task.make_env(**({"max_episode_steps": args.max_steps} if args.max_steps else {}))
    planner = make_planner(
        args.planner,
        env.action_space,
        samples=settings["samples"],
        iterations=settings["iterations"],
        noise_std=settings["noise_std"],
        temperature=settings["temperature"],
        seed=args.seed,
        device=device,
        keep_nominal=model_kind == "simulator",
    )
    sim = None
    model: Any
    if model_kind == "simulator":
        assert isinstance(task, MujocoTask)
        sim = MujocoSimulator(env, nthread=args.threads)
        settings["threads"] = sim.nthread
        # the simulator's states are MuJoCo's full physics vectors, not observations
        model, step_cost, ends = sim, task.physics_cost, task.physics_terminated
        cost_to_go = task.physics_cost_to_go
    else:
        model, step_cost, ends, cost_to_go = task.dynamics, task.cost, task.terminated, task.cost_to_go
    mpc = MPC(
        model,
        step_cost,
        planner,
        settings["horizon"],
        terminal_cost=cost_to_go if args.terminal_cost else None,
        terminated=ends if task.can_terminate else None,
        replan_every=args.replan_every,
        open_loop=args.open_loop,
        compile=args.compile,
    )
    run = _claim(args.out, "plan")
    run.write_config(settings)
    returns, plan_ms, all_obs, all_costs = [], [], [], []
    t_start = time.perf_counter()
    for ep in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + ep)
        mpc.reset()
        observations, costs, done = [obs], [], False
        limit = env.spec.max_episode_steps if env.spec else None
        bar = tqdm(total=limit, desc=f"episode {ep}", leave=False, disable=args.quiet)
        t_ep = time.perf_counter()
        while not done:
            # the simulator plans from the env's full physics state, not the observation
            measured = sim.get_state(env) if sim is not None else obs
            obs, reward, terminated, truncated, _ = env.step(mpc.act(measured))
            observations.append(obs)
            costs.append(-float(reward))
            done = terminated or truncated
            bar.update(1)
        bar.close()
        ep_return = -float(np.sum(costs))
        ep_ms = float(np.median(mpc.plan_ms))
        returns.append(ep_return)
        plan_ms.extend(mpc.plan_ms)
        all_obs.append(np.array(observations))
        all_costs.append(np.array(costs))
        row = dict(
            episode=ep,
            episode_return=ep_return,
            steps=len(costs),
            final_step_cost=costs[-1],
            plan_ms_median=ep_ms,
            wall_s=time.perf_counter() - t_ep,
        )
        run.append_progress(row)
        if not args.quiet:
            print(f"episode {ep}: return {ep_return:.2f}, {len(costs)} steps, plan {ep_ms:.1f} ms/step")
    plot = plot_episodes(
        all_obs,
        all_costs,
        run.path / "trajectory.png",
        title=f"{args.env}: {args.planner}{' open-loop' if args.open_loop else ' MPC'}",
        obs_labels=task.obs_labels,
    )
    summary = dict(
        mean_return=float(np.mean(returns)),
        episode_returns=returns,
        plan_ms_median=float(np.median(plan_ms)),
        episodes=args.episodes,
        env_steps=int(sum(len(c) for c in all_costs)),
        wall_s=time.perf_counter() - t_start,
        plot=plot.name,
    )
    if sim is not None:
        summary["physics_steps"] = sim.physics_steps
        summary["physics_steps_per_s"] = sim.physics_steps / max(1e-9, float(np.sum(plan_ms)) / 1e3)
    run.write_summary(summary)
    if not args.quiet:
        print(
            f"mean return {summary['mean_return']:.2f} over {args.episodes} episode(s); "
            f"median plan {summary['plan_ms_median']:.1f} ms; results in {run.path}"
        )
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mbplan`` console script."""
    args = build_parser().parse_args(argv)
    if args.command == "plan":
        run_plan(args)
    elif args.command == "demo":
        run_demo_command(args)
    elif args.command == "train" and args.algo == "pets":
        run_train_pets(args)
    elif args.command == "train" and args.algo == "pilco":
        run_train_pilco(args)
    elif args.command == "train" and args.algo == "sac":
        run_train_sac(args)
    elif args.command == "train" and args.algo == "mbpo":
        run_train_mbpo(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
