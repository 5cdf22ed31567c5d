"""Markdown tables generated from the figures in ``benchmarks/data`` (never copied by hand).

``floors``: ``benchmarks/data/floors.csv`` (written by ``pets_step_floor.py``,
``sac_update.py --floor`` and ``mbpo.py --speed --record``), one table per CPU, each row a
figure against its floor, then the commands that made them.

``batch``: ``benchmarks/data/batch_plan.csv`` (written by ``batch_plan.py``), one table
per CPU and run: each contender's milliseconds per B-state plan, per state, and its speed
against pytorch_mppi's ``MPPI_Batched`` in the same run.

Run: ``python benchmarks/tables.py floors|batch [--data FILE]``.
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


def batch_table(path: Path) -> str:
    """The batch-planning CSV as one markdown table per CPU and run (commit and date):
    a row per contender, a column per batch size B."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    runs: dict[tuple[str, ...], list[dict[str, str]]] = {}
    for r in rows:
        key = (
            r["cpu"],
            r["cpu_family_model"],
            r["cpu_kind"],
            r["threads"],
            r["date"],
            r["commit"],
            r["command"],
        )
        runs.setdefault(key, []).append(r)
    out: list[str] = []
    for (cpu, fam, kind, threads, date, commit, command), group in runs.items():
        batches = sorted({int(r["batch"]) for r in group})
        n, h = group[0]["samples"], group[0]["horizon"]
        out.append(
            f"**{cpu}, family/model {fam} ({kind}), {threads} threads; N {n}, H {h}; {date}, {commit}**\n"
        )
        out.append(
            "| ms per B-state plan (ms per state; × MPPI_Batched) | "
            + " | ".join(f"B = {b}" for b in batches)
            + " |"
        )
        out.append("|---|" + "---:|" * len(batches))
        for what in dict.fromkeys(r["what"] for r in group):
            cells = []
            for b in batches:
                r = next((r for r in group if r["what"] == what and int(r["batch"]) == b), None)
                cells.append(
                    f"{float(r['ms_per_plan']):.2f} ({float(r['ms_per_state']):.3f}; {r['vs_peer']}×)"
                    if r
                    else ""
                )
            out.append(f"| {what} | " + " | ".join(cells) + " |")
        out.append(f"\nCommand: `{command}`\n")
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("table", choices=["floors", "batch"])
    p.add_argument("--data", type=Path, help="the CSV (default: the table's own in benchmarks/data)")
    args = p.parse_args()
    if args.table == "floors":
        print(floors_table(args.data or DATA / "floors.csv"), end="")
    else:
        print(batch_table(args.data or DATA / "batch_plan.csv"), end="")


if __name__ == "__main__":
    main()
