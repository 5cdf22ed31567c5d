"""The episode loop shared by ``mbplan plan`` and the agents' evaluations."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np


@dataclass
class Episode:
    """One played episode.

    Attributes:
        observations: ``(T + 1, obs_dim)`` the observations, the reset's first.
        rewards: ``(T,)`` the env's rewards.
        terminated: whether it ended by termination (not by the time limit).
        total: the return, summed in step order.
        actions: ``(T, act_dim)`` the actions sent to the env.
    """

    observations: np.ndarray
    rewards: np.ndarray
    terminated: bool
    total: float
    actions: np.ndarray


def play_episode(
    env: gym.Env,
    act: Callable[[Any], Any],
    seed: int,
    *,
    on_reset: Callable[[], None] | None = None,
    state: Callable[[gym.Env], Any] | None = None,
    on_step: Callable[[], None] | None = None,
    frames: list[np.ndarray] | None = None,
) -> Episode:
    """Play one episode of ``act`` from ``env.reset(seed=seed)``.

    Args:
        env: the env (its time limit ends the episode).
        act: the controller, ``act(measured) -> action``.
        seed: the reset's seed.
        on_reset: runs after the reset (e.g. to clear an MPC's warm start).
        state: what the controller measures, ``state(env)``; the observation when None
            (the simulator model plans from MuJoCo's full physics state instead).
        on_step: runs after every step (a progress bar).
        frames: when given, ``env.render()``'s frame after every step is appended
            (the env made with ``render_mode="rgb_array"``): ``T`` frames for ``T`` steps.
    """
    obs, _ = env.reset(seed=seed)
    if on_reset is not None:
        on_reset()
    observations, rewards, actions = [obs], [], []
    total, done, terminated = 0.0, False, False
    while not done:
        action = act(state(env) if state is not None else obs)
        actions.append(np.asarray(action, dtype=np.float64).reshape(-1))
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        rewards.append(float(reward))
        total += float(reward)
        done = terminated or truncated
        if frames is not None:
            frames.append(env.render())  # type: ignore[arg-type]
        if on_step is not None:
            on_step()
    return Episode(np.array(observations), np.array(rewards), bool(terminated), total, np.array(actions))


def episode_returns(
    env: gym.Env,
    act: Callable[[Any], Any],
    episodes: int,
    seed: int,
    on_reset: Callable[[], None] | None = None,
) -> list[float]:
    """Returns of ``episodes`` episodes of ``act(obs) -> action`` on ``env``.

    Episode ``i`` starts from ``env.reset(seed=seed + i)``, so two controllers given the
    same ``seed`` face the same starts; ``on_reset`` runs before each episode's first step.
    """
    return [play_episode(env, act, seed + i, on_reset=on_reset).total for i in range(episodes)]
