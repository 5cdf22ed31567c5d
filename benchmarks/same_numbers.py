"""One short seeded run of every agent through the command line, its numbers kept to the last digit.

A change to how runs are driven (the run loop, the registry, checkpoints) must leave
what a seeded run computes as it was. This plays a short ``mbplan plan`` and one small run of each training
command (seed 0, float32 and eager so the numbers do not depend on the CPU's auto
choices), a second one of each stopped half-way and resumed, and records every
return in ``progress.csv`` and ``summary.json``; ``--compare`` checks a new record
against an old one, digit for digit.

    python benchmarks/same_numbers.py --record benchmarks/data/same_numbers.json
    python benchmarks/same_numbers.py --compare benchmarks/data/same_numbers.json
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from records import commit, machine

#: The runs: (name, command line without --out, the progress column of returns, the
#: setting that sets the run's length and its half).
RUNS: list[tuple[str, list[str], str, str | None, str]] = [
    ("plan", ["plan", "--env", "Pendulum-v1", "--planner", "mppi", "--episodes", "2", "--max-steps", "60",
              "--no-compile"], "episode_return", None, ""),
    ("pets", ["train", "pets", "--env", "Pendulum-v1", "--episodes", "4", "--max-steps", "50",
              "--population", "60", "--iterations", "3", "--hidden", "32", "--epochs", "20",
              "--float32"], "episode_return", "--episodes", "2"),
    ("pilco", ["train", "pilco", "--env", "Pendulum-v1", "--trials", "2", "--basis-functions", "10",
               "--opt-iterations", "15", "--gp-iterations", "20"], "env_return", "--trials", "1"),
    ("sac", ["train", "sac", "--env", "Pendulum-v1", "--steps", "800", "--eval-every", "400",
             "--eval-episodes", "1", "--learning-starts", "200", "--hidden", "64", "64",
             "--no-compile", "--float32"], "eval_return", "--steps", "400"),
    ("mbpo", ["train", "mbpo", "--env", "Pendulum-v1", "--steps", "500", "--eval-every", "250",
              "--eval-episodes", "1", "--rollout-batch-size", "500", "--model-epochs", "10",
              "--hidden", "64", "64", "--model-hidden", "32", "--gradient-steps", "5",
              "--no-compile", "--float32"], "eval_return", "--steps", "250"),
    ("vmpc", ["train", "vmpc", "--env", "InvertedPendulum-v5", "--steps", "300", "--eval-every", "150",
              "--eval-episodes", "1", "--learning-starts", "100", "--samples", "32", "--horizon", "3",
              "--hidden", "32", "32", "--no-compile", "--float32"], "eval_return", "--steps", "150"),
]  # fmt: skip


def _returns(folder: Path, column: str) -> dict[str, list[float]]:
    with (folder / "progress.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    summary = json.loads((folder / "summary.json").read_text())
    key = next(k for k in ("trial_costs", "episode_returns", "eval_returns") if k in summary)
    return {"progress": [float(r[column]) for r in rows], "summary": [float(v) for v in summary[key]]}


def _mbplan(argv: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "mbplan.cli", *argv, "--seed", "0", "--quiet"], check=True,
                   env={"OMP_NUM_THREADS": "2", "PATH": "/usr/bin:/bin"})  # fmt: skip


def play() -> dict[str, dict[str, object]]:
    """Every run of :data:`RUNS`, whole and split in two by a resume."""
    out: dict[str, dict[str, object]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, argv, column, length, half in RUNS:
            t0 = time.perf_counter()
            whole = Path(tmp) / f"{name}-whole"
            _mbplan([*argv, "--out", str(whole)])
            split = Path(tmp) / f"{name}-split"
            if length is not None:  # a plan run has no checkpoint to resume
                i = argv.index(length)
                _mbplan([*argv[:i], length, half, *argv[i + 2 :], "--out", str(split)])
                _mbplan([*argv, "--out", str(split), "--resume"])
            resumed = _returns(split, column) if length is not None else None
            command = "mbplan " + " ".join(argv) + " --seed 0"
            out[name] = {"command": command, "whole": _returns(whole, column), "resumed": resumed,
                         "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
            print(name, out[name]["whole"], f"{out[name]['wall_s']} s", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--record", type=Path, help="write the numbers (and the commit, CPU) to this JSON")
    parser.add_argument("--compare", type=Path, help="check the numbers against this JSON, digit for digit")
    args = parser.parse_args()
    runs = play()
    if args.compare:
        old = json.loads(args.compare.read_text())["runs"]
        bad = [f"{n}.{part}" for n in runs if n in old for part in ("whole", "resumed")
               if runs[n][part] != old[n][part]]  # fmt: skip
        print("the same to the last digit" if not bad else f"DIFFERENT: {', '.join(bad)}")
        if bad:
            sys.exit(1)
    if args.record:
        args.record.write_text(json.dumps({**machine(), "commit": commit(), "runs": runs}, indent=1) + "\n")


if __name__ == "__main__":
    main()
