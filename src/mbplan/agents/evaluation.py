"""Evaluation episodes shared by the agents: a controller's returns on fixed starts."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym


def episode_returns(
    env: gym.Env,
    act: Callable[[Any], Any],
    episodes: int,
    seed: int,
    on_reset: Callable[[], None] | None = None,
) -> list[float]:
    """Returns of ``episodes`` episodes of ``act(obs) -> action`` on ``env``.

    Episode ``i`` starts from ``env.reset(seed=seed + i)``, so two controllers given the
    same ``seed`` face the same starts; ``on_reset`` runs before each episode (e.g. to
    clear an MPC's warm start).
    """
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        if on_reset is not None:
            on_reset()
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns
