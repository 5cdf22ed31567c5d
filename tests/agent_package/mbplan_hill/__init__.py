"""An agent from outside mbplan: hill climbing on a linear policy, added by an entry point.

The package's ``entry_points.txt`` (what ``[project.entry-points."mbplan.agents"]`` in a
``pyproject.toml`` installs) names :class:`HillClimb` in the ``mbplan.agents`` group, so
``mbplan train hill``, ``mbplan sweep -- train hill ...``, ``mbplan eval`` and
``load_trained`` find it. The agent writes only its own steps; the run loop gives it the
run folder, resume, signals, checkpoints, ``progress.csv`` and ``summary.json``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from mbplan.agents import RunLoop
from mbplan.agents.evaluation import Episode, play_episode
from mbplan.settings import check_settings, setting


@dataclass
class HillConfig:
    """Settings of a hill-climbing run.

    Attributes:
        env: a Gymnasium id with Box spaces.
        episodes: episodes in all, one perturbed policy each.
        seed: seeds the perturbations and the env's starts.
        noise: std of the perturbation of the best weights so far.
        max_steps: steps per episode.
    """

    env: str = setting("Pendulum-v1", task=False)
    episodes: int = setting(6, low=1)
    seed: int = setting(0, task=False)
    noise: float = setting(0.5, low=0.0, low_open=True)
    max_steps: int = setting(40, low=1)

    def __post_init__(self) -> None:
        check_settings(self)


class HillClimb(RunLoop):
    """Keep the best linear policy ``u = W [obs, 1]`` of random perturbations."""

    name = "hill"
    config_class = HillConfig
    help = "hill climbing on a linear policy (a package's agent)"
    FREE_SETTINGS = ("episodes",)

    def __init__(self, config: HillConfig, out: str | Path, quiet: bool = False, task: Any = None) -> None:
        super().__init__(config, out, quiet)
        self.env = gym.make(config.env, max_episode_steps=config.max_steps)
        space = self.env.action_space
        n, m = self.env.observation_space.shape[0], space.shape[0]
        self.low, self.high = space.low, space.high
        self.rng = np.random.default_rng(config.seed)
        self.best = np.zeros((m, n + 1))
        self.best_return = -math.inf
        self.returns: list[float] = []

    def _policy(self, weights: np.ndarray) -> Any:
        return lambda obs: np.clip(weights @ np.append(obs, 1.0), self.low, self.high).astype(np.float32)

    def finished(self) -> bool:
        return len(self.returns) >= self.config.episodes

    def step(self) -> None:
        trial = self.best + self.config.noise * self.rng.standard_normal(self.best.shape)
        ep = play_episode(self.env, self._policy(trial), self.config.seed + len(self.returns))
        if ep.total > self.best_return:
            self.best, self.best_return = trial, ep.total
        self.returns.append(ep.total)
        row = dict(episode=len(self.returns) - 1, episode_return=ep.total, best_return=self.best_return)
        self.log(row, line=f"episode {row['episode']}: return {ep.total:.1f}, best {self.best_return:.1f}")

    def checkpoint_state(self, folder: Path) -> dict[str, Any]:
        return dict(best=self.best, best_return=self.best_return, returns=self.returns,
                    rng=self.rng.bit_generator.state)  # fmt: skip

    def restore_checkpoint(self, state: dict[str, Any], files: Any) -> None:
        self.best, self.best_return = state["best"], float(state["best_return"])
        self.returns = list(state["returns"])
        self.rng.bit_generator.state = state["rng"]

    def progress_rows(self) -> int:
        return len(self.returns)

    def progress_text(self) -> str:
        return f"{len(self.returns)} episodes"

    def play_episodes(self, episodes: int, seed: int | None = None) -> Iterator[Episode]:
        start = 10_000 if seed is None else seed
        return (play_episode(self.env, self._policy(self.best), start + i) for i in range(episodes))

    def summary(self) -> dict[str, Any]:
        return dict(final_return=self.returns[-1], best_return=self.best_return, episode_returns=self.returns)
