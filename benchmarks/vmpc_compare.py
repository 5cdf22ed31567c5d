"""Value-guided MPC against MBPO and SAC at the same env steps, seed by seed (issue 21).

Each ``--run`` is ``METHOD:SEED=PATH``: a run directory (its ``progress.csv``) or a CSV
with ``env_steps`` and ``eval_return`` columns (``benchmarks/data/mbpo_hopper_paper_s0.csv``
for the MBPO seed whose folder was lost). The first method named is the one compared;
at each of its evaluation steps the table prints every method's evaluation at that same
step (``—`` where it has none there), and the mean of its evaluations over the
``--window`` env steps ending there (evaluations are single episodes for vmpc and five
for MBPO, so one evaluation swings by thousands on Hopper: the window's mean is the
steadier figure). The last lines give, at ``--at`` steps, each method's window mean per
seed, the seeds' mean, and the first method's ratio to each other on the seeds both have.

Run: ``python benchmarks/vmpc_compare.py --run "vmpc:0=runs/vmpc_ens_td_s0"
--run "MBPO:0=benchmarks/data/mbpo_hopper_paper_s0.csv" --at 25000 50000
--out docs/gallery/vmpc_hopper_vs_mbpo.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hopper_curve import at_step, read, save_figure  # noqa: E402

Curve = tuple[np.ndarray, np.ndarray]


def window_mean(curve: Curve, step: int, window: int) -> float | None:
    """Mean of the evaluations at env steps in ``(step - window, step]`` (None: none there)."""
    steps, returns = curve
    sel = (steps > step - window) & (steps <= step)
    return float(returns[sel].mean()) if sel.any() else None


def _cell(v: float | None) -> str:
    return "—" if v is None else f"{v:.0f}"


def parse_runs(items: list[str]) -> dict[str, dict[str, Curve]]:
    """``METHOD:SEED=PATH`` items to ``{method: {seed: curve}}``, methods in the order given."""
    runs: dict[str, dict[str, Curve]] = {}
    for item in items:
        key, _, path = item.partition("=")
        method, _, seed = key.partition(":")
        if not path or not method or not seed:
            raise SystemExit(f"error: --run takes METHOD:SEED=PATH, got {item!r}")
        if not Path(path).exists():
            raise SystemExit(f"error: --run {key}: no such run {path!r}")
        runs.setdefault(method, {})[seed] = read(Path(path))
    return runs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", required=True, metavar="METHOD:SEED=PATH", help="repeatable")
    p.add_argument("--window", type=int, default=5000, help="env steps averaged up to each step")
    p.add_argument("--at", type=int, nargs="*", default=[50_000], help="the steps summarised")
    p.add_argument("--title", default="Hopper-v5: value-guided MPC against MBPO and SAC")
    p.add_argument("--out", type=Path, default=None, help="a PNG of every curve")
    args = p.parse_args()
    runs = parse_runs(args.run)
    methods = list(runs)
    first = methods[0]
    for seed, curve in runs[first].items():
        print(f"\nseed {seed}: evaluation at the step (mean over the {args.window} steps up to it)\n")
        print("| env steps | " + " | ".join(methods) + " |")
        print("|---:|" + "---:|" * len(methods))
        for step in curve[0]:
            cells = []
            for m in methods:
                c = runs[m].get(seed)
                if c is None:
                    cells.append("")
                    continue
                here, win = at_step(c, int(step)), window_mean(c, int(step), args.window)
                cells.append(f"{_cell(here)} ({_cell(win)})")
            print(f"| {int(step)} | " + " | ".join(cells) + " |")
    for step in args.at:
        print(f"\nat {step} env steps, mean of the evaluations over the {args.window} steps up to it:\n")
        print("| method | " + " | ".join(f"seed {s}" for s in runs[first]) + " | seeds' mean |")
        print("|---|" + "---:|" * (len(runs[first]) + 1))
        means: dict[str, dict[str, float]] = {}
        for m in methods:
            means[m] = {}
            for s in runs[first]:
                c = runs[m].get(s)
                v = None if c is None else window_mean(c, step, args.window)
                if v is not None and c is not None and c[0].max() >= step:
                    means[m][s] = v
            row = [_cell(means[m].get(s)) for s in runs[first]]
            mean = f"{np.mean(list(means[m].values())):.0f} ({len(means[m])})" if means[m] else "—"
            print(f"| {m} | " + " | ".join(row) + f" | {mean} |")
        for m in methods[1:]:
            both = [s for s in means[first] if s in means[m]]
            if both:
                a = np.mean([means[first][s] for s in both])
                b = np.mean([means[m][s] for s in both])
                print(f"\n{first} / {m} on seeds {', '.join(both)}: {a:.0f} / {b:.0f} = {a / b:.2f}x")
    if args.out is not None:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for i, m in enumerate(methods):
            for j, (seed, (steps, returns)) in enumerate(runs[m].items()):
                shade = max(0.25, 1.0 - 0.25 * j)  # seeds of one method: one colour, fading
                ax.plot(steps, returns, lw=1.2, color=colours[i % len(colours)], alpha=shade,
                        label=f"{m}, seed {seed}")  # fmt: skip
        ax.set_xlabel("env steps")
        ax.set_ylabel("evaluation return")
        ax.set_title(args.title)
        save_figure(fig, ax, args.out)


if __name__ == "__main__":
    main()
