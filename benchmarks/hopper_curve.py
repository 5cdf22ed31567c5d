"""MBPO on Hopper-v5 against the paper's official curve, every seed in one figure.

The official curve is read off the MBPO authors' released results (as plotted in
``Xingyu-Lin/mbpo_pytorch``'s ``results/hopper.png``, +-150): ~575 at 20 000 env steps,
~1 700 at 50 000, ~3 300 at 100 000, ~3 375 at 120 000, drawn as a band through those
points. Each run is a run directory (its ``progress.csv``) or a CSV with ``env_steps``
and ``eval_return`` columns (``benchmarks/data/mbpo_hopper_paper_s*.csv``).

Run: ``python benchmarks/hopper_curve.py --run "seed 0=benchmarks/data/mbpo_hopper_paper_s0.csv"
--run "seed 1=benchmarks/data/mbpo_hopper_paper_s1.csv"
--run "seed 2=benchmarks/data/mbpo_hopper_paper_s2.csv" --out docs/gallery/mbpo_hopper_vs_paper.png``.
Prints each run's return at 20 000, 50 000 and 100 000 env steps (the evaluation at that
step) and the seeds' mean there.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: (env steps, return): the official curve read off its plot, +-150 (only these four points).
OFFICIAL = [(20_000, 575.0), (50_000, 1_700.0), (100_000, 3_300.0), (120_000, 3_375.0)]
BAND = 150.0
POINTS = (20_000, 50_000, 100_000)  # where the printed table reads every run


def read(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Evaluation steps and returns of a run directory or a CSV file."""
    f = path / "progress.csv" if path.is_dir() else path
    with f.open() as fh:
        rows = [r for r in csv.DictReader(line for line in fh if not line.startswith("#"))]
    rows = [r for r in rows if r.get("eval_return") not in (None, "")]
    return np.array([int(float(r["env_steps"])) for r in rows]), np.array(
        [float(r["eval_return"]) for r in rows]
    )


def at_step(curve: tuple[np.ndarray, np.ndarray], step: int) -> float | None:
    """The evaluation of ``curve`` (steps, returns) at exactly ``step`` (None: none there)."""
    steps, returns = curve
    hit = returns[steps == step]
    return float(hit[0]) if hit.size else None


def save_figure(fig: plt.Figure, ax: plt.Axes, out: Path) -> None:
    """Legend and grid on ``ax``, then ``fig`` written to ``out`` (its folder made)."""
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", required=True, metavar="LABEL=PATH", help="a run, repeatable")
    p.add_argument("--out", type=Path, default=Path("docs/gallery/mbpo_hopper_vs_paper.png"))
    args = p.parse_args()
    runs = {}
    for item in args.run:
        label, _, path = item.partition("=")
        if not path:
            p.error(f"--run takes LABEL=PATH, got {item!r}")
        runs[label] = read(Path(path))
    fig, ax = plt.subplots(figsize=(8, 4.5))
    xs, ys = np.array([s for s, _ in OFFICIAL]), np.array([r for _, r in OFFICIAL])
    ax.fill_between(xs, ys - BAND, ys + BAND, color="0.85", label="official MBPO (read off its plot, ±150)")
    ax.plot(xs, ys, color="0.4", lw=1)
    print("| run | " + " | ".join(f"{s // 1000}k" for s in POINTS) + " | last evaluation |")
    print("|---|" + "---:|" * (len(POINTS) + 1))
    at: dict[int, list[float]] = {s: [] for s in POINTS}
    for label, (steps, returns) in runs.items():
        ax.plot(steps, returns, lw=1.2, label=f"mbplan, {label}")
        cells = []
        for s in POINTS:
            v = at_step((steps, returns), s)
            cells.append("—" if v is None else f"{v:.0f}")
            if v is not None:
                at[s].append(v)
        print(f"| {label} | " + " | ".join(cells) + f" | {returns[-1]:.0f} at {steps[-1]} |")
    means = [f"{np.mean(v):.0f} ({len(v)})" if v else "—" for v in at.values()]
    print("| mean (seeds) | " + " | ".join(means) + " | |")
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return (5 deterministic episodes)")
    ax.set_title("MBPO on Hopper-v5: mbplan's seeds against the paper's curve")
    ax.set_xlim(0, 120_000)
    save_figure(fig, ax, args.out)


if __name__ == "__main__":
    main()
