"""Pictures of the three labs."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from mbplan.demos.labs import (  # noqa: E402
    SHOOTING_NOISE,
    disagreement_ensemble,
    lab_cem_pencil,
    lab_ensemble_disagreement,
    lab_random_shooting,
)
from mbplan.demos.widgets import ELITE, FAINT, MEAN, TRUTH, Demo, _save  # noqa: E402


def shooting_lab(out: Path, seed: int = 0) -> Demo:
    """Best-of-N against guess-once, as N grows."""
    res = lab_random_shooting(seed=seed)
    ns = sorted(res)
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    ax.plot(ns, [res[n]["guess"] for n in ns], "o-", color=FAINT, lw=2, label="guess once")
    ax.plot(
        ns, [res[n]["shooting"] for n in ns], "o-", color=ELITE, lw=2, label="random shooting (best of N)"
    )
    ax.axhline(SHOOTING_NOISE**2, color=TRUTH, ls="--", label="noise floor (irreducible)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("N, rollouts per decision")
    ax.set_ylabel("mean realised cost (x' - target)^2")
    ax.set_title("Lab: selecting the best of N rollouts")
    ax.legend()
    png = _save(fig, out / "lab_random_shooting.png")
    return Demo(
        "lab-shooting",
        [png],
        "A noisy 1-D system must land on a target. Guessing once scores the same whatever N is. "
        "Random shooting rolls N random actions through the system and keeps the one that "
        "landed best, one argmin, and its cost falls quickly with N until it meets the noise "
        "floor that no amount of planning removes.",
    )


def pencil_lab(out: Path, seed: int = 0) -> Demo:
    """One CEM refit by hand: mu 0 -> 2.5, sigma^2 4 -> 2/3."""
    del seed
    r = lab_cem_pencil()
    u = np.linspace(-4, 7, 400)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(u, (u - 3) ** 2 / 16, color="#1098ad", label="cost C(u) = (u - 3)^2, scaled")

    def pdf(mean: float, var: float) -> np.ndarray:
        return np.exp(-((u - mean) ** 2) / (2 * var)) / np.sqrt(2 * np.pi * var)

    ax.plot(u, pdf(r.mean_before, r.var_before), color=FAINT, lw=2, label="before: N(0, 4)")
    ax.plot(u, pdf(r.mean_after, r.var_after), color=MEAN, lw=2,
            label=f"after: N({r.mean_after:g}, {r.var_after:.3f})")  # fmt: skip
    ax.scatter(r.samples.numpy(), np.zeros(6), s=60, color=FAINT, zorder=3, label="6 samples")
    ax.scatter(r.elites.numpy(), np.zeros(3), s=90, color=ELITE, zorder=4, label="3 elites")
    for s, c in zip(r.samples.numpy(), r.costs.numpy(), strict=True):
        ax.annotate(f"C={c:g}", (s, 0.02), ha="center", fontsize="x-small")
    ax.axvline(3.0, color=TRUTH, ls="--", label="optimum u = 3")
    ax.set_xlabel("u")
    ax.set_ylim(-0.05, 0.65)
    ax.set_title("Lab: one CEM refit by hand")
    ax.legend(fontsize="small")
    png = _save(fig, out / "lab_cem_pencil.png")
    return Demo(
        "lab-cem-pencil",
        [png],
        f"Six samples from N(0, 4) scored on (u - 3)^2; the three cheapest (2.5, 3.5, 1.5) are "
        f"the elites. Their mean is {r.mean_after:g} and their population variance "
        f"{r.var_after:.4f} (= 2/3): the mean moved toward the optimum and the variance shrank "
        "from 4, in one refit.",
    )


def disagreement_lab(out: Path, seed: int = 0) -> Demo:
    """Linear ensemble disagreement as the query leaves the data."""
    dist = lab_ensemble_disagreement(seed=seed)
    x, y, ens = disagreement_ensemble(5, 2.0, seed)
    grid = torch.linspace(-1, 10, 200, dtype=torch.float64).unsqueeze(1)
    mean, _ = ens.predict(grid)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    ax1.axvspan(2, 10, color="#fff3bf", label="no data")
    ax1.scatter(x[:, 0], y[:, 0], s=12, color="k", label="data on [0, 2]")
    for m in range(ens.num_members):
        ax1.plot(grid[:, 0], mean[m, :, 0], color=ELITE if m == 0 else FAINT, lw=1.5,
                 label="linear members (bootstraps)" if m == 1 else None)  # fmt: skip
    ax1.set_xlabel("x")
    ax1.set_ylabel("prediction")
    ax1.set_title("five least-squares lines on bootstraps")
    ax1.legend(fontsize="small")
    ds = sorted(dist)
    ax2.plot(
        [2 + d for d in ds], [dist[d] for d in ds], "o-", color=MEAN, lw=2, label="variance of the members"
    )
    ax2.set_yscale("log")
    ax2.set_xlabel("query x (data end at x = 2)")
    ax2.set_ylabel("disagreement (epistemic variance)")
    ax2.set_title(
        f"disagreement grows {dist[ds[-1]] / dist[ds[0]]:.0f}x from the data's edge to x = {2 + ds[-1]:g}"
    )
    ax2.legend()
    png = _save(fig, out / "lab_disagreement.png")
    return Demo(
        "lab-disagreement",
        [png],
        "Five lines fit to bootstraps of the same 40 points agree where the points are and "
        "diverge past them: their variance, the ensemble's epistemic uncertainty, grows with "
        "the distance from the data. That growing disagreement is the signal that stops a "
        "planner from trusting the model where it has never been.",
    )
