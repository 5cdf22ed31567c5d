"""PILCO learning runs: trials and seconds of experience to solve, wall-clock per trial.

Runs ``mbplan train pilco`` (the library's :class:`mbplan.agents.PILCO`) for each seed
in a fresh run directory, stopping at the first solved trial (mean step cost over the
last second below 0.1) or after ``--trials``. Per seed it reports the trial costs,
whether and when the task was solved, the seconds of experience used (random trial
included) and the GP-fit and policy-optimisation seconds per trial.

Run: ``python benchmarks/pilco.py [--env mbplan/CartPoleSwingUp-v0] --seeds 0 1 2 3 4
[--trials 10] [--opt-iterations 100] [--out runs/bench_pilco]``.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np
import torch

from mbplan.agents import PILCO, PILCOConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--env", default="mbplan/CartPoleSwingUp-v0")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--opt-iterations", type=int, default=100)
    p.add_argument("--restarts", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/bench_pilco"))
    args = p.parse_args()
    results = dict(machine=f"{platform.machine()}, {torch.get_num_threads()} torch threads", seeds={})
    for seed in args.seeds:
        config = PILCOConfig(
            env=args.env,
            trials=args.trials,
            seed=seed,
            opt_iterations=args.opt_iterations,
            restarts=args.restarts,
            stop_when_solved=True,
        )
        out = args.out / f"seed{seed}"
        if (out / "checkpoint.pt").exists():
            summary = PILCO(config, out, quiet=True).train(resume=True)
        else:
            summary = PILCO(config, out, quiet=True).train()
        per_trial = np.array(summary["gp_s"][1:]) + np.array(summary["opt_s"][1:])
        results["seeds"][seed] = summary
        outcome = f"solved at trial {summary['trials_to_solve']}" if summary["solved"] else "not solved"
        print(
            f"seed {seed}: {outcome} ({summary['experience_s']:.0f} s of experience), costs "
            + " ".join(f"{c:.1f}" for c in summary["trial_costs"])
            + f"; {np.median(per_trial):.0f} s per trial (median), {summary['wall_s']:.0f} s in all",
            flush=True,
        )
    n_solved = sum(s["solved"] for s in results["seeds"].values())
    print(f"{n_solved} of {len(args.seeds)} seeds solved within {args.trials} trials")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
