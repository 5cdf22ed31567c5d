"""Rerun the figures the README states as results, and say of each: claimed, measured now, holds?

Each headline figure is rerun by its own benchmark script (the command BENCHMARKS.md
gives for it), in a fresh process, into ``--out``; its JSON (or its printout) is read
back and checked against the README's claim by an explicit rule, printed beside it.
Quick mode runs fewer seeds and shorter runs (tens of minutes on 2 CPU cores); ``--full``
runs each figure's own configuration (hours). Finished parts are not rerun: a part whose
result file is already in ``--out`` is read back, so a stopped run continues (and a PETS
part stopped part-way continues from its checkpoints).

Run: ``python benchmarks/headline.py [--full] [--only NAME ...] --out runs/headline``;
``--list`` shows the figures and their commands.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mbplan.speed import bfloat16_hardware

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Figure:
    """One README figure: how to rerun it and how to judge it.

    Attributes:
        name: a short key (``--only``).
        claim: the README's words.
        quick: the script and its arguments in quick mode (``{out}`` is the part's folder).
        full: the same in full mode.
        result: the file the script writes under ``{out}`` (``stdout.txt``: its printout).
        judge: ``(result, full) -> (measured, holds)``; the rule is in its docstring.
    """

    name: str
    claim: str
    quick: list[str]
    full: list[str]
    result: str
    judge: Callable[[Any, bool], tuple[str, bool]]


def _planners(r: dict[str, Any], full: bool) -> tuple[str, bool]:
    """Holds when the compiled MPPI plans at >= 3x pytorch_mppi's rate."""
    ms = r["ms_per_plan"]
    ratio = ms["pytorch_mppi"] / ms["mbplan MPPI (compiled)"]
    eager = ms["pytorch_mppi"] / ms["mbplan MPPI"]
    return f"{ratio:.2f}x compiled, {eager:.2f}x eager", ratio >= 3.0


def _simulator(r: dict[str, Any], full: bool) -> tuple[str, bool]:
    """Holds when HalfCheetah's large budget returns >= 90% of the claimed median over its
    1000 steps (the median of the seeds run: three in full mode, seed 0 in quick mode) and
    Hopper falls within 200 steps at both budgets on every seed."""
    cheetah = [m for m in r["mpc"] if m["env"] == "HalfCheetah-v5" and m["budget"] == "large"]
    falls = [m for m in r["mpc"] if m["env"] == "Hopper-v5"]
    returns = [m["episode_return"] for m in cheetah]
    median = float(np.median(returns))
    version = r.get("versions", {}).get("mujoco", "?")
    text = (f"HalfCheetah {' '.join(f'{x:.0f}' for x in returns)} (median {median:.0f}, MuJoCo {version}); "
            f"Hopper falls at steps {[m['steps'] for m in falls]}")  # fmt: skip
    held = all(m["steps"] == 1000 for m in cheetah) and median >= 0.9 * CHEETAH_MEDIAN
    return text, held and all(m["fell"] and m["steps"] < 200 for m in falls)


def _pets_pendulum(r: list[dict[str, Any]], full: bool) -> tuple[str, bool]:
    """Holds when every seed's evaluation mean is above -200 after 8 episodes."""
    means = [float(np.mean(s["eval_returns"])) for s in r]
    return "evaluation means " + ", ".join(f"{m:.1f}" for m in means), all(m > -200 for m in means)


def _pets_cartpole(r: list[dict[str, Any]], full: bool) -> tuple[str, bool]:
    """Holds when at least 4 of the 5 seeds are solved within 10 episodes (full), or both
    quick seeds (2 and 4, solved at episodes 6 and 5 in the README's run) within 7."""
    solved = {s["seed"]: s["solved_at_episode"] for s in r}
    text = ", ".join(f"seed {k}: {'episode ' + str(v) if v else 'not solved'}" for k, v in solved.items())
    return text, (sum(v is not None for v in solved.values()) >= 4 if full else all(solved.values()))


def _pilco(r: dict[str, Any], full: bool) -> tuple[str, bool]:
    """Holds when every seed solves within 10 trials."""
    seeds = r["seeds"]
    text = ", ".join(f"seed {k}: {'trial ' + str(s['trials_to_solve']) if s['solved'] else 'no'}"
                     for k, s in seeds.items())  # fmt: skip
    return text, all(s["solved"] for s in seeds.values())


def _mbpo_ip(r: dict[str, Any], full: bool) -> tuple[str, bool]:
    """Holds when MBPO's median steps to hold 1 000 is within one evaluation (250 steps)
    of the claimed 1 750 or below it."""
    hits = r["steps_to_level"]["MBPO"]
    if any(h is None for h in hits):
        return f"steps to 1000: {hits}", False
    med = float(np.median(hits))
    return f"steps to 1000: {hits} (median {med:.0f})", med <= 1750 + 250


def _sac_update(text: str, full: bool) -> tuple[str, bool]:
    """Holds when SB3's update takes >= 1.8x mbplan's (the README: 4.2 against 8.2 ms, 1.95x)."""
    m = re.search(r"sb3 / mbplan: ([0-9.]+)x", text)
    if m is None:
        return "no SB3 ratio in the printout", False
    return f"SB3 / mbplan {float(m.group(1)):.2f}x", float(m.group(1)) >= 1.8


# The README's Pendulum figure ran its ensemble in bfloat16 on a CPU with AMX. Where bfloat16
# is emulated (14x slower than float32 on the AMD EPYC of 2026-12-17, BENCHMARKS.md) a
# 200-step episode took over 18 minutes, so there the figure runs in float32, as
# `mbplan train pets` chooses by default; the rule judges the returns either way.
PETS_BF16 = "--bfloat16" if bfloat16_hardware() is not None else ""
# --resume: a PETS part stopped part-way (a session's end, the longest parts of --full)
# continues from its checkpoints when the script runs again; on an empty folder it starts
PETS_PEND = (
    f"pets.py --resume --env Pendulum-v1 --episodes 8 {PETS_BF16} "
    "--planner icem --population 200 --horizon 20"
)
PETS_CART = "pets.py --resume --env mbplan/CartPoleSwingUp-v0"  # its defaults: CEM 200 x 5, full-data refits
# HalfCheetah's large-budget return, the median of seeds 0-2 (BENCHMARKS.md, "MuJoCo as the
# model"): 6026, 4856, 3410 on MuJoCo 4.1.0, 7000, 5349, 6008 on 4.0.1 (Xeon, 2026-12-18).
# The README's 7 000 was seed 0 on 4.0.1, the best of the three seeds there.
CHEETAH_MEDIAN = 4856.0
MBPO_IP = "mbpo.py --env InvertedPendulum-v5 --level 1000 --gradient-steps 20"

FIGURES = [
    Figure(
        "planners",
        "MPPI N = 8192, H = 40: the compiled rollout plans at >= 3x pytorch_mppi's rate (README, Speed)",
        "planners.py --quick --seeds 1 --out {out}/result.json".split(),
        "planners.py --seeds 10 --out {out}/result.json".split(),
        "result.json",
        _planners,
    ),
    Figure(
        "simulator",
        "MuJoCo as the model: HalfCheetah 4 856 in 1 000 steps, the median of seeds 0-2 "
        "(CEM 128 x 20 x 3, MuJoCo 4.1.0; 6 008 on 4.0.1); Hopper falls at step ~139",
        # the whole 1000-step episodes in quick mode too (~7 minutes): their first 200 steps,
        # judged at the 1000-step pace, returned 1327 on the Xeon and 1224 on the AMD EPYC
        # (the same code), whose 1000 steps returned 7243
        "simulator.py --seed 0 --out {out}/result.json".split(),
        "simulator.py --seeds 0 1 2 --out {out}/result.json".split(),
        "result.json",
        _simulator,
    ),
    Figure(
        "sac-update",
        "one SAC update 4.2 ms against Stable-Baselines3's 8.2 on 2 cores",
        "sac_update.py --threads 2 --rounds 5 --no-compiled".split(),
        "sac_update.py --threads 2 --rounds 11 --no-compiled".split(),
        "stdout.txt",
        _sac_update,
    ),
    Figure(
        "pets-pendulum",
        "PETS on Pendulum-v1: every seed's evaluation above -200 within 8 episodes (mean -95 over 3 seeds)",
        f"{PETS_PEND} --seeds 0 --eval-episodes 3 --out {{out}}".split(),
        f"{PETS_PEND} --seeds 0 1 2 --eval-episodes 3 --out {{out}}".split(),
        "results_Pendulum-v1.json",
        _pets_pendulum,
    ),
    Figure(
        "pets-cartpole",
        "PETS cart-pole swing-up, its defaults: 4 of 5 seeds solved within 10 episodes (0, 1, 2, 4)",
        f"{PETS_CART} --seeds 2 4 --episodes 7 --out {{out}}".split(),
        f"{PETS_CART} --seeds 0 1 2 3 4 --out {{out}}".split(),
        "results_mbplan_CartPoleSwingUp-v0.json",
        _pets_cartpole,
    ),
    Figure(
        "pilco-cartpole",
        "PILCO cart-pole swing-up: 5 of 5 seeds solved within 10 trials (after 2-5)",
        "pilco.py --seeds 2 --out {out}".split(),
        "pilco.py --seeds 0 1 2 3 4 --out {out}".split(),
        "results.json",
        _pilco,
    ),
    Figure(
        "mbpo-ip",
        "MBPO (G = 20) holds InvertedPendulum-v5 for 1 000 steps after a median 1 750 env steps",
        f"{MBPO_IP} --steps 2500 --seeds 2 --out {{out}}".split(),
        f"{MBPO_IP} --steps 3000 --seeds 0 1 2 --out {{out}}".split(),
        "results_InvertedPendulum-v5.json",
        _mbpo_ip,
    ),
]


def rerun(fig: Figure, out: Path, full: bool) -> tuple[str, bool, float]:
    """Run (or read back) one figure; ``(measured, holds, seconds)``."""
    part = out / fig.name
    result = part / fig.result
    seconds = 0.0
    if not result.exists():
        part.mkdir(parents=True, exist_ok=True)
        args = [a.format(out=part) for a in (fig.full if full else fig.quick)]
        t0 = time.perf_counter()
        cmd = [sys.executable, str(HERE / args[0]), *args[1:]]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        seconds = time.perf_counter() - t0
        (part / "stdout.txt.tmp").write_text(proc.stdout + proc.stderr)
        if proc.returncode != 0:
            tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
            return f"the script failed: {tail}", False, seconds
        (part / "stdout.txt.tmp").replace(part / "stdout.txt")
        (part / "seconds.txt").write_text(f"{seconds:.1f}\n")
    elif (part / "seconds.txt").exists():  # read back: the time it took when it ran
        seconds = float((part / "seconds.txt").read_text())
    raw = result.read_text()
    data = raw if fig.result == "stdout.txt" else json.loads(raw)
    measured, holds = fig.judge(data, full)
    return measured, holds, seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--full", action="store_true", help="each figure's own configuration (hours)")
    p.add_argument("--only", nargs="+", choices=[f.name for f in FIGURES], help="these figures only")
    p.add_argument("--list", action="store_true", help="the figures and their commands")
    p.add_argument("--out", type=Path, default=Path("runs/headline"))
    args = p.parse_args()
    figures = [f for f in FIGURES if not args.only or f.name in args.only]
    if args.list:
        for f in figures:
            print(f"{f.name}: {f.claim}\n  python benchmarks/{' '.join(f.full if args.full else f.quick)}")
        return
    mode = "full" if args.full else "quick"
    out = args.out / mode
    rows = []
    for f in figures:
        measured, holds, seconds = rerun(f, out, args.full)
        rows.append(dict(figure=f.name, claim=f.claim, measured=measured, holds=holds, seconds=seconds,
                         rule=(f.judge.__doc__ or "").split("\n\n")[0]))  # fmt: skip
        print(f"{'holds ' if holds else 'FAILS '} {f.name}: claimed: {f.claim}\n"
              f"        measured now ({mode}, {seconds:.0f} s): {measured}", flush=True)  # fmt: skip
    (out / "headline.json").write_text(json.dumps(rows, indent=2) + "\n")
    held = sum(r["holds"] for r in rows)
    print(f"\n{held} of {len(rows)} figures hold ({mode} mode); {out / 'headline.json'}")
    sys.exit(0 if held == len(rows) else 1)


if __name__ == "__main__":
    main()
