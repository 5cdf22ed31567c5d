"""PETS: probabilistic ensembles with trajectory sampling (Chua et al. 2018).

The loop, top to bottom:

1. ``seed_episodes`` episodes with uniformly random actions fill the replay buffer;
2. every following episode starts by refitting the ensemble on *all* transitions
   (bootstraps, holdout early stopping, elites), continuing the previous weights and
   Adam state;
3. the episode is played with MPC whose objective is trajectory sampling through the
   ensemble (P particles, TS-inf by default) and whose planner is CEM (or iCEM, MPPI);
4. its transitions join the buffer, a row goes to ``progress.csv`` and a checkpoint is
   written.

Nothing collected is lost: the checkpoint after every episode holds the ensemble
(weights, normalisers, elites, Adam state), the replay buffer, the generators and the
counters, written atomically; SIGINT and SIGTERM write one (with the partial episode's
transitions) before exiting, and ``resume`` continues from the last one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mbplan.agents.evaluation import Episode, play_episode, play_vector
from mbplan.agents.loop import RunLoop
from mbplan.buffer import ReplayBuffer
from mbplan.models.ensemble import ensemble_dynamics
from mbplan.models.learned_task import REWARDS, refit, task_for
from mbplan.mpc import MPC, BatchMPC
from mbplan.planners import PLANNERS, Planner, make_planner
from mbplan.rollout import PROPAGATIONS, TrajectorySampler
from mbplan.runs import read_file
from mbplan.settings import check_settings, device_setting, setting
from mbplan.speed import Choice, choose_bfloat16, choose_particles
from mbplan.tasks import Task, agent_settings, resolve_reward
from mbplan.tasks.base import signals_for
from mbplan.training import STOP_ON
from mbplan.types import STATE_SEED_STRIDE
from mbplan.video import EpisodeVideos, env_fps, recording_env


#: Per-env defaults. The planner is iCEM (Pinneri et al. 2020: 200 samples decaying
#: over 5 iterations, colored noise, elites kept): on the cart-pole it solved the seeds
#: the PETS paper's CEM (500 x 5) solved, at 0.24-0.28 s per step against 0.72 s
#: (BENCHMARKS.md), and every PETS figure since was made with it; ``--planner cem
#: --population 500`` is the paper's. Where the PETS paper gives another setting (5 CEM
#: iterations, 10% elites, 20 particles, 5 members) it is used (the particles where the
#: device multiplies fast: a CPU without native bfloat16 takes one per member,
#: ``mbplan.speed.choose_particles``); horizons are chosen
#: for these envs' time steps (the cart-pole here steps 0.1 s, PETS's 0.05 s). With
#: 40-step episodes the data are few, and a holdout patience of 5 epochs stopped the
#: refits long before the model was good (the cart-pole never rose in 10 episodes);
#: patience 25 with up to 300 epochs solved it in 2 of 5 seeds, patience 100 with up
#: to 2 000 epochs in 3 of 5, and, with CEM 200 x 5 as the planner (iCEM is the weaker
#: one there, through the true dynamics too), refits on all the transitions for 1 000
#: epochs without a holdout in 4 of 5 (BENCHMARKS.md), so the cart-pole uses the last.
#: The MuJoCo envs take the PETS paper's horizons (HalfCheetah 30, Reacher 25) and its
#: 200-unit members (4 layers for HalfCheetah). HalfCheetah's refits stop on the holdout
#: MSE, not the NLL: on a saved 5 000-transition HalfCheetah buffer the holdout NLL was
#: best after ~25-65 epochs, when the model explained -47% of the forward velocity's
#: change on later episodes; stopping on the MSE trained on (best epoch ~90-270) and
#: explained 73-74%, and a 25-episode run rose instead of falling (BENCHMARKS.md). The
#: PETS paper and mbrl-lib use no holdout at all for this env; MBPO stops on the MSE.
#: Hopper, driven by contacts alike, stops on the MSE too (by analogy; not measured).
@dataclass
class PETSConfig:
    """Every setting of a PETS run (written to ``config.json``).

    Attributes:
        env: a task id (mbplan's or registered) or module:attr; with reward learned, any
            Gymnasium id with a Box observation and action space.
        episodes: total episodes, the random seed episodes included.
        seed: seeds the env resets, the planner, the sampler, the model and the buffer.
        seed_episodes: episodes of random actions before the first model.
        horizon: H.
        population: CEM's N (MPPI's samples).
        iterations: planner iterations per step.
        elite_fraction: CEM's K / N.
        particles: P per action sequence; unset (auto; None from Python): the PETS paper's 20
            where the device runs bfloat16 natively (or is a GPU), one per member on a CPU
            that multiplies in float32 (mbplan.speed.choose_particles).
        ensemble_size: members E.
        hidden: width of the members' hidden layers.
        depth: number of hidden layers.
        planner: ``"cem"``, ``"icem"`` or ``"mppi"``.
        propagation: ``"tsinf"``, ``"ts1"``, ``"expectation"`` or ``"mean"``.
        risk: weight of the particles' cost std in a sequence's cost (mean + risk * std):
            > 0 is pessimistic (keeps plans where the members agree), < 0 optimistic
            (steers them to where the members disagree: exploration), 0 PETS's own.
        epochs: the most epochs per refit (holdout early stopping ends most sooner).
        patience: early-stopping patience.
        stop_on: the holdout score early stopping watches, ``"nll"`` or ``"mse"``.
        holdout_ratio: share of the transitions each refit holds out for early stopping and
            the elites; 0 trains on all of them, stopping on the training MSE (with patience
            at least the epochs: a fixed number of epochs, as the PETS paper's refits).
        max_steps: steps per episode (the env's limit if None).
        device: ``"cpu"`` or ``"cuda"``.
        bfloat16: run the ensemble's planning forward in bfloat16; unset (auto; None from Python): where
            the device runs bfloat16 natively (AMX, AVX-512 BF16, CUDA; mbplan.speed).
        tensorboard: also log each episode's row to TensorBoard (``out/tensorboard``).
        reward: ``"task"`` (the task's torch cost and termination), ``"learned"``
            (both learned from the env's transitions, refitted with the dynamics:
            :class:`~mbplan.models.learned_task.LearnedTask`), or ``"auto"`` (task where
            mbplan has a task for env, else learned; the command line's default).
        video: record episodes as MP4 and GIF in DIR/videos, the step and return on
            each frame, joined into videos/learning.mp4 at the end.
        video_every: record every N-th episode (and the last); about five over the run
            when None.
    """

    env: str = setting(task=False)
    episodes: int = setting(10, low=1)
    seed: int = setting(0, task=False)
    seed_episodes: int = setting(1, low=0)
    horizon: int = setting(25, low=1)
    population: int = setting(200, low=2)
    iterations: int = setting(5, low=1)
    elite_fraction: float = setting(0.1, low=0.0, low_open=True, high=1.0)
    particles: int | None = setting(None, low=1)
    ensemble_size: int = setting(5, low=1)
    hidden: int = setting(200, low=1)
    depth: int = setting(3, low=1)
    planner: str = setting("icem", choices=lambda: sorted(PLANNERS))
    propagation: str = setting("tsinf", choices=PROPAGATIONS)
    risk: float = 0.0
    epochs: int = setting(300, low=1)
    patience: int = setting(25, low=1)
    stop_on: str = setting("nll", choices=STOP_ON)
    holdout_ratio: float = setting(0.1, low=0.0, high=0.9)
    max_steps: int | None = setting(None, low=1)
    device: str = device_setting()
    bfloat16: bool | None = None
    tensorboard: bool = setting(False, task=False)
    reward: str = setting("task", choices=("auto", *REWARDS))
    video: bool = setting(False, task=False)
    video_every: int | None = setting(None, low=1, task=False)

    def __post_init__(self) -> None:
        check_settings(self)
        self.reward = str(resolve_reward(self.env, self.reward))

    @classmethod
    def for_env(cls, env: str | Task, **overrides: Any) -> PETSConfig:
        """The task's settings for ``"pets"`` (``Task.settings``), then ``overrides`` (None ignored).

        Args:
            env: a task, or the id (or ``module:attr``) of one.
        """
        env_id, values = agent_settings(env, "pets", overrides)
        return cls(env=env_id, **values)


class PETS(RunLoop, name="pets", config=PETSConfig, label="PETS"):
    """A PETS run (see the module docstring): :class:`~mbplan.agents.loop.RunLoop`'s arguments,
    and ``task`` (made from ``config.env`` when None)."""

    help = "probabilistic ensemble + trajectory sampling + CEM inside MPC"
    cli_defaults = {"reward": "auto"}
    FREE_SETTINGS = ("episodes", "device", "tensorboard", "video", "video_every")
    LEGACY_SETTINGS = {"stop_on": "nll", "reward": "task", "risk": 0.0, "holdout_ratio": 0.1,
                       "bfloat16": False, "particles": 20}  # fmt: skip
    KEPT_CHOICES = ("bfloat16", "particles")
    plays_vector_envs = True

    @classmethod
    def report(cls, summary: dict[str, Any]) -> str:
        return f"final return {summary['final_return']:.1f}, best {summary['best_return']:.1f}"

    def __init__(
        self, config: PETSConfig, out: str | Path, quiet: bool = False, task: Task | None = None
    ) -> None:
        speed: dict[str, Choice[Any]] = {  # auto settled
            "bfloat16": choose_bfloat16(config.bfloat16, config.device),
            "particles": choose_particles(config.particles, config.ensemble_size, config.device),
        }
        particles = int(speed["particles"].value)
        config = dataclasses.replace(config, bfloat16=speed["bfloat16"].value, particles=particles)
        super().__init__(config, out, quiet, speed)
        self.task = task_for(config.env, config.reward, task, seed=config.seed, device=config.device)
        self._env_kwargs: dict[str, Any] = {"max_episode_steps": config.max_steps} if config.max_steps else {}
        self.task.check(self.task.make_env(**self._env_kwargs))  # a bad task fails here, before any data
        self.videos = (
            EpisodeVideos(out, config.episodes, config.video_every, say=self.say) if config.video else None
        )
        # with videos, the one env is made to render (frames are drawn only for the recorded episodes)
        self.env = recording_env(self.videos, self.task.make_env, **self._env_kwargs)
        obs_space, act_space = self.env.observation_space, self.env.action_space
        assert obs_space.shape is not None and act_space.shape is not None
        self.obs_dim, self.act_dim = int(obs_space.shape[0]), int(act_space.shape[0])
        self.buffer = ReplayBuffer(self.obs_dim, self.act_dim, seed=config.seed)
        self.ensemble, self.model = ensemble_dynamics(
            self.task, self.obs_dim, self.act_dim, members=config.ensemble_size, hidden=config.hidden,
            depth=config.depth, seed=config.seed, device=config.device,
            inference_dtype=torch.bfloat16 if config.bfloat16 else None,
        )  # fmt: skip
        self.planner, self.sampler = self._planner_and_sampler(act_space)
        self.mpc = MPC(self.sampler, self.planner, config.horizon)
        self.action_rng = np.random.default_rng(config.seed + 7919)
        self.episodes_done = 0
        self.env_steps = 0
        self.returns: list[float] = []
        self.plan_ms: list[float] = []

    # ------------------------------------------------------------ checkpoints
    def checkpoint_state(self, folder: Path) -> dict[str, Any]:
        self.buffer.save(folder / "buffer.npz")
        state = {
            "ensemble": self.ensemble.checkpoint(),
            "planner_rng": self.planner.generator.get_state(),
            "sampler_rng": self.sampler.generator.get_state(),
            "action_rng": self.action_rng.bit_generator.state,
            "episodes_done": self.episodes_done,
            "env_steps": self.env_steps,
            "returns": self.returns,
            "plan_ms": self.plan_ms,
            "wall_s": self.wall_s,
        }
        return state

    def read_checkpoint_files(self, folder: Path, state: dict[str, Any]) -> ReplayBuffer:
        return read_file(folder / "buffer.npz", ReplayBuffer.load)

    def apply_choice(self, name: str, value: Any) -> None:
        if name == "bfloat16":
            self.ensemble.set_inference_dtype(torch.bfloat16 if value else None)
        elif name == "particles":
            self.sampler.num_particles = value

    def restore_checkpoint(self, state: dict[str, Any], files: ReplayBuffer) -> None:
        self.buffer = files
        self.ensemble.restore(state["ensemble"])
        self.planner.generator.set_state(state["planner_rng"])
        self.sampler.generator.set_state(state["sampler_rng"])
        self.action_rng.bit_generator.state = state["action_rng"]
        self.episodes_done = state["episodes_done"]
        self.env_steps = state["env_steps"]
        self.returns = list(state["returns"])
        self.plan_ms = list(state["plan_ms"])
        self.wall_s = float(state["wall_s"])

    def progress_rows(self) -> int:
        return self.episodes_done  # one row per episode, in order

    def progress_text(self) -> str:
        return f"{self.episodes_done} episodes, {len(self.buffer)} transitions"

    # ------------------------------------------------------------------ loop
    def finished(self) -> bool:
        return self.episodes_done >= self.config.episodes

    def step(self) -> None:
        """One episode: refit (after the random ones), play it with MPC, log its row."""
        ep = self.episodes_done
        ret, nll, ms = self._episode(ep)
        self.returns.append(ret)
        self.plan_ms.extend(ms)
        self.episodes_done += 1
        row = dict(
            episode=ep,
            episode_return=ret,
            env_steps=self.env_steps,
            holdout_nll=nll if nll is not None else math.nan,
            plan_ms_median=float(np.median(ms)) if ms else math.nan,
            wall_s=self.clock(),
            **self.learned_task_figures(),
        )
        kind = "random" if ep < self.config.seed_episodes else "PETS"
        nll_s = f"{nll:.3f}" if nll is not None else "-"
        ms_s = f"{np.median(ms):.0f}" if ms else "-"
        line = (f"episode {ep} ({kind}): return {ret:.1f}, holdout NLL {nll_s}, plan {ms_s} ms/step, "
                f"{self.wall_s:.0f} s")  # fmt: skip
        self.log(row, step=self.env_steps, line=line)

    def _episode(self, episode: int) -> tuple[float, float | None, list[float]]:
        """Play one episode; returns its return, the refit's holdout NLL and plan times."""
        random_actions = episode < self.config.seed_episodes
        holdout_nll: float | None = None
        if not random_actions:
            cfg = self.config
            fit = dict(epochs=cfg.epochs, patience=cfg.patience, stop_on=cfg.stop_on,
                       holdout_ratio=cfg.holdout_ratio, seed=cfg.seed + episode)  # fmt: skip
            metrics = refit(self.model, self.task, self.buffer, **fit)
            holdout_nll = metrics.holdout_nll[metrics.best_epoch]
        obs, _ = self.env.reset(seed=self.config.seed + episode)
        self.mpc.reset()
        total, done = 0.0, False
        record = self.videos is not None and self.videos.wants(episode)
        frames: list[np.ndarray] = []
        observations, actions, rewards = [obs], [], []
        spread: list[float] = []
        space = self.env.action_space
        while not done:
            self.check_stop()  # a stop keeps the episode's transitions so far
            if random_actions:
                action = self.action_rng.uniform(space.low, space.high).astype(np.float32)  # type: ignore[attr-defined]
            else:
                planned = len(self.mpc.plan_ms)
                action = self.mpc.act(obs)
                replanned = len(self.mpc.plan_ms) > planned
                spread.append(self.sampler.last_particle_std if replanned else math.nan)
            nxt, reward, terminated, truncated, _ = self.env.step(action)
            self.buffer.add(obs, action, nxt, float(reward), bool(terminated), bool(truncated))
            self.env_steps += 1
            total += float(reward)
            obs, done = nxt, terminated or truncated
            observations.append(obs)
            actions.append(np.asarray(action, dtype=np.float64))
            rewards.append(float(reward))
            if record:
                frames.append(self.env.render())  # type: ignore[arg-type]
        trace = {} if random_actions else {**self.mpc.trace(), "plan_particle_std": np.array(spread)}
        self._write_trajectory(episode, np.array(observations), np.array(actions), np.array(rewards), trace)
        if record and self.videos is not None:
            kind = " (random actions)" if random_actions else ""
            label = f"PETS episode {episode}{kind}"
            self.videos.save(f"episode-{episode:04d}", frames, rewards, label, env_fps(self.env))
        return total, holdout_nll, list(self.mpc.plan_ms)

    def evaluate(self, episodes: int, seed: int = 10_000, num_envs: int | None = None) -> list[float]:
        """Returns of ``episodes`` MPC episodes with the current model (env seeds ``seed, seed + 1, ...``).

        Played on a separate env (``num_envs`` of Gymnasium's vector envs at a time, as
        :meth:`play_episodes` plays them, when given); nothing is added to the buffer and
        the model is not refitted, so this measures the controller the last episode ended with.
        """
        return [ep.total for ep in self.play_episodes(episodes, seed, num_envs)]

    def _planner_and_sampler(self, act_space: Any) -> tuple[Planner, TrajectorySampler]:
        """A fresh planner and trajectory sampler of the run's settings, over its model."""
        config = self.config
        planner = make_planner(
            config.planner,
            act_space,
            samples=config.population,
            iterations=config.iterations,
            elite_fraction=config.elite_fraction,
            seed=config.seed,
            device=config.device,
        )
        sampler = TrajectorySampler(
            self.model,
            self.task.cost,
            num_particles=int(config.particles),
            propagation=config.propagation,
            risk=config.risk,
            terminated=self.task.terminated if self.task.can_terminate else None,
            seed=config.seed,
            cost_blocks=self.task.cost_blocks,
        )
        return planner, sampler

    def play_episodes(
        self, episodes: int, seed: int | None = None, num_envs: int | None = None
    ) -> Iterator[Episode]:
        """The episodes behind :meth:`evaluate` (``seed`` 10 000 when None): MPC over the
        model as it stands, on a separate env, each played as the iterator is advanced;
        nothing is stored or refitted.

        With ``num_envs`` B, the episodes are played B at a time over Gymnasium's vector
        envs, every env's state planned in one call per step (:class:`~mbplan.mpc.BatchMPC`
        through the batched trajectory sampling, a planner and sampler of their own), and
        the episode from start ``s`` has its controller seeded by ``s`` alone: it is played
        the same for any B, in any env (up to the last bits a larger batch's arithmetic can
        round otherwise), though not as the one-at-a-time episodes, whose draws go on from
        episode to episode.

        Raises:
            ValueError: the model was never fitted (the run ended in its random episodes).
        """
        if self.episodes_done <= self.config.seed_episodes:
            raise ValueError("evaluate needs a fitted model: train past the random seed episodes first")
        start = 10_000 if seed is None else seed
        if num_envs is None:
            env = self.task.make_env(**self._env_kwargs)
            return (
                play_episode(env, self.mpc.act, start + i, on_reset=self.mpc.reset) for i in range(episodes)
            )
        planner, sampler = self._planner_and_sampler(self.env.action_space)
        mpc = BatchMPC(sampler, planner, self.config.horizon)
        make = partial(self.task.make_env, **self._env_kwargs)
        base = int(self.config.seed)

        def seed_of(i: int) -> int:
            return base + STATE_SEED_STRIDE * (start + i + 1)

        played = play_vector(make, mpc, episodes, start, num_envs, seed_of=seed_of)
        return (p.episode for p in played)

    def _write_trajectory(
        self,
        episode: int,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        trace: dict[str, np.ndarray],
    ) -> None:
        """The newest episode as ``trajectory.png`` and ``trajectory.csv`` (the planner's figures with it)."""
        from mbplan.plotting import plot_episodes, write_trajectory

        kind = "random actions" if not trace else f"{self.config.planner} through the ensemble"
        plot_episodes([obs], [-rewards], self.run.path / "trajectory.png",
                      title=f"PETS on {self.config.env}, episode {episode} ({kind})",
                      signals=signals_for(self.task, self.obs_dim), planner=[trace])  # fmt: skip
        write_trajectory(self.run.path / "trajectory.csv", [obs], [actions], [rewards],
                         obs_labels=self.task.obs_labels, planner=[trace])  # fmt: skip

    def summary(self) -> dict[str, Any]:
        from mbplan.plotting import plot_learning_curve

        curve = self.run.path / "learning_curve.png"
        plot_learning_curve(
            self.returns, curve, title=f"PETS on {self.config.env}", seed_episodes=self.config.seed_episodes
        )
        return dict(
            final_return=self.returns[-1],
            best_return=max(self.returns),
            episode_returns=self.returns,
            episodes=self.episodes_done,
            env_steps=self.env_steps,
            plan_ms_median=float(np.median(self.plan_ms)) if self.plan_ms else None,
            first_plan_ms=float(self.plan_ms[0]) if self.plan_ms else None,
            wall_s=self.wall_s,
            **self.learned_task_figures(),
        )
