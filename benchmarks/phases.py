"""Where an ``mbplan train`` run's time goes: the same command with per-phase wall timers.

Wraps the phases of a SAC or MBPO run before the command starts and prints, at exit, the
seconds and calls of each: the SAC updates (``SACLearner.update``), MBPO's model refits
(``_fit_model``) and branched rollouts (``_rollout``), the evaluations (``_evaluate``),
the policy's actions in training (``_act``), and the env step with everything after it
(``_step``, which holds the updates and the model's work). The timers add two
``perf_counter`` calls a phase, a few microseconds against milliseconds per update. The
run itself is the command as typed: its ``summary.json`` and ``progress.csv`` are the
same file for file (the evaluation returns to the last digit).

Run: ``python benchmarks/phases.py [--json FILE] -- train mbpo --env InvertedPendulum-v5
--steps 5000 --seed 0 --out runs/ip``.
"""

from __future__ import annotations

import argparse
import atexit
import collections
import json
import sys
import time
from pathlib import Path
from typing import Any

import mbplan.agents.sac.learners as learners
from mbplan.agents import mbpo
from mbplan.agents.sac import agent
from mbplan.cli import main as cli_main

SECONDS: collections.Counter[str] = collections.Counter()
CALLS: collections.Counter[str] = collections.Counter()


def timed(cls: type, name: str, key: str) -> None:
    """Replace ``cls.name`` by itself with a timer adding into ``key``."""
    inner = getattr(cls, name)

    def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return inner(self, *args, **kwargs)
        finally:
            SECONDS[key] += time.perf_counter() - t0
            CALLS[key] += 1

    setattr(cls, name, wrapper)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", default=None, help="also write the phases as JSON here")
    p.add_argument("command", nargs=argparse.REMAINDER, help="the mbplan command, after --")
    args = p.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        raise SystemExit("phases.py: give the mbplan command after --, e.g. -- train mbpo --env ...")
    timed(mbpo.MBPO, "_fit_model", "model refits")
    timed(mbpo.MBPO, "_rollout", "model rollouts")
    timed(agent.SAC, "_evaluate", "evaluations")
    timed(agent.SAC, "_step", "env steps with their learning")
    timed(agent.SAC, "_act", "actions in training")
    for cls in (learners.SACLearner, learners.AutogradSACLearner):
        timed(cls, "update", "SAC updates")
    t0 = time.perf_counter()

    def report() -> None:
        total = time.perf_counter() - t0
        rows = {k: dict(s=v, calls=CALLS[k]) for k, v in sorted(SECONDS.items(), key=lambda kv: -kv[1])}
        print(f"phases of {' '.join(command)}: {total:.1f} s in all", file=sys.stderr)
        for k, r in rows.items():
            ms = 1e3 * r["s"] / max(1, r["calls"])
            print(f"  {k:30s} {r['s']:8.1f} s {r['calls']:8d} calls {ms:9.3f} ms a call", file=sys.stderr)
        if args.json:
            import records

            out = dict(command=command, total_s=total, phases=rows, machine=records.machine())
            Path(args.json).write_text(json.dumps(out, indent=2) + "\n")

    atexit.register(report)
    raise SystemExit(cli_main(command))


if __name__ == "__main__":
    main()
