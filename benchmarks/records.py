"""Speed figures as data: one CSV row per figure, with what a reader needs to trust it.

Every row names what was timed and at which settings, the figure and its floor, the CPU
(model name, vendor family/model, vector extensions, threads), the share of CPU time the
hypervisor gave to others while it ran (``steal_pct``: a shared machine's slow spells hit
every figure of the run alike, so read ratios, not absolute times, across runs), the
command, the date and the commit. ``benchmarks/data/floors.csv`` holds them. Run alone
(``python benchmarks/records.py``), it prints what a row here would record of this machine.
"""

from __future__ import annotations

import csv
import datetime
import subprocess
import sys
from pathlib import Path
from typing import Any

from mbplan.speed import cpu_description

FIELDS = [
    "what", "settings", "figure", "ms", "floor_ms", "ratio", "gflops", "dtype", "cpu", "cpu_family_model",
    "cpu_kind", "threads", "steal_pct", "command", "date", "commit",
]  # fmt: skip


def commit() -> str:
    """The checkout's short commit, or ``"?"``."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
    except (OSError, subprocess.CalledProcessError):
        return "?"
    return out.stdout.strip()


def steal_jiffies() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs since boot (Linux; zeros elsewhere)."""
    try:
        with open("/proc/stat") as f:
            values = [int(v) for v in f.readline().split()[1:]]
    except OSError:
        return 0, 0
    return (values[7] if len(values) > 7 else 0), sum(values)


def steal_pct(before: tuple[int, int], after: tuple[int, int]) -> float:
    """Percent of the CPU time between two :func:`steal_jiffies` readings that was stolen."""
    return 100.0 * (after[0] - before[0]) / max(1, after[1] - before[1])


def machine() -> dict[str, str]:
    """This machine as a record names it: :func:`mbplan.speed.cpu_description`, date, commit."""
    return dict(cpu_description(), date=datetime.date.today().isoformat(), commit=commit())


def append_rows(
    path: str | Path, rows: list[dict[str, Any]], fields: list[str] = FIELDS, **common: Any
) -> None:
    """Append ``rows`` (each with ``common``, the command and this CPU's description) to the
    CSV ``path``, whose columns are ``fields`` (the floors' by default)."""
    path = Path(path)
    new = not path.exists()
    command = "python benchmarks/" + " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])
    base = dict(machine(), command=command)
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        if new:
            w.writeheader()
        for row in rows:
            w.writerow({**base, **common, **row})


def main() -> None:
    """Print what a row recorded on this machine would say of it (the CPU, date, commit)."""
    import argparse

    argparse.ArgumentParser(description=main.__doc__).parse_args()
    print(", ".join(f"{k}: {v}" for k, v in machine().items()))


if __name__ == "__main__":
    main()
