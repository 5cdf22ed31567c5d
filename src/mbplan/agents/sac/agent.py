"""The SAC agent: collect, update, evaluate, checkpoint.

Uniform random actions for ``learning_starts`` steps, then ``gradient_steps`` updates
per env step (:mod:`~mbplan.agents.sac.learners`); a deterministic evaluation every
``eval_every`` steps; a checkpoint (networks, optimisers, temperature, replay buffer,
generators, counters, the env's own state mid-episode) at each evaluation and on
SIGINT/SIGTERM; ``resume`` continues from it. Actions are scaled from ``[-1, 1]`` to
the env's bounds only when they reach it.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from mbplan.agents.evaluation import Episode, episode_returns, play_episode
from mbplan.agents.loop import RunLoop
from mbplan.agents.sac.config import SACConfig
from mbplan.agents.sac.learners import make_learner
from mbplan.buffer import ReplayBuffer
from mbplan.runs import read_file
from mbplan.tasks import Task, find_task
from mbplan.video import EpisodeVideos, env_fps, recording_env


def evaluate(env: gym.Env, act: Any, episodes: int, seed: int, scale: Any) -> float:
    """Mean return of ``episodes`` deterministic episodes (seeds ``seed, seed + 1, ...``)."""
    return sum(episode_returns(env, lambda obs: scale(act(obs)), episodes, seed)) / episodes


class SAC(RunLoop, name="sac", config=SACConfig, label="SAC"):
    """The SAC agent (see the module docstring): :class:`~mbplan.agents.loop.RunLoop`'s arguments,
    and ``task`` (found for ``config.env`` when None; a plain Gymnasium id needs none)."""

    help = "soft actor-critic (model-free baseline)"
    FREE_SETTINGS: ClassVar[tuple[str, ...]] = ("total_steps", "device", "compile", "video", "video_every")
    LEGACY_SETTINGS = {"bfloat16": False, "gradients": "manual"}  # before they existed
    KEPT_CHOICES: ClassVar[tuple[str, ...]] = ("bfloat16",)
    bar_unit = "step"

    @classmethod
    def report(cls, summary: dict[str, Any]) -> str:
        return f"final evaluation return {summary['final_return']:.1f}"

    def __init__(
        self, config: SACConfig, out: str | Path, quiet: bool = False, task: Task | None = None
    ) -> None:
        # compile and bfloat16 (and MBPO's G) left to auto are settled now, for this machine and this run
        speed = config.speed()
        config = dataclasses.replace(config, **{name: choice.value for name, choice in speed.items()})
        super().__init__(config, out, quiet, speed)
        # SAC needs no torch cost: a plain Gymnasium id without a task is built by gym.make
        self.task = find_task(config.env) if task is None else task
        if self.task is not None and self.task.env_id != config.env:
            raise ValueError(f"config.env is {config.env!r} but the task is {self.task.env_id!r}")
        kw: dict[str, Any] = {"max_episode_steps": config.max_steps} if config.max_steps else {}
        make = self.task.make_env if self.task is not None else partial(gym.make, config.env)
        self.env = make(**kw)
        if config.video:
            n_evals = max(1, config.total_steps // config.eval_every)
            self.videos = EpisodeVideos(out, n_evals, config.video_every, say=self.say)
        # with videos, the evaluation env renders: the first episode of a recorded evaluation is filmed
        self.eval_env = recording_env(self.videos, make, **kw)
        #: makes one more evaluation env (without rendering): a vector env's, for instance
        self.make_eval_env: Callable[[], gym.Env] = partial(make, **kw)
        space = self.env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"SAC needs a continuous (Box) action space, got {space}")
        assert self.env.observation_space.shape is not None
        self.obs_dim, self.act_dim = int(self.env.observation_space.shape[0]), int(space.shape[0])
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)
        self.learner = make_learner(self.obs_dim, self.act_dim, config, config.seed)
        self.buffer = ReplayBuffer(self.obs_dim, self.act_dim, capacity=config.buffer_size, seed=config.seed)
        self.rng = np.random.default_rng(config.seed + 17)
        self.steps = 0
        self.episodes = 0
        self.evals: list[tuple[int, float]] = []
        self._obs: np.ndarray | None = None

    @property
    def eval_seed(self) -> int:
        """The seed of every evaluation's first episode (the next ones count up from it)."""
        return 10_000 + self.config.seed * 100

    def scale(self, a: np.ndarray) -> np.ndarray:
        """``[-1, 1]`` to the env's bounds."""
        return (self.low + (np.asarray(a, dtype=np.float64) + 1.0) * 0.5 * (self.high - self.low)).astype(
            np.float32
        )

    # ------------------------------------------------------------ checkpoints
    def checkpoint_state(self, folder: Path) -> dict[str, Any]:
        """The networks, optimisers, temperature, replay buffer (a file), generators,
        counters and the env's own state mid-episode."""
        self.buffer.save(folder / "buffer.npz")
        return dict(
            learner=self.learner.state_dict(),
            rng=self.rng.bit_generator.state,
            steps=self.steps,
            episodes=self.episodes,
            evals=self.evals,
            wall_s=self.wall_s,
            obs=self._obs,
            env_rng=self.env.unwrapped.np_random.bit_generator.state,
            env_state=_env_state(self.env),
        )

    def read_checkpoint_files(self, folder: Path, state: dict[str, Any]) -> dict[str, ReplayBuffer]:
        return {"buffer": read_file(folder / "buffer.npz", ReplayBuffer.load)}

    def apply_choice(self, name: str, value: Any) -> None:
        if name == "bfloat16":
            self.learner.bfloat16 = value

    def restore_checkpoint(self, state: dict[str, Any], files: dict[str, ReplayBuffer]) -> None:
        self.buffer = files["buffer"]
        self.learner.load_state_dict(state["learner"])
        self.rng.bit_generator.state = state["rng"]
        self.steps, self.episodes = state["steps"], state["episodes"]
        self.evals, self.wall_s = list(state["evals"]), state["wall_s"]
        if state["obs"] is not None:
            self.env.reset(seed=self.config.seed)  # then put the episode back where it was
            self.env.unwrapped.np_random.bit_generator.state = state["env_rng"]
            if state["env_state"] is not None:
                _set_env_state(self.env, state["env_state"])
                self._obs = state["obs"]
            else:  # the env's state cannot be put back: never pair the saved obs with another state
                self._obs, _ = self.env.reset()
                self.episodes += 1
                print(
                    f"{self.config.env}: the env's state cannot be restored, so the episode interrupted at "
                    f"step {self.steps} ends at the checkpoint and a new one starts",
                    file=sys.stderr,
                )

    def progress_rows(self) -> int:
        return len(self.evals)  # one row per evaluation

    def progress_text(self) -> str:
        return f"{self.steps} env steps"

    # ------------------------------------------------------------------- loop
    def bar_total(self) -> int:
        return self.config.total_steps

    def bar_done(self) -> int:
        return self.steps

    def begin(self) -> None:
        if self._obs is None:
            self._obs, _ = self.env.reset(seed=self.config.seed)

    def finished(self) -> bool:
        return self.steps >= self.config.total_steps

    def step(self) -> None:
        """One env step and its updates; an evaluation every ``eval_every`` steps."""
        self._step()
        if self.steps % self.config.eval_every == 0:
            self.clock()
            self._evaluate()

    def _step(self) -> None:
        cfg = self.config
        assert self._obs is not None
        if self.steps < cfg.learning_starts:
            a = self.rng.uniform(-1.0, 1.0, self.act_dim)
        else:
            a = self._act(self._obs)
        nxt, reward, terminated, truncated, _ = self.env.step(self.scale(a))
        self.buffer.add(self._obs, a, nxt, float(reward), bool(terminated), bool(truncated))
        self.steps += 1
        if terminated or truncated:
            self.episodes += 1
            self._obs, _ = self.env.reset()
            self._episode_ended()
        else:
            self._obs = nxt
        if self.steps >= cfg.learning_starts:
            self._learn()

    def _act(self, obs: np.ndarray) -> np.ndarray:
        """The action in ``[-1, 1]`` once learning runs: the policy's sample (a subclass may plan)."""
        return self.learner.act(obs)

    def _episode_ended(self) -> None:  # noqa: B027 - optional hook
        """Runs after the env is reset at the end of a training episode."""

    def _learn(self) -> None:
        """The updates after one env step: ``gradient_steps`` on replay batches."""
        for _ in range(self.config.gradient_steps):
            self.learner.update(self.buffer.sample(self.config.batch_size))

    def play_episodes(self, episodes: int, seed: int | None = None) -> Iterator[Episode]:
        """``episodes`` episodes of the deterministic policy as it stands on the evaluation
        env, from the starts ``seed, seed + 1, ...`` (the run's evaluation starts by
        default, so the first ``eval_episodes`` are an evaluation's), each played as the
        iterator is advanced. Nothing is stored."""
        start = self.eval_seed if seed is None else seed

        def act(o: np.ndarray) -> np.ndarray:
            return self.scale(self.learner.act(o, deterministic=True))

        return (play_episode(self.eval_env, act, start + i) for i in range(episodes))

    def _evaluate(self) -> None:
        cfg = self.config
        seed = self.eval_seed

        def act(o: np.ndarray) -> np.ndarray:
            return self.scale(self.learner.act(o, deterministic=True))

        if self.videos is not None and self.videos.wants(len(self.evals)):
            # the first episode filmed, the rest as evaluate() plays them: the same seeds, the same return
            frames: list[np.ndarray] = []
            first = play_episode(self.eval_env, act, seed, frames=frames)
            rest = episode_returns(self.eval_env, act, cfg.eval_episodes - 1, seed + 1)
            ret = sum([first.total, *rest]) / cfg.eval_episodes  # evaluate()'s order of sums
            label = f"{self.label} at {self.steps} steps"
            self.videos.save(f"eval-{self.steps:08d}", frames, first.rewards, label, env_fps(self.eval_env))
        else:
            ret = evaluate(
                self.eval_env,
                lambda o: self.learner.act(o, deterministic=True),
                cfg.eval_episodes,
                seed,
                self.scale,
            )
        self.evals.append((self.steps, ret))
        elapsed = self.wall_s
        row = dict(
            env_steps=self.steps,
            eval_return=ret,
            episodes=self.episodes,
            alpha=self.learner.alpha,
            wall_s=elapsed,
            **self._progress_extra(),
        )
        line = f"step {self.steps}: eval return {ret:.1f}, alpha {self.learner.alpha:.3f}, {elapsed:.0f} s"
        self.log(row, step=self.steps, line=line)

    def _progress_extra(self) -> dict[str, Any]:
        """Columns a subclass adds to each ``progress.csv`` row."""
        return {}

    def video_fps(self) -> float:
        return env_fps(self.eval_env)

    def summary(self) -> dict[str, Any]:
        from mbplan.plotting import plot_eval_curve

        steps = [s for s, _ in self.evals]
        rets = [r for _, r in self.evals]
        if self.evals:
            plot_eval_curve(
                {self.label: (steps, rets)},
                self.run.path / "learning_curve.png",
                title=f"{self.label} on {self.config.env}",
            )
        summary = dict(
            final_return=rets[-1] if rets else math.nan,
            best_return=max(rets) if rets else math.nan,
            eval_steps=steps,
            eval_returns=rets,
            env_steps=self.steps,
            episodes=self.episodes,
            wall_s=self.wall_s,
            s_per_env_step=self.wall_s / max(1, self.steps),
            **self._progress_extra(),
        )
        return summary


