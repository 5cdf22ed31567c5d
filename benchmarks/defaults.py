"""Fast by default: the commands a user types, with no speed flags, timed end to end.

``--mppi``: ``mbplan plan --env Pendulum-v1 --planner mppi --samples 8192 --horizon 40``
(λ = 1, σ = 1) for 1 and for 10 episodes, as typed (compile left to auto), with
``--no-compile`` and with ``--compile``, each a fresh process timed from start to exit;
beside it pytorch_mppi's ``MPPI.command`` over the same 10 episodes (same starts, N, H,
λ, σ, and the same dynamics and cost callables). Per plan: the median over the run's
plans; end to end: the process's wall time, imports and any compile included.
``--rounds R`` then runs R - 1 more pairs of the two 10-episode runs, mbplan as typed
and pytorch_mppi one right after the other, and reports each pair's ratio and their
median: on a host whose speed drifts by half over minutes, a ratio of two runs taken
minutes apart is partly the drift's.

``--readme``: every complete ``mbplan`` command in README.md's shell blocks (those
without placeholders), run as written into a scratch ``--out``, with its wall time.

Run: ``python benchmarks/defaults.py --mppi --readme [--out results.json]`` on an
otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
MPPI_CMD = [
    "plan",
    "--env",
    "Pendulum-v1",
    "--planner",
    "mppi",
    "--samples",
    "8192",
    "--horizon",
    "40",
    "--temperature",
    "1",
    "--noise-std",
    "1",
]


def run_cli(args: list[str], out: Path, env: dict[str, str] | None = None) -> dict[str, Any]:
    """One ``mbplan`` process (``env``: added to the environment); its wall time and ``summary.json``."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "mbplan.cli", *args, "--out", str(out), "--quiet"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"mbplan {' '.join(args)} failed: {proc.stderr.strip()[-400:]}")
    summary = json.loads((out / "summary.json").read_text())
    return dict(process_s=wall, summary=summary, stderr=proc.stderr.strip())


