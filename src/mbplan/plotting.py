"""Plots of runs, drawn with matplotlib's non-interactive backend."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mbplan.tasks.base import Signal, signals_for  # noqa: E402

#: Per-step planner figures a trajectory plot draws, and their axis labels.
PLANNER_PANELS = {
    "plan_best_cost": "plan cost",
    "plan_ess": "MPPI effective samples",
    "plan_particle_std": "particles' cost std",
    "plan_proposal_share": "share from proposals",
}


def plot_episodes(
    observations: Sequence[np.ndarray],
    costs: Sequence[np.ndarray],
    path: str | Path,
    *,
    title: str,
    signals: Sequence[Signal] | None = None,
    planner: Sequence[dict[str, np.ndarray]] | None = None,
) -> Path:
    """Each episode's chosen signals, step costs and planner figures over time, a panel each.

    Episode 0 is drawn solid, later ones faint. Only the task's few signals are drawn
    (with units); every observation entry is in ``trajectory.csv``
    (:func:`write_trajectory`).

    Args:
        observations: per episode, ``(T + 1, nx)`` observations.
        costs: per episode, ``(T,)`` step costs.
        path: PNG to write.
        title: figure title.
        signals: what to draw (:func:`~mbplan.tasks.base.signals_for`); the first four
            entries when None.
        planner: per episode, per-step planner figures ``(T,)`` keyed as in
            :data:`PLANNER_PANELS` (``plan_mean_cost`` is drawn with the best cost);
            NaN where no plan was made.

    Returns:
        The written path.
    """
    nx = observations[0].shape[1]
    sigs = list(signals) if signals is not None else signals_for(None, nx)
    panels = [s.label for s in sigs] + ["step cost"]
    keys = [
        k for k in PLANNER_PANELS if planner and any(k in ep and np.isfinite(ep[k]).any() for ep in planner)
    ]
    panels += [PLANNER_PANELS[k] for k in keys]
    fig, axes = plt.subplots(
        len(panels), 1, figsize=(8, 1.55 * len(panels) + 0.9), sharex=True, squeeze=False
    )
    ax = axes[:, 0]
    color = "#1c7ed6"
    for ep, (obs, cost) in enumerate(zip(observations, costs, strict=True)):
        alpha, lw = (1.0, 1.4) if ep == 0 else (0.3, 1.0)
        for i, sig in enumerate(sigs):
            ax[i].plot(np.arange(len(obs)), sig.values(obs), color=color, alpha=alpha, lw=lw)
        steps = np.arange(1, len(cost) + 1)
        ax[len(sigs)].plot(steps, cost, color="k", alpha=alpha, lw=lw)
        if planner is not None:
            stats = planner[ep]
            for j, key in enumerate(keys):
                a = ax[len(sigs) + 1 + j]
                if key in stats:
                    a.plot(steps[: len(stats[key])], stats[key], color="#e8590c", alpha=alpha, lw=lw,
                           label="best" if ep == 0 and key == "plan_best_cost" else None)  # fmt: skip
                if key == "plan_best_cost" and "plan_mean_cost" in stats:
                    mean = stats["plan_mean_cost"]
                    a.plot(steps[: len(mean)], mean, color="#868e96", alpha=alpha, lw=lw,
                           label="mean of samples" if ep == 0 else None)  # fmt: skip
    for a, label in zip(ax, panels, strict=True):
        a.set_ylabel(label, fontsize=8, rotation=0, ha="right", va="center")
        a.grid(alpha=0.3)
        a.tick_params(labelsize=8)
    if keys and keys[0] == "plan_best_cost":
        plan_ax = ax[len(sigs) + 1]
        plan_ax.legend(loc="best", fontsize=7)
        best = np.concatenate([ep.get("plan_best_cost", np.array([np.nan])) for ep in planner or []])
        if np.nanmin(best) > 0:
            plan_ax.set_yscale("log")
    ax[-1].set_xlabel("step")
    more = f"; all {nx} observation entries in trajectory.csv" if len(sigs) < nx else ""
    episodes = len(observations)
    note = f"{episodes} episode{'s' if episodes > 1 else ''} (the first solid){more}"
    fig.suptitle(f"{title}\n{note}", fontsize=10)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def write_trajectory(
    path: str | Path,
    observations: Sequence[np.ndarray],
    actions: Sequence[np.ndarray],
    rewards: Sequence[np.ndarray],
    *,
    obs_labels: Sequence[str] | None = None,
    planner: Sequence[dict[str, np.ndarray]] | None = None,
) -> Path:
    """Every observation, action and reward of each episode as ``trajectory.csv``.

    One row per step ``t = 0 .. T`` and episode: the observation at ``t``, the action
    taken from it, the reward it earned and the planner's figures of the plan made at
    ``t`` (empty where none was made); the last row of an episode holds its final
    observation and no action.

    Args:
        path: the CSV to write.
        observations: per episode ``(T + 1, nx)``.
        actions: per episode ``(T, nu)``.
        rewards: per episode ``(T,)``.
        obs_labels: the ``nx`` column names (``obs[i]`` when None).
        planner: per episode, per-step figures ``(T,)`` by name.

    Returns:
        The written path.
    """
    import csv

    nx = observations[0].shape[1]
    nu = actions[0].shape[1] if actions[0].ndim == 2 and actions[0].size else 0
    names = (
        list(obs_labels)
        if obs_labels is not None and len(obs_labels) == nx
        else [f"obs[{i}]" for i in range(nx)]
    )
    keys = sorted({k for ep in planner or [] for k in ep})
    out = Path(path)
    with out.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "step", *names, *[f"action[{i}]" for i in range(nu)], "reward", *keys])
        for ep, (obs, act, rew) in enumerate(zip(observations, actions, rewards, strict=True)):
            stats = planner[ep] if planner is not None else {}
            for t in range(len(obs)):
                row: list[object] = [ep, t, *(repr(float(v)) for v in obs[t])]
                if t < len(rew):
                    row += [repr(float(v)) for v in act[t]] + [repr(float(rew[t]))]
                    row += ["" if k not in stats or not np.isfinite(stats[k][t]) else repr(float(stats[k][t]))
                            for k in keys]  # fmt: skip
                else:
                    row += [""] * (nu + 1 + len(keys))
                w.writerow(row)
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