def _env_state(env: gym.Env) -> Any:
    """The physical state of a Gymnasium env mid-episode, where it can be read."""
    raw: Any = env.unwrapped
    if hasattr(raw, "data") and hasattr(raw, "model"):  # MuJoCo
        return ("mujoco", raw.data.qpos.copy(), raw.data.qvel.copy(), _elapsed(env))
    if hasattr(raw, "state"):
        return ("state", np.array(raw.state, dtype=np.float64), _elapsed(env))
    return None


def _elapsed(env: gym.Env) -> int | None:
    """Steps the ``TimeLimit`` wrapper has counted this episode (None without one)."""
    try:
        return int(env.get_wrapper_attr("_elapsed_steps") or 0)
    except AttributeError:
        return None


def _set_env_state(env: gym.Env, state: Any) -> None:
    if state is None:
        return
    raw: Any = env.unwrapped
    elapsed = state[-1]
    if state[0] == "mujoco":
        raw.set_state(state[1], state[2])
    elif callable(getattr(raw, "set_state", None)):  # mbplan's own envs
        raw.set_state(state[1])
    else:  # Gymnasium's classic-control envs keep a plain attribute
        raw.state = state[1].copy()
    if elapsed is not None:
        env.set_wrapper_attr("_elapsed_steps", elapsed)
