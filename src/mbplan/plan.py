"""Closed-loop MPC in a real env with a known model: what ``mbplan plan`` runs.

The model is the task's own torch equations (``model="true"``) or MuJoCo itself
(``model="simulator"``, planned from the env's full physics state). The episodes are
played by the loop the agents evaluate with (:func:`~mbplan.agents.evaluation.play_episode`),
and the run folder gets ``config.json``, ``progress.csv`` (a row per episode),
``summary.json``, ``trajectory.png`` (the task's few signals, the step cost and the
planner's own figures per step), ``trajectory.csv`` (every observation, action, reward
and planner figure per step) and, with ``video``, ``videos/``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mbplan.agents.evaluation import play_episode
from mbplan.models.simulator import MujocoSimulator
from mbplan.mpc import MPC
from mbplan.planners import PLANNERS, make_planner
from mbplan.plotting import plot_episodes, write_trajectory
from mbplan.rollout import RolloutCost, SequenceRolloutCost
from mbplan.runs import RunDir
from mbplan.settings import SettingError, check_settings, declare_task_settings, device_setting, setting
from mbplan.speed import Choice, announce, choose_compile, cpu_description, rollout_saving_s
from mbplan.speed import lines as speed_lines
from mbplan.tasks import MUJOCO_TASKS, MujocoTask, Task, make_task
from mbplan.tasks.base import signals_for
from mbplan.video import EpisodeVideos, env_fps

MODELS = ("auto", "true", "simulator")


@dataclass
class PlanConfig:
    """Every setting of an ``mbplan plan`` run (written to ``config.json``).

    Attributes:
        env: a task id, registered, or module:attr.
        model: the task's torch equations (true) or MuJoCo's own rollouts (simulator);
            auto picks whichever the env has.
        planner: a planner of the registry (mbplan.planners.PLANNERS).
        samples: N sequences per iteration (the task's default when None).
        horizon: H steps planned ahead (the task's default when None).
        iterations: refits per plan (CEM 5, iCEM 4, MPPI 1 when None).
        temperature: MPPI's lambda (the task's default when None).
        noise_std: CEM's initial and MPPI's noise std (the task's default when None).
        episodes: episodes played.
        max_steps: steps per episode (the env's time limit when None).
        seed: seeds the env resets (episode i starts from seed + i) and the planner.
        device: cpu or cuda.
        open_loop: plan once, play the plan out.
        terminal_cost: use the task's cost-to-go heuristic as V(x_H).
        replan_every: replan every this many steps.
        compile: torch.compile the rollout (known dynamics); unset (auto; None from Python): when the run's
            plans are expected to save more than the compile costs and a C++ compiler is
            present (mbplan.speed), so a short run stays eager.
        threads: the simulator's rollout threads (torch's thread count when None).
        env_kwargs: env settings shared by env and cost, e.g. push=1.0.
        video: record every episode to DIR/videos (MP4 and GIF, the step and return on
            each frame).
    """

    env: str = setting(task=False)
    model: str = setting("auto", choices=MODELS)
    planner: str = setting("cem", choices=lambda: sorted(PLANNERS))
    samples: int | None = setting(None, low=1)
    horizon: int | None = setting(None, low=1)
    iterations: int | None = setting(None, low=1)
    temperature: float | None = setting(None, low=0.0, low_open=True)
    noise_std: float | None = setting(None, low=0.0, low_open=True)
    episodes: int = setting(1, low=1)
    max_steps: int | None = setting(None, low=1)
    seed: int = setting(0, task=False)
    device: str = device_setting()
    open_loop: bool = False
    terminal_cost: bool = False
    replan_every: int = setting(1, low=1)
    compile: bool | None = None
    threads: int | None = setting(None, low=1)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    video: bool = setting(False, task=False)

    def __post_init__(self) -> None:
        check_settings(self)

    def resolved(self, task: Task) -> PlanConfig:
        """This config with the model and the planner's settings the task's defaults fill in."""
        d = task.settings_for("plan")
        model = self.model
        if model == "auto":
            model = "simulator" if isinstance(task, MujocoTask) else "true"
        iterations = self.iterations
        if iterations is None and self.planner == "cem":
            iterations = d.get("iterations")
        return dataclasses.replace(
            self,
            env_kwargs=dict(task.env_kwargs),
            model=model,
            samples=self.samples if self.samples is not None else d.get("samples", 500),
            horizon=self.horizon if self.horizon is not None else d.get("horizon", 20),
            iterations=iterations,
            temperature=self.temperature if self.temperature is not None else d.get("temperature", 1.0),
            noise_std=self.noise_std if self.noise_std is not None else d.get("noise_std"),
        )


declare_task_settings("plan", PlanConfig)  # a task's TaskSettings("plan", ...) are typed against it


def check_plan(config: PlanConfig, task: Task) -> None:
    """Refuse a model or terminal cost the task cannot give (``config`` resolved).

    Raises:
        SettingError: naming what the env lacks and what to try.
    """
    if config.model == "simulator" and not isinstance(task, MujocoTask):
        mujoco_ids = ", ".join(t.env_id for t in MUJOCO_TASKS)
        raise SettingError(f"model simulator needs a MuJoCo env ({mujoco_ids}), got {config.env}")
    if config.model == "true" and not task.has_dynamics:
        raise SettingError(f"{config.env} has no known dynamics to plan with; try model simulator")
    if isinstance(task, MujocoTask) and config.model == "simulator":
        has_v = task.has_physics_cost_to_go
    else:
        has_v = task.has_cost_to_go
    if config.terminal_cost and not has_v:
        raise SettingError(f"{config.env} has no cost-to-go heuristic for terminal_cost")


def _compile_choice(config: PlanConfig, planner: Any, env: Any) -> Choice:
    """Whether to compile this run's rollout (``config.compile``, or auto from its work)."""
    if config.model == "simulator":
        return Choice(False, "the simulator's rollouts are MuJoCo's own, not torch's")
    limit = env.spec.max_episode_steps if env.spec is not None else None
    steps = config.max_steps or limit or 1000
    per_episode = 1 if config.open_loop else math.ceil(steps / config.replan_every)
    plans = config.episodes * per_episode
    iterations = int(getattr(planner, "iterations", 1))
    assert config.samples is not None and config.horizon is not None
    saving = rollout_saving_s(rollouts=plans * iterations, horizon=config.horizon, samples=config.samples)
    return choose_compile(
        config.compile, saving_s=saving, kind="rollout", work=f"{plans} plans", device=config.device
    )


def run_plan(config: PlanConfig, out: str | Path, quiet: bool = False) -> dict[str, Any]:
    """Play ``config.episodes`` MPC episodes and write the run folder ``out``.

    Args:
        config: the settings (task defaults fill the ones left None).
        out: a new or empty folder (the run-folder rule of :class:`~mbplan.runs.RunDir`).
        quiet: no progress bar or per-episode lines.

    Returns:
        The summary written to ``summary.json``.

    Raises:
        ValueError: for an unknown env, a bad task, a model or terminal cost the env has
            not, or an ``out`` that holds something else (all before any work).
    """
    task = make_task(config.env, **config.env_kwargs)
    run = RunDir(out)
    run.claim("plan", dry_run=True)  # refused before any work
    task.check(task.make_env())
    config = config.resolved(task)
    check_plan(config, task)
    env_kw = {"max_episode_steps": config.max_steps} if config.max_steps else {}
    say = (lambda msg: None) if quiet else print
    videos = EpisodeVideos(run.path, config.episodes, every=1, say=say) if config.video else None
    env = (videos.env(task.make_env, **env_kw) if videos is not None else None) or task.make_env(**env_kw)
    if videos is not None and not videos.enabled:
        videos = None
    assert config.samples is not None and config.horizon is not None
    planner = make_planner(
        config.planner,
        env.action_space,
        samples=config.samples,
        iterations=config.iterations,
        noise_std=config.noise_std,
        temperature=float(config.temperature or 1.0),
        seed=config.seed,
        device=config.device,
        keep_nominal=config.model == "simulator",
    )
    compile_choice = _compile_choice(config, planner, env)
    config = dataclasses.replace(config, compile=compile_choice.value)
    assert config.horizon is not None
    speed = {"compile": compile_choice}
    announce(speed, quiet)
    sim = None
    settings = dataclasses.asdict(config)
    rollout: RolloutCost | SequenceRolloutCost
    if config.model == "simulator":
        assert isinstance(task, MujocoTask)
        sim = MujocoSimulator(env, nthread=config.threads)
        settings["threads"] = sim.nthread
        # the simulator's states are MuJoCo's full physics vectors, not observations
        rollout = SequenceRolloutCost(
            sim,
            task.physics_cost,
            terminal_cost=task.physics_cost_to_go if config.terminal_cost else None,
            terminated=task.physics_terminated if task.can_terminate else None,
        )
    else:
        rollout = RolloutCost(
            task.dynamics,
            task.cost,
            terminal_cost=task.cost_to_go if config.terminal_cost else None,
            terminated=task.terminated if task.can_terminate else None,
            compile=compile_choice.value,
        )
    mpc = MPC(rollout, planner, config.horizon, replan_every=config.replan_every, open_loop=config.open_loop)
    run.claim("plan")
    run.write_config(settings)
    returns, plan_ms, all_obs, all_costs = [], [], [], []
    all_actions, all_rewards, traces = [], [], []
    video_files: list[str] = []
    t_start = time.perf_counter()
    limit = env.spec.max_episode_steps if env.spec else None
    for ep in range(config.episodes):
        bar = tqdm(total=limit, desc=f"episode {ep}", leave=False, disable=quiet)
        t_ep = time.perf_counter()
        frames: list[np.ndarray] | None = [] if videos is not None else None
        episode = play_episode(
            env,
            mpc.act,
            config.seed + ep,
            on_reset=mpc.reset,
            state=sim.get_state if sim is not None else None,
            on_step=partial(bar.update, 1),
            frames=frames,
        )
        bar.close()
        if videos is not None and frames:
            written = videos.save(f"episode-{ep:04d}", frames, episode.rewards, f"episode {ep}", env_fps(env))
            video_files.extend(str(p.relative_to(run.path)) for p in written)
        costs = -episode.rewards
        ep_ms = float(np.median(mpc.plan_ms))
        returns.append(episode.total)
        plan_ms.extend(mpc.plan_ms)
        all_obs.append(episode.observations)
        all_costs.append(costs)
        all_actions.append(episode.actions)
        all_rewards.append(episode.rewards)
        traces.append(mpc.trace())
        row = dict(
            episode=ep,
            episode_return=episode.total,
            steps=len(costs),
            final_step_cost=float(costs[-1]),
            plan_ms_median=ep_ms,
            wall_s=time.perf_counter() - t_ep,
        )
        run.append_progress(row)
        if not quiet:
            print(f"episode {ep}: return {episode.total:.2f}, {len(costs)} steps, plan {ep_ms:.1f} ms/step")
    plot = plot_episodes(
        all_obs,
        all_costs,
        run.path / "trajectory.png",
        title=f"{config.env}: {config.planner}{' open-loop' if config.open_loop else ' MPC'}",
        signals=signals_for(task, all_obs[0].shape[1]),
        planner=traces,
    )
    write_trajectory(run.path / "trajectory.csv", all_obs, all_actions, all_rewards,
                     obs_labels=task.obs_labels, planner=traces)  # fmt: skip
    summary: dict[str, Any] = dict(
        mean_return=float(np.mean(returns)),
        episode_returns=returns,
        plan_ms_median=float(np.median(plan_ms)),
        # the first plan pays the one-off costs (a compile, the first allocations)
        first_plan_ms=float(plan_ms[0]),
        episodes=config.episodes,
        env_steps=int(sum(len(c) for c in all_costs)),
        wall_s=time.perf_counter() - t_start,
        plot=plot.name,
        trajectory="trajectory.csv",
    )
    summary["speed"] = speed_lines(speed)
    summary["cpu"] = cpu_description()  # which kind of CPU the times were measured on
    if video_files:
        summary["videos"] = video_files
    if sim is not None:
        summary["physics_steps"] = sim.physics_steps
        summary["physics_steps_per_s"] = sim.physics_steps / max(1e-9, float(np.sum(plan_ms)) / 1e3)
    run.write_summary(summary)
    if not quiet:
        print(
            f"mean return {summary['mean_return']:.2f} over {config.episodes} episode(s); "
            f"median plan {summary['plan_ms_median']:.1f} ms; results in {run.path}"
        )
    return summary