def peer_episodes(episodes: int) -> dict[str, Any]:
    """pytorch_mppi over the same episodes (the same starts as ``mbplan plan --seed 0``)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from planners import TASK, make_peer

    plan_ms: list[float] = []
    returns = []
    t0 = time.perf_counter()
    for ep in range(episodes):
        env = TASK.make_env()
        obs, _ = env.reset(seed=ep)
        torch.manual_seed(ep)  # the peer draws from the global RNG
        peer = make_peer(8192, 40, "cpu", compiled=False)
        total, done = 0.0, False
        while not done:
            t = time.perf_counter()
            a = peer.command(torch.as_tensor(obs)).cpu().numpy()
            plan_ms.append((time.perf_counter() - t) * 1e3)
            obs, reward, terminated, truncated, _ = env.step(a)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return dict(
        plan_ms_median=float(np.median(plan_ms)),
        first_plan_ms=plan_ms[0],
        returns=returns,
        loop_s=time.perf_counter() - t0,
    )


def plan_run(out: Path, episodes: int, flags: list[str], env: dict[str, str] | None = None) -> dict[str, Any]:
    """``MPPI_CMD`` for ``episodes`` with ``flags``, one fresh process: its wall time,
    median and first plan, returns and compile choice."""
    r = run_cli([*MPPI_CMD, "--episodes", str(episodes), *flags], out, env)
    s = r["summary"]
    return dict(
        process_s=r["process_s"],
        plan_ms_median=s["plan_ms_median"],
        first_plan_ms=s["first_plan_ms"],
        returns=s["episode_returns"],
        compile=s["speed"]["compile"],
    )


def mppi(scratch: Path, rounds: int = 1) -> dict[str, Any]:
    results: dict[str, Any] = {}
    for episodes in (1, 10):
        variants: list[tuple[str, list[str], dict[str, str]]] = [
            ("as typed", [], {}),
            ("--no-compile", ["--no-compile"], {}),
            ("--compile", ["--compile"], {}),
        ]
        if episodes == 10:  # inductor's on-disk cache emptied: a first compile on a new machine
            variants.insert(
                1, ("as typed, cold cache", [], {"TORCHINDUCTOR_CACHE_DIR": str(scratch / "cold")})
            )
        for name, flags, env in variants:
            out = scratch / f"mppi_{episodes}_{re.sub(r'[^a-z]+', '_', name)}"
            run = results[f"{episodes} episodes, {name}"] = plan_run(out, episodes, flags, env)
            print(
                f"{episodes:2d} episodes, {name:20s}: {run['process_s']:6.1f} s end to end, "
                f"{run['plan_ms_median']:6.2f} ms per plan (first {run['first_plan_ms']:7.0f} ms), "
                f"mean return {np.mean(run['returns']):7.1f}; {run['compile']}",
                flush=True,
            )
    peer = peer_episodes(10)
    results["pytorch_mppi, 10 episodes"] = peer
    print(
        f"pytorch_mppi, 10 episodes: {peer['loop_s']:6.1f} s of planning and stepping, "
        f"{peer['plan_ms_median']:6.2f} ms per plan, mean return {np.mean(peer['returns']):7.1f}",
        flush=True,
    )
    ours = results["10 episodes, as typed"]
    print(f"per plan, as typed: {peer['plan_ms_median'] / ours['plan_ms_median']:.2f}x pytorch_mppi's rate")
    pairs = [dict(ours_ms=ours["plan_ms_median"], peer_ms=peer["plan_ms_median"])]
    for r in range(1, rounds):
        mine, theirs = plan_run(scratch / f"mppi_round_{r}", 10, []), peer_episodes(10)
        ms, peer_ms = mine["plan_ms_median"], theirs["plan_ms_median"]
        print(f"round {r + 1}: as typed {ms:6.2f} ms, pytorch_mppi {peer_ms:6.2f} ms: {peer_ms / ms:.2f}x")
        pairs.append(dict(ours_ms=ms, peer_ms=peer_ms))
    for pair in pairs:
        pair["ratio"] = pair["peer_ms"] / pair["ours_ms"]
    if rounds > 1:
        median = float(np.median([pair["ratio"] for pair in pairs]))
        results["pairs"] = dict(rounds=pairs, median_ratio=median)
        print(f"per plan, as typed, {rounds} pairs: median {median:.2f}x pytorch_mppi's rate", flush=True)
    return results


def readme_commands() -> list[str]:
    """The complete ``mbplan`` commands of README.md's shell blocks."""
    text = (ROOT / "README.md").read_text()
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        lines += [line.split("  #")[0].strip() for line in block.replace("\\\n", " ").splitlines()]
    lines += re.findall(r"`(mbplan [^`]+)`", text)  # inline ones
    commands: list[str] = []
    for line in lines:
        if "mbplan " not in line or line.startswith("#"):
            continue
        cmd = " ".join(line[line.index("mbplan ") :].split())
        if re.search(r"(?<!:)\b[A-Z]{3,}\b|\[|\||\.\.\.|…", cmd) or cmd in commands:  # ENV, [--FIELD ...]
            continue
        if "--env" in cmd and " -3" not in cmd:  # a whole command (not the README's refused-value example)
            commands.append(cmd)
    return commands


def readme(scratch: Path, skip: str | None) -> dict[str, Any]:
    results: dict[str, Any] = {}
    for i, cmd in enumerate(readme_commands()):
        if skip and re.search(skip, cmd):
            print(f"skipped  {cmd}")
            continue
        words = shlex.split(cmd)[1:]
        if "--out" in words:
            j = words.index("--out")
            del words[j : j + 2]
        out = scratch / f"readme_{i}"
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "mbplan.cli", *words[:1], "--out", str(out), *words[1:]],
            capture_output=True,
            text=True,
            cwd=ROOT,
        )
        wall = time.perf_counter() - t0
        results[cmd] = dict(wall_s=wall, rc=proc.returncode)
        print(f"{wall:7.1f} s  rc {proc.returncode}  {cmd}", flush=True)
    return results


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mppi", action="store_true", help="MPPI N=8192 H=40 as typed, against pytorch_mppi")
    p.add_argument(
        "--rounds", type=int, default=1, help="with --mppi: pairs of 10-episode runs (as typed, peer) to take"
    )
    p.add_argument("--readme", action="store_true", help="every complete command of README.md")
    p.add_argument("--skip", default=None, help="with --readme: leave out the commands this regex finds")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args()
    import records

    # the CPU's model, family/model, AMX / AVX-512 / AVX2 and threads, the date, the commit
    machine = dict(python=platform.python_version(), torch=torch.__version__, **records.machine())
    print(f"machine: {machine}")
    results: dict[str, Any] = dict(machine=machine)
    with tempfile.TemporaryDirectory() as tmp:
        if args.mppi:
            results["mppi"] = mppi(Path(tmp), args.rounds)
        if args.readme:
            results["readme"] = readme(Path(tmp), args.skip)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
