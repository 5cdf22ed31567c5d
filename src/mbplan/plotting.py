"""Plots of runs, drawn with matplotlib's non-interactive backend."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_episodes(
    observations: Sequence[np.ndarray],
    costs: Sequence[np.ndarray],
    path: str | Path,
    *,
    title: str,
    obs_labels: Sequence[str] | None = None,
) -> Path:
    """Plot each episode's observations and step costs over time.

    Args:
        observations: per episode, ``(T + 1, nx)`` observations.
        costs: per episode, ``(T,)`` step costs.
        path: PNG to write.
        title: figure title.
        obs_labels: names of the ``nx`` observation dimensions.

    Returns:
        The written path.
    """
    nx = observations[0].shape[1]
    labels = list(obs_labels) if obs_labels is not None else [f"obs[{i}]" for i in range(nx)]
    fig, (ax_obs, ax_cost) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ep, (obs, cost) in enumerate(zip(observations, costs, strict=True)):
        alpha = 1.0 if ep == 0 else 0.35
        for d in range(nx):
            ax_obs.plot(
                obs[:, d],
                color=colors[d % len(colors)],
                alpha=alpha,
                label=labels[d] if ep == 0 else None,
            )
        ax_cost.plot(np.arange(1, len(cost) + 1), cost, color="k", alpha=alpha, label=f"episode {ep}")
    ax_obs.set_ylabel("observation")
    ax_obs.legend(loc="best", fontsize="small")
    ax_obs.set_title(title)
    ax_cost.set_ylabel("step cost")
    ax_cost.set_xlabel("step")
    if len(costs) <= 6:
        ax_cost.legend(loc="best", fontsize="small")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_learning_curve(
    returns: Sequence[float], path: str | Path, *, title: str, seed_episodes: int = 0
) -> Path:
    """Episode return against episode, random seed episodes marked.

    Args:
        returns: one return per episode.
        path: PNG to write.
        title: figure title.
        seed_episodes: how many leading episodes used random actions.
    """
    fig, ax = plt.subplots(figsize=(7, 4))
    eps = np.arange(len(returns))
    ax.plot(eps, returns, "o-", color="#e8590c", label="episode return")
    if seed_episodes:
        ax.axvspan(-0.5, seed_episodes - 0.5, color="#dee2e6", label="random seed episodes")
    ax.set_xlabel("episode")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.legend(loc="best")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_prediction(
    means: np.ndarray,
    covs: np.ndarray,
    costs: np.ndarray,
    cost_vars: np.ndarray,
    real_states: np.ndarray,
    real_costs: np.ndarray,
    path: str | Path,
    *,
    dt: float,
    title: str,
    state_labels: Sequence[str] | None = None,
) -> Path:
    """PILCO's picture of a trial: predicted mean ± 2σ of each state and the cost, with the real run.

    Args:
        means: ``(H + 1, d)`` predicted state means.
        covs: ``(H + 1, d, d)`` predicted covariances.
        costs: ``(H,)`` predicted expected costs of ``x_1 .. x_H``.
        cost_vars: ``(H,)`` their variances.
        real_states: ``(T + 1, d)`` the real trajectory (``T <= H``).
        real_costs: ``(T,)`` its step costs.
        path: PNG to write.
        dt: seconds per step.
        title: figure title.
        state_labels: names of the ``d`` state dimensions.

    Returns:
        The written path.
    """
    d = means.shape[1]
    labels = list(state_labels) if state_labels is not None else [f"x[{i}]" for i in range(d)]
    fig, axes = plt.subplots(d + 1, 1, figsize=(8, 1.8 * (d + 1)), sharex=True)
    t = np.arange(means.shape[0]) * dt
    tr = np.arange(real_states.shape[0]) * dt
    for i in range(d):
        ax = axes[i]
        sd = np.sqrt(np.clip(covs[:, i, i], 0, None))
        ax.fill_between(t, means[:, i] - 2 * sd, means[:, i] + 2 * sd, alpha=0.25, label="predicted ± 2σ")
        ax.plot(t, means[:, i], lw=1.5, label="predicted mean")
        ax.plot(tr, real_states[:, i], "k.-", ms=3, lw=1, label="real")
        ax.set_ylabel(labels[i])
    axes[0].legend(loc="best", fontsize=7)
    ax = axes[-1]
    tc = t[1:]
    sd = np.sqrt(np.clip(cost_vars, 0, None))
    ax.fill_between(tc, costs - 2 * sd, costs + 2 * sd, alpha=0.25)
    ax.plot(tc, costs, lw=1.5)
    ax.plot(tr[1:], real_costs, "k.-", ms=3, lw=1)
    ax.set_ylabel("cost")
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("time (s)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def plot_eval_curve(
    curves: dict[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path,
    *,
    title: str,
) -> Path:
    """Evaluation return against env steps, one line per named curve.

    Args:
        curves: name -> (env steps, returns).
        path: PNG to write.
        title: figure title.

    Returns:
        The written path.
    """
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, (steps, returns) in curves.items():
        ax.plot(steps, returns, "o-", ms=3, label=name)
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
