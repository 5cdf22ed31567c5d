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
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mbplan.agents.evaluation import Episode, play_episode, play_vector
from mbplan.models.simulator import MujocoSimulator
from mbplan.mpc import MPC, BatchMPC, step_trace
from mbplan.planners import PLANNERS, batch_planners, make_planner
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
#: How ``--num-envs`` envs are stepped (Gymnasium's ``SyncVectorEnv``, ``AsyncVectorEnv``).
VECTOR_MODES = ("sync", "async")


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
        num_envs: envs played at once, through Gymnasium's vector API, their states
            planned in one batched call per step (through the task's equations, or the
            simulator from each env's physics state); episode i still starts from seed + i.
        vector: the vector env: sync (the envs stepped in this process, one after
            another) or async (each env in a process of its own).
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
    num_envs: int = setting(1, low=1, task=False)
    vector: str = setting("sync", choices=VECTOR_MODES, task=False)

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
    if config.num_envs > 1:
        batching = batch_planners()
        for refused, why in (
            (config.planner not in batching, f"planner {config.planner} plans one state at a time"),
            (
                config.model == "simulator" and config.vector == "async",
                "the simulator model reads each env's physics state, kept in its own process by async envs",
            ),
            (config.open_loop or config.replan_every > 1, "every env replans every step"),
            (config.video, "videos are filmed of one env"),
        ):
            if refused:
                raise SettingError(
                    f"num_envs {config.num_envs}: {why}; many envs at once take planner "
                    f"{', '.join(batching)}, replan_every 1, no open_loop or video, and sync envs for "
                    "the simulator model"
                )


def _compile_choice(config: PlanConfig, planner: Any, env: Any) -> Choice:
    """Whether to compile this run's rollout (``config.compile``, or auto from its work)."""
    if config.model == "simulator":
        return Choice(False, "the simulator's rollouts are MuJoCo's own, not torch's")
    limit = env.spec.max_episode_steps if env.spec is not None else None
    steps = config.max_steps or limit or 1000
    per_episode = 1 if config.open_loop else math.ceil(steps / config.replan_every)
    plans = math.ceil(config.episodes / config.num_envs) * per_episode  # one call plans every env
    iterations = int(getattr(planner, "iterations", 1))
    assert config.samples is not None and config.horizon is not None
    samples = config.samples * config.num_envs
    saving = rollout_saving_s(rollouts=plans * iterations, horizon=config.horizon, samples=samples)
    return choose_compile(
        config.compile, saving_s=saving, kind="rollout", work=f"{plans} plans", device=config.device
    )


@dataclass
class Controller:
    """What ``mbplan plan`` plays: the env and the MPC controller of a resolved config.

    Attributes:
        config: the settings, the task's filling what was left unset, auto settled.
        task: the task.
        env: the env the episodes are played in.
        mpc: MPC over the rollout (the task's equations or the simulator) and the planner
            (a :class:`~mbplan.mpc.BatchMPC` for ``num_envs`` > 1).
        sim: the MuJoCo simulator the rollout steps (None with the true equations).
        speed: the auto choices (``compile``), for the run's lines and summary.
    """

    config: PlanConfig
    task: Task
    env: Any
    mpc: MPC | BatchMPC
    sim: MujocoSimulator | None
    speed: dict[str, Choice[Any]]


def make_controller(config: PlanConfig, task: Task, env: Any) -> Controller:
    """The MPC controller of ``config`` (resolved for ``task``) over ``env``'s actions.

    Raises:
        SettingError: a model or terminal cost the task cannot give.
    """
    config = config.resolved(task)
    check_plan(config, task)
    horizon = config.horizon
    assert config.samples is not None and horizon is not None  # resolved() fills them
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
    sim = None
    rollout: RolloutCost | SequenceRolloutCost
    if config.model == "simulator":
        assert isinstance(task, MujocoTask)
        sim = MujocoSimulator(env, nthread=config.threads)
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
    mpc: MPC | BatchMPC
    if config.num_envs > 1:
        mpc = BatchMPC(rollout, planner, horizon)
    else:
        mpc = MPC(rollout, planner, horizon, replan_every=config.replan_every, open_loop=config.open_loop)
    return Controller(config, task, env, mpc, sim, {"compile": compile_choice})


def play_plans(controller: Controller, quiet: bool = True, frames: bool = False) -> Iterator[PlayedEpisode]:
    """The plan loop: ``config.episodes`` MPC episodes from the starts ``seed, seed + 1, ...``,
    each played as the iterator is advanced (a bar of its steps unless ``quiet``;
    ``frames``: its renders kept)."""
    c = controller
    if isinstance(c.mpc, BatchMPC):
        yield from _play_vector(c, c.mpc, quiet)
        return
    limit = c.env.spec.max_episode_steps if c.env.spec else None
    for ep in range(c.config.episodes):
        bar = tqdm(total=limit, desc=f"episode {ep}", leave=False, disable=quiet)
        t_ep = time.perf_counter()
        shots: list[np.ndarray] | None = [] if frames else None
        episode = play_episode(
            c.env,
            c.mpc.act,
            c.config.seed + ep,
            on_reset=c.mpc.reset,
            state=c.sim.get_state if c.sim is not None else None,
            on_step=partial(bar.update, 1),
            frames=shots,
        )
        bar.close()
        yield PlayedEpisode(
            ep, episode, list(c.mpc.plan_ms), c.mpc.trace(), shots or [], time.perf_counter() - t_ep
        )


def _play_vector(c: Controller, mpc: BatchMPC, quiet: bool) -> Iterator[PlayedEpisode]:
    """The plan loop over ``num_envs`` envs of Gymnasium's vector API (:func:`play_vector`):
    episode ``i`` starts from the reset with seed ``seed + i`` in whichever env is free,
    and the episodes come out in their order."""
    cfg = c.config
    kw = {"max_episode_steps": cfg.max_steps} if cfg.max_steps else {}
    make = partial(c.task.make_env, **kw)
    sim = c.sim
    states_of = None if sim is None else (lambda venv: sim.get_states(venv.envs))
    played = play_vector(
        make, mpc, cfg.episodes, cfg.seed, cfg.num_envs, vector=cfg.vector, quiet=quiet, states_of=states_of
    )
    for ep in played:
        yield PlayedEpisode(ep.index, ep.episode, ep.plan_ms, step_trace(ep.stats), [], ep.wall_s)


@dataclass
class PlayedEpisode:
    """One episode of :func:`play_plans`: the episode, its plans' times and trace, its frames."""

    index: int
    episode: Episode
    plan_ms: list[float]
    trace: dict[str, np.ndarray]
    frames: list[np.ndarray]
    wall_s: float


def run_plan(config: PlanConfig, out: str | Path, quiet: bool = False) -> dict[str, Any]:
    """Play ``config.episodes`` MPC episodes and write the run folder ``out``.

    The run's I/O around :func:`play_plans`: the folder, ``config.json``, a row of
    ``progress.csv`` and a line per episode, the videos, the trajectory's plot and CSV,
    ``summary.json``.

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
    max_steps = config.resolved(task).max_steps
    env_kw = {"max_episode_steps": max_steps} if max_steps else {}
    say = (lambda msg: None) if quiet else print
    videos = EpisodeVideos(run.path, config.episodes, every=1, say=say) if config.video else None
    env = (videos.env(task.make_env, **env_kw) if videos is not None else None) or task.make_env(**env_kw)
    if videos is not None and not videos.enabled:
        videos = None
    controller = make_controller(config, task, env)
    config, sim = controller.config, controller.sim
    announce(controller.speed, quiet)
    settings = dataclasses.asdict(config)
    if sim is not None:
        settings["threads"] = sim.nthread
    run.claim("plan")
    run.write_config(settings)
    played: list[PlayedEpisode] = []
    video_files: list[str] = []
    t_start = time.perf_counter()
    for p in play_plans(controller, quiet, frames=videos is not None):
        played.append(p)
        if videos is not None and p.frames:
            label = f"episode {p.index}"
            written = videos.save(f"episode-{p.index:04d}", p.frames, p.episode.rewards, label, env_fps(env))
            video_files.extend(str(f.relative_to(run.path)) for f in written)
        costs = -p.episode.rewards
        ep_ms = float(np.median(p.plan_ms))
        row = dict(episode=p.index, episode_return=p.episode.total, steps=len(costs),
                   final_step_cost=float(costs[-1]), plan_ms_median=ep_ms, wall_s=p.wall_s)  # fmt: skip
        run.append_progress(row)
        say(f"episode {p.index}: return {p.episode.total:.2f}, {len(costs)} steps, plan {ep_ms:.1f} ms/step")
    summary = _write_plan_results(run, config, task, played, time.perf_counter() - t_start)
    summary["speed"] = speed_lines(controller.speed)
    summary["num_envs"] = config.num_envs
    if video_files:
        summary["videos"] = video_files
    if sim is not None:
        plan_ms = [ms for p in played for ms in p.plan_ms]
        summary["physics_steps"] = sim.physics_steps
        summary["physics_steps_per_s"] = sim.physics_steps / max(1e-9, float(np.sum(plan_ms)) / 1e3)
    run.write_summary(summary)
    say(
        f"mean return {summary['mean_return']:.2f} over {config.episodes} episode(s); "
        f"median plan {summary['plan_ms_median']:.1f} ms; results in {run.path}"
    )
    return summary


def _write_plan_results(
    run: RunDir, config: PlanConfig, task: Task, played: list[PlayedEpisode], wall_s: float
) -> dict[str, Any]:
    """The trajectory's plot and CSV of the played episodes; returns the summary's figures."""
    obs = [p.episode.observations for p in played]
    rewards = [p.episode.rewards for p in played]
    traces = [p.trace for p in played]
    plan_ms = [ms for p in played for ms in p.plan_ms]
    plot = plot_episodes(
        obs,
        [-r for r in rewards],
        run.path / "trajectory.png",
        title=f"{config.env}: {config.planner}{' open-loop' if config.open_loop else ' MPC'}",
        signals=signals_for(task, obs[0].shape[1]),
        planner=traces,
    )
    write_trajectory(run.path / "trajectory.csv", obs, [p.episode.actions for p in played], rewards,
                     obs_labels=task.obs_labels, planner=traces)  # fmt: skip
    returns = [p.episode.total for p in played]
    return dict(
        mean_return=float(np.mean(returns)),
        episode_returns=returns,
        plan_ms_median=float(np.median(plan_ms)),
        # the first plan pays the one-off costs (a compile, the first allocations)
        first_plan_ms=float(plan_ms[0]),
        episodes=config.episodes,
        env_steps=int(sum(len(r) for r in rewards)),
        wall_s=wall_s,
        plot=plot.name,
        trajectory="trajectory.csv",
        cpu=cpu_description(),  # which kind of CPU the times were measured on
    )
