"""Play a value-guided MPC run's checkpoint with other planner settings: is the value or the planner short?

A ``mbplan train vmpc`` run's evaluations are one episode each, with
the planner it trained with. This loads the run's checkpoint (its learned value frozen)
and plays the MPC controller from ``--episodes`` evaluation starts for each planner
setting asked for, so a return can be told apart as the value's limit or the planner's:

    python benchmarks/vmpc_play.py RUN_DIR --episodes 4 \\
        --setting samples=128,iterations=2,horizon=5 --setting samples=256,iterations=3,horizon=5

Each ``--setting`` is a comma-separated list of ``samples``, ``iterations``, ``horizon``,
``pessimism`` (the td value's ``k``) and ``optimism`` (``c > 0``: the value's optimistic
view ``mean + c std``, as ``--explore-optimism`` trains with); the run's own where one is
left out (``optimism`` 0: the pessimistic value, as the run's evaluations play).
Prints one line per episode and a median per setting; nothing is written to the run.

A run over the learned ensemble (``--model ensemble``) plays over its ensemble as
trained, or through MuJoCo itself with ``--through-simulator``: the same learned value at
the horizon of a true model, so a return can be told apart as the value's limit or the
model's.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mbplan.agents import ValueMPC, load_trained
from mbplan.runs import RunError

KEYS = {"samples": int, "iterations": int, "horizon": int, "pessimism": float, "optimism": float}


def parse_setting(text: str) -> dict[str, float]:
    """``"samples=256,horizon=5"`` to ``{"samples": 256, "horizon": 5}``."""
    out: dict[str, float] = {}
    for part in filter(None, text.split(",")):
        key, _, val = part.partition("=")
        if key not in KEYS:
            raise argparse.ArgumentTypeError(f"unknown key {key!r}; one of {sorted(KEYS)}")
        out[key] = KEYS[key](val)
    return out


_SCRATCH: list[tempfile.TemporaryDirectory[str]] = []  # kept while the process lives


def scratch_run() -> Path:
    """A fresh run folder's path in a temporary directory that lives as long as the process."""
    scratch = tempfile.TemporaryDirectory()
    _SCRATCH.append(scratch)
    return Path(scratch.name) / "run"


def load_run(run: Path) -> ValueMPC:
    """The agent of a ``mbplan train vmpc`` run folder at its newest checkpoint, read-only
    (:func:`mbplan.agents.load_trained`): nothing is written to ``run``."""
    try:
        agent = load_trained(run)
    except RunError as err:
        raise SystemExit(str(err)) from None
    if not isinstance(agent, ValueMPC):
        raise SystemExit(f"{run}: not a `mbplan train vmpc` run")
    return agent


def through_simulator(agent: ValueMPC, scratch: Path) -> ValueMPC:
    """A ``model="simulator"`` agent with ``agent``'s td value (its networks' weights)."""
    if agent.td is None:
        raise SystemExit("--through-simulator needs a run with --value-fit td")
    config = dataclasses.replace(agent.config, model="simulator")
    sim_agent = ValueMPC(config, scratch, quiet=True)
    assert sim_agent.td is not None
    sim_agent.td.load_state_dict(agent.td.state_dict())
    return sim_agent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--setting", type=parse_setting, action="append", default=None)
    parser.add_argument("--seed", type=int, default=0, help="the planners' seeds: seed + 90 000 + episode")
    parser.add_argument(
        "--through-simulator", action="store_true", help="plan through MuJoCo with the run's td value"
    )
    args = parser.parse_args()
    agent = load_run(args.run)
    steps = agent.steps
    if args.through_simulator:
        agent = through_simulator(agent, scratch_run())
    how = "through MuJoCo with its value" if args.through_simulator else "as trained"
    threads = torch.get_num_threads()
    print(f"{args.run}: checkpoint at {steps} env steps, {how}, {threads} threads", flush=True)
    trained = agent.config
    seed0 = agent.eval_seed
    for setting in args.setting or [{}]:
        optimism = float(setting.pop("optimism", 0.0))
        agent.config = c = dataclasses.replace(trained, **setting)
        if agent.td is not None:  # the td value keeps its own k; the critic's reads the config
            agent.td.pessimism = float(c.pessimism)
        label = f"N={c.samples} I={c.iterations} H={c.horizon} " + (
            f"c={optimism:g}" if optimism > 0 else f"k={c.pessimism:g}"
        )
        returns = []
        for i in range(args.episodes):
            mpc = agent.evaluation_mpc(args.seed + trained.seed + 90_000 + i, optimism)
            t0 = time.perf_counter()
            ep = agent.play_mpc(mpc, seed0 + i)
            returns.append(ep.total)
            print(
                f"{label}  start {seed0 + i}: {len(ep.rewards):4d} steps, return {ep.total:7.1f}, "
                f"plan {np.median(mpc.plan_ms):5.1f} ms median, {time.perf_counter() - t0:5.0f} s",
                flush=True,
            )
        print(f"{label}  median return {np.median(returns):.1f}, mean {np.mean(returns):.1f}", flush=True)


if __name__ == "__main__":
    main()
