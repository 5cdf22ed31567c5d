"""Markdown tables generated from the figures in ``benchmarks/data`` (never copied by hand).

``floors``: ``benchmarks/data/floors.csv`` (written by ``pets_step_floor.py``,
``sac_update.py --floor`` and ``mbpo.py --speed --record``), one table per CPU, each row a
figure against its floor, then the commands that made them.

Run: ``python benchmarks/tables.py floors [--data benchmarks/data/floors.csv]``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

DATA = Path(__file__).parent / "data"
HEADER = "| what | figure | ms | floor ms | × floor | GFLOPS | dtype | steal | date | commit | cmd |"


def floors_table(path: Path) -> str:
    """The floors CSV as one markdown table per CPU (model, family/model, kind, threads)."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    by_cpu: dict[tuple[str, ...], list[dict[str, str]]] = {}
    for r in rows:
        key = (r["cpu"], r["cpu_family_model"], r["cpu_kind"], r["threads"])
        by_cpu.setdefault(key, []).append(r)
    out: list[str] = []
    commands: list[str] = []
    for (cpu, fam, kind, threads), group in by_cpu.items():
        out.append(f"**{cpu}, family/model {fam} ({kind}), {threads} threads**\n")
        out.append(HEADER)
        out.append("|---|---|---:|---:|---:|---:|---|---:|---|---|---:|")
        for r in group:
            if r["command"] not in commands:
                commands.append(r["command"])
            steal = f"{r['steal_pct']}%" if r["steal_pct"] else ""
            cells = [r[k] for k in ("what", "figure", "ms", "floor_ms", "ratio", "gflops", "dtype")]
            cells += [steal, r["date"], r["commit"], str(commands.index(r["command"]) + 1)]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    out.append("Commands:\n")
    out.extend(f"{i}. `{c}`" for i, c in enumerate(commands, 1))
    return "\n".join(out) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("table", choices=["floors"])
    p.add_argument("--data", type=Path, default=DATA / "floors.csv")
    args = p.parse_args()
    print(floors_table(args.data), end="")


if __name__ == "__main__":
    main()
