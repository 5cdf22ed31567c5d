"""The lecture's five widgets, redrawn with the library's real planners and models.

Each function writes its pictures into ``out`` and returns a :class:`Demo` with the
paths and a one-paragraph explanation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.patches import Ellipse, Rectangle  # noqa: E402

from mbplan.demos.compute import (  # noqa: E402
    CEM_GOAL,
    MPPI_OPTIMUM,
    OBSTACLE_START,
    cart_episode,
    cem_iterations,
    ensemble_choice,
    ensemble_fit,
    mppi_samples,
    mppi_vote,
    obstacle_refits,
)
from mbplan.tasks.cart1d import Cart1DTask  # noqa: E402
from mbplan.tasks.point_obstacle import PointObstacleTask  # noqa: E402

FAINT, ELITE, MEAN, TRUTH = "#8fa3b8", "#e8590c", "#c2255c", "#2b8a3e"


@dataclass
class Demo:
    """What a demo produced."""

    name: str
    paths: list[Path] = field(default_factory=list)
    explanation: str = ""


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- obstacle
def _draw_world(ax: plt.Axes, task: PointObstacleTask) -> None:
    ax.add_patch(
        Rectangle(
            (-task.WALL_HALF_WIDTH, -task.WALL_HALF_HEIGHT),
            2 * task.WALL_HALF_WIDTH,
            2 * task.WALL_HALF_HEIGHT,
            color="#495057",
            label="wall",
        )
    )
    ax.plot(*OBSTACLE_START, "o", color="k", ms=7, label="start")
    ax.plot(*task.GOAL, "*", color=TRUTH, ms=14, label="goal")
    ax.set_xlim(-1.4, 1.4)
    ax.set_ylim(-1.4, 1.4)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _draw_refit(ax: plt.Axes, task: PointObstacleTask, xy: np.ndarray, elite: np.ndarray) -> None:
    """The world, every other sampled path ``xy (N, H + 1, 2)`` faint, the elites bright."""
    _draw_world(ax, task)
    for k in range(0, xy.shape[0], 2):
        ax.plot(xy[k, :, 0], xy[k, :, 1], color=FAINT, lw=0.5, alpha=0.35)
    for k in elite:
        ax.plot(xy[k, :, 0], xy[k, :, 1], color=ELITE, lw=1.2, alpha=0.9)


def obstacle(out: Path, seed: int = 0, iterations: int = 6) -> Demo:
    """CEM reaching a goal past a wall: sampled trajectories, elites, refits."""
    task = PointObstacleTask()
    refits = obstacle_refits(500, 25, iterations, 30, seed=seed)
    paths_per_iter = [(r.paths, r.elites, r.costs) for r in refits]
    cols = 3
    rows = -(-iterations // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows))
    for i, ax in enumerate(np.atleast_1d(axes).flat):
        if i >= iterations:
            ax.axis("off")
            continue
        xy, elite, costs = paths_per_iter[i]
        _draw_refit(ax, task, xy, elite)
        ax.plot([], [], color=FAINT, label="sampled")
        ax.plot([], [], color=ELITE, label=f"{len(elite)} elites")
        ax.set_title(f"refit {i + 1}: best cost {costs.min():.1f}")
        if i == 0:
            ax.legend(loc="upper left", fontsize="small")
    fig.suptitle("CEM plans past a wall: the cloud starts fat and ends as a ribbon")
    png = _save(fig, out / "obstacle.png")

    fig, ax = plt.subplots(figsize=(5, 5))

    def frame(i: int) -> None:
        ax.clear()
        xy, elite, costs = paths_per_iter[i]
        _draw_refit(ax, task, xy, elite)
        ax.set_title(f"refit {i + 1} of {iterations}: best cost {costs.min():.1f}")

    anim = FuncAnimation(fig, frame, frames=iterations)
    gif = out / "obstacle.gif"
    anim.save(gif, writer=PillowWriter(fps=1))
    plt.close(fig)
    return Demo(
        "obstacle",
        [png, gif],
        "A 2-D point must reach the star past the wall. CEM samples 500 action sequences "
        "(faint), rolls each through the model, keeps the 25 cheapest (orange) and refits its "
        "Gaussian to them. The first cloud is wide and most of it hits the wall; after a few "
        "refits it is a tight ribbon around the wall's end. Nobody wrote 'go around': "
        "sampling, scoring and concentrating found it.",
    )


# --------------------------------------------------------------- mpc-vs-open-loop
def mpc_vs_open_loop(out: Path, seed: int = 0, push: float = 0.5) -> Demo:
    """Cart1D under random pushes: open loop drifts, MPC re-aims."""
    pushes = sorted({0.0, 0.5, 1.0, 2.0, float(push)})
    seeds = [seed + k for k in range(4)]
    final_err: dict[str, list[float]] = {"open loop": [], "MPC": []}
    traces: dict[str, np.ndarray] = {}
    for p in pushes:
        for mode in ("open loop", "MPC"):
            errs = []
            for s in seeds:
                xs = cart_episode(p, open_loop=mode == "open loop", seed=s)
                errs.append(abs(xs[-1] - Cart1DTask().target))
                if p == push and s == seed:
                    traces[mode] = xs
            final_err[mode].append(float(np.mean(errs)))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    t = np.arange(len(traces["MPC"])) * 0.1
    ax1.axhline(1.0, color=TRUTH, ls="--", label="target")
    ax1.plot(t, traces["open loop"], color=FAINT, lw=2, label="open loop (plans once)")
    ax1.plot(t, traces["MPC"], color=ELITE, lw=2, label="MPC (replans every step)")
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel("cart position x (m)")
    ax1.set_title(f"one episode, push std {push:g} N")
    ax1.legend()
    width = 0.38
    idx = np.arange(len(pushes))
    ax2.bar(idx - width / 2, final_err["open loop"], width, color=FAINT, label="open loop")
    ax2.bar(idx + width / 2, final_err["MPC"], width, color=ELITE, label="MPC")
    ax2.set_xticks(idx, [f"{p:g}" for p in pushes])
    ax2.set_xlabel("push std (N)")
    ax2.set_ylabel(f"final |x - target| (m), mean of {len(seeds)} seeds")
    ax2.set_title("final error against disturbance")
    ax2.legend()
    fig.suptitle("Planning once versus replanning from every measured state")
    png = _save(fig, out / "mpc_vs_open_loop.png")
    return Demo(
        "mpc-vs-open-loop",
        [png],
        "A cart must stop at x = 1 while random pushes it does not know about shove it. The "
        "open-loop controller plans 50 steps once and plays them blindly, so every push adds "
        "to its drift. MPC plans from the state it just measured, executes one action and "
        "replans, so it re-aims after each push. Without pushes the two agree; as the pushes "
        "grow, open loop's final error grows while MPC's stays small.",
    )


# ------------------------------------------------------------------------------ cem
def cem_elite_fractions(out: Path, seed: int = 0, iterations: int = 5) -> Demo:
    """CEM on a 2-D aim point for elite fractions 0.05, 0.1 and 0.5."""
    fractions = (0.05, 0.1, 0.5)
    fig, axes = plt.subplots(len(fractions), iterations, figsize=(3.2 * iterations, 3.3 * len(fractions)))
    for r, frac in enumerate(fractions):
        steps = cem_iterations(frac, 100, iterations, seed=seed)
        for c in range(iterations):
            ax, it = axes[r, c], steps[c]
            samples, elite = it.samples, it.elites
            ax.plot(*CEM_GOAL, "*", color=TRUTH, ms=16, label="goal", zorder=1)
            ax.scatter(samples[:, 0], samples[:, 1], s=10, color=FAINT, label="samples", zorder=2)
            ax.scatter(samples[elite, 0], samples[elite, 1], s=18, color=ELITE, label="elites", zorder=3)
            ax.add_patch(Ellipse(tuple(it.mean), 4 * it.std[0], 4 * it.std[1], fill=False,
                                 color=MEAN, lw=1.5, label="N(mu, Sigma), 2 sigma", zorder=4))  # fmt: skip
            ax.set_xlim(-2.5, 4)
            ax.set_ylim(-2.5, 4)
            ax.set_aspect("equal")
            ax.set_title(f"fraction {frac:g} (K={len(elite)}), iteration {c + 1}", fontsize="small")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4)
    fig.suptitle("Elite fraction: 0.05 tightens fast (and can collapse), 0.5 barely tightens")
    png = _save(fig, out / "cem_elite_fractions.png")
    return Demo(
        "cem",
        [png],
        "Each candidate is a 2-D aim point; cost is its squared distance to the star. Each row "
        "runs CEM with one elite fraction: grey samples from the current Gaussian (the red "
        "ellipse), orange elites, and the next ellipse fit to those elites. Keeping 5% of the "
        "samples shrinks the cloud fast but trusts very few points; keeping half averages in "
        "mediocre plans and the cloud barely tightens. That is CEM's one real knob.",
    )


# ------------------------------------------------------------------ mppi-temperature
def mppi_temperature(out: Path, seed: int = 0) -> Demo:
    """MPPI's weights exp(-C/lambda) over sampled controls, for several temperatures."""

    u, costs = mppi_samples(40, seed=seed)
    temperatures = (0.1, 1.0, 10.0, 100.0)
    grid = np.linspace(-6, 6, 200)
    fig, axes = plt.subplots(1, len(temperatures), figsize=(4.2 * len(temperatures), 4), sharey=True)
    for ax, lam in zip(axes, temperatures, strict=True):
        vote = mppi_vote(u, costs, lam)
        weighted = vote.weighted_mean
        shade = vote.weights / vote.weights.max()
        ax.bar(vote.controls, 0.03 + shade, width=0.12, color=plt.cm.Oranges(0.2 + 0.8 * shade))
        ax.plot(grid, (grid - MPPI_OPTIMUM) ** 2 / 40.0, color="#1098ad", label="cost C(u) / 40")
        ax.axvline(weighted, color=MEAN, lw=2.5, label=f"weighted mean {weighted:.2f}")
        ax.axvline(vote.plain_mean, color="k", ls=":", lw=2, label=f"plain mean {vote.plain_mean:.2f}")
        ax.axvline(3.0, color=TRUTH, ls="--", label="optimum u = 3")
        ax.set_title(f"lambda = {lam:g}, ESS {vote.ess:.1f} of {len(u)}")
        ax.set_xlabel("control u")
        ax.set_ylim(0, 1.6)
        ax.legend(loc="upper left", fontsize="x-small")
    axes[0].set_ylabel("sampled controls: weight / max weight")
    fig.suptitle(
        "MPPI: low temperature trusts the cheapest sample, high temperature averages everything", y=1.04
    )
    png = _save(fig, out / "mppi_temperature.png")
    return Demo(
        "mppi-temperature",
        [png],
        "Forty controls are drawn around 0 (std 2) while the optimum is at u = 3. Each bar is "
        "shaded by its MPPI weight exp(-(C - min C)/lambda), normalised. At low lambda almost "
        "all the weight sits on the cheapest few samples and the weighted mean lands near the "
        "optimum; as lambda grows the weights flatten and the weighted mean slides to the plain "
        "average of the samples, near 0. The effective sample size shows how many samples "
        "really vote.",
    )


