"""The episode loop shared by ``mbplan plan`` and the agents' evaluations."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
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


@dataclass
class VectorEpisode:
    """One episode of :func:`play_vector`.

    Attributes:
        index: the episode's number ``i`` (it started from the reset with seed ``seed + i``).
        episode: the episode.
        plan_ms: the milliseconds of each of its steps' plan (one plan for every env).
        stats: each step's last planner iteration's statistics for this env (or None).
        wall_s: seconds from the loop's start to the episode's end.
        shares: each step's plan's proposal share for this env (None without proposals).
        frames: its env's render after every step, where :func:`play_vector` was asked
            to keep them (else None).
    """

    index: int
    episode: Episode
    plan_ms: list[float]
    stats: list[Any]
    wall_s: float
    shares: list[float | None]
    frames: list[np.ndarray] | None = None


def play_vector(
    make_env: Callable[[], gym.Env],
    mpc: Any,
    episodes: int,
    seed: int,
    num_envs: int,
    *,
    vector: str = "sync",
    quiet: bool = True,
    seed_of: Callable[[int], int] | None = None,
    states_of: Callable[[Any], Any] | None = None,
    frames_of: Callable[[int], bool] | None = None,
) -> Iterator[VectorEpisode]:
    """Episodes of a :class:`~mbplan.mpc.BatchMPC` over ``num_envs`` envs of Gymnasium's
    vector API, every env's state planned in one call per step.

    Episode ``i`` starts from the reset with seed ``seed + i`` in whichever env is free
    (an env whose episode ends takes the next one; autoreset is off, each reset seeded
    here), and the episodes come out in their order.

    Args:
        make_env: makes one env (its time limit ends the episodes).
        mpc: the controller, ``act(states (B, nx)) -> (B, nu)``, ``reset(systems)``.
        episodes: how many.
        seed: the first episode's reset seed.
        num_envs: ``B``.
        vector: ``"sync"`` (one process) or ``"async"`` (an env per process).
        quiet: no progress bar.
        seed_of: when given, the env that starts episode ``i`` has its controller's
            generators reseeded with ``seed_of(i)`` (``mpc.reseed``), so an episode is
            played the same whichever env plays it and however many there are.
        states_of: what the controller measures, ``states_of(vector_env) -> (B, nx)``; the
            observations when None (the simulator model plans from each env's physics state).
        frames_of: when given, the episodes ``i`` with ``frames_of(i)`` keep their env's
            ``render()`` after every step (sync envs made with ``render_mode="rgb_array"``).
    """
    from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv
    from tqdm import tqdm

    b = num_envs
    kind = AsyncVectorEnv if vector == "async" else SyncVectorEnv
    venv = kind([make_env] * b, autoreset_mode=AutoresetMode.DISABLED)
    try:
        running: list[int | None] = [None] * b  # the episode each env plays (None: idle)
        log: dict[int, dict[str, Any]] = {}
        done_eps: dict[int, VectorEpisode] = {}
        started, emitted = 0, 0
        obs = np.zeros((b, *(venv.single_observation_space.shape or ())), dtype=np.float32)
        bar = tqdm(total=episodes, desc=f"episodes, {b} at a time", leave=False, disable=quiet)
        t_start = time.perf_counter()
        stale = np.ones(b, dtype=bool)  # envs whose episode ended (or never began): to reset
        while emitted < episodes:
            if stale.any():  # a finished env takes the next episode, or idles (reset, unrecorded)
                seeds: list[int | None] = [None] * b
                for k in np.flatnonzero(stale).tolist():
                    if started < episodes:
                        seeds[k], running[k] = seed + started, started
                        keep = frames_of is not None and frames_of(started)
                        log[started] = {"obs": [], "actions": [], "rewards": [], "ms": [], "stats": [],
                                        "shares": [], "frames": [] if keep else None}  # fmt: skip
                        started += 1
                new, _ = venv.reset(seed=seeds, options={"reset_mask": stale.copy()})
                obs[stale] = new[stale]
                mpc.reset(np.flatnonzero(stale))
                for k in np.flatnonzero(stale).tolist():
                    ep = running[k]
                    if ep is not None:
                        log[ep]["obs"].append(obs[k].copy())
                        if seed_of is not None:
                            mpc.reseed(k, seed_of(ep))
                stale[:] = False
            action = mpc.act(obs if states_of is None else states_of(venv))
            nxt, reward, terminated, truncated, _ = venv.step(action)
            ms = mpc.plan_ms[-1]
            stale |= np.asarray(terminated) | np.asarray(truncated)
            for i in range(b):
                ep = running[i]
                if ep is None:
                    continue
                rec = log[ep]
                planned = mpc.last_result.states[i]
                stats = planned.iterations
                rec["actions"].append(np.asarray(action[i], dtype=np.float64))
                rec["rewards"].append(float(reward[i]))
                rec["obs"].append(nxt[i].copy())
                rec["ms"].append(ms)
                rec["stats"].append(stats[-1] if stats else None)
                rec["shares"].append(planned.proposal_share)
                if rec["frames"] is not None:
                    rec["frames"].append(venv.envs[i].render())  # type: ignore[union-attr]
                if terminated[i] or truncated[i]:
                    total = sum(rec["rewards"])  # in step order, as play_episode sums
                    episode = Episode(np.array(rec["obs"]), np.array(rec["rewards"]), bool(terminated[i]),
                                      total, np.array(rec["actions"]))  # fmt: skip
                    done_eps[ep] = VectorEpisode(
                        ep, episode, rec["ms"], rec["stats"], time.perf_counter() - t_start, rec["shares"],
                        rec["frames"],
                    )  # fmt: skip
                    del log[ep]
                    running[i] = None
                    bar.update(1)
            obs = np.asarray(nxt, dtype=np.float32).copy()
            while emitted in done_eps:  # in the episodes' order, as they finish
                yield done_eps.pop(emitted)
                emitted += 1
        bar.close()
    finally:
        venv.close()