# ------------------------------------------------------------------------- ensemble
def ensemble_exploitation(out: Path, seed: int = 0) -> Demo:
    """One confident model against an ensemble that fans out in the data desert."""
    beta = 6.0
    fit = ensemble_fit(0.0, members=5, seed=seed)
    choice = ensemble_choice(fit, beta)
    grid, x, y = fit.grid, fit.x, fit.y
    e_mean, e_std = choice.mean, choice.std
    pick_single, pick_ens = choice.pick_single, choice.pick_penalised
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), sharey=True)
    for ax, title in zip(axes, ("a single network", "an ensemble of five"), strict=True):
        ax.axvspan(0, 4, color="#fff3bf", label="data desert")
        ax.plot(grid, np.sin(grid), "--", color=TRUTH, label="true function")
        ax.scatter(x, y, s=10, color="k", label="training data")
        ax.set_title(f"{title}")
        ax.set_xlabel("action x")
    axes[0].plot(grid, fit.single, color=ELITE, lw=2, label="model's prediction")
    axes[0].axvline(pick_single, color=MEAN, lw=2, label=f"planner's best x = {pick_single:.2f}")
    for member in fit.members:
        axes[1].plot(grid, member, color=FAINT, lw=0.8)
    axes[1].plot([], [], color=FAINT, lw=0.8, label="members")
    axes[1].fill_between(grid, e_mean - 2 * e_std, e_mean + 2 * e_std,
                         color=ELITE, alpha=0.25, label="mean +/- 2 std (epistemic)")  # fmt: skip
    axes[1].plot(grid, e_mean, color=ELITE, lw=2, label="ensemble mean")
    axes[1].axvline(pick_ens, color=MEAN, lw=2, label=f"best of mean - {beta:g} std: x = {pick_ens:.2f}")
    axes[0].set_ylabel("predicted outcome (higher is better)")
    for ax in axes:
        ax.legend(loc="lower right", fontsize="x-small")
        ax.set_ylim(-2.5, 2.5)
    fig.suptitle("A planner exploits a confident model in the data desert; disagreement warns it off")
    png = _save(fig, out / "ensemble.png")
    return Demo(
        "ensemble",
        [png],
        "Training data cover x in [-3, 0] of the dashed function. A planner wants the x with the "
        "highest predicted outcome. The single network draws one confident curve everywhere, and "
        "its best point lies in the data desert, where its claim is wrong. The five ensemble "
        "members agree near the data and fan out past it; scoring each x by the mean minus six "
        "times the members' spread keeps the planner's choice where the data are.",
    )
