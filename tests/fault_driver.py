"""One tiny training run of an agent, resumed when its folder already holds one.

The fault-injection tests (``tests/test_faults.py``) and the soak script
(``benchmarks/fault_soak.py``) start this as a subprocess and kill it with SIGKILL,
at random moments or, with ``--kill-in-commit N``, inside the N-th checkpoint swap
(after the old checkpoint was renamed aside and before the new one took its name),
then start it again on the same folder until it finishes.

    python tests/fault_driver.py {pets,sac,mbpo,pilco} OUT [--kill-in-commit N] [--long]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import Any


def make_agent(name: str, out: Path, long: bool = False) -> Any:
    """The agent ``name`` in a configuration that runs in seconds (``long``: PETS for a few minutes)."""
    from mbplan.agents import MBPO, PETS, PILCO, SAC, MBPOConfig, PETSConfig, PILCOConfig, SACConfig

    if name == "pets":
        cfg = PETSConfig.for_env(
            "Pendulum-v1", population=40, iterations=2, particles=4, horizon=5, ensemble_size=2,
            hidden=16, depth=1, epochs=5, max_steps=20, episodes=200 if long else 4,
        )  # fmt: skip
        return PETS(cfg, out, quiet=True)
    small = dict(
        learning_starts=60, batch_size=32, hidden=(32, 32), eval_every=40, eval_episodes=1, max_steps=50
    )
    if name == "sac":
        return SAC(SACConfig(env="Pendulum-v1", total_steps=200, **small), out, quiet=True)
    if name == "mbpo":
        cfg = MBPOConfig.for_env(
            "Pendulum-v1", total_steps=200, model_train_freq=40, epoch_length=40, rollout_batch_size=200,
            gradient_steps=2, ensemble_size=3, num_elites=2, model_hidden=32, model_depth=2, model_epochs=10,
            **small,
        )  # fmt: skip
        return MBPO(cfg, out, quiet=True)
    if name == "pilco":
        cfg = PILCOConfig(trials=3, seed=0, horizon=10, basis_functions=5, opt_iterations=3, gp_iterations=20)
        return PILCO(cfg, out, quiet=True)
    raise SystemExit(f"unknown agent {name!r}")


def _kill_in_commit(n: int) -> None:
    """SIGKILL this process inside the ``n``-th checkpoint swap, between its two renames."""
    from mbplan.runs import RunDir

    calls = {"n": 0}

    def commit(self: RunDir, tmp: Path) -> Path:
        calls["n"] += 1
        if calls["n"] == n and self.checkpoint_dir.exists():
            old = self.path / "checkpoint.old"
            if old.exists():
                import shutil

                shutil.rmtree(old)
            os.replace(self.checkpoint_dir, old)
            os.kill(os.getpid(), signal.SIGKILL)
        return original(self, tmp)

    original = RunDir.commit_checkpoint
    RunDir.commit_checkpoint = commit  # type: ignore[method-assign]


def _slow_down(agent: Any) -> None:
    """Sleep 20 ms in each env step (SAC, MBPO) or 0.5 s in each episode or trial (PETS, PILCO)."""
    import time

    name, pause = next((n, t) for n, t in (("_step", 0.02), ("_episode", 0.5), ("_one_trial", 0.5))
                       if hasattr(agent, n))  # fmt: skip
    original = getattr(agent, name)

    def slowed(*args: Any, **kwargs: Any) -> Any:
        time.sleep(pause)
        return original(*args, **kwargs)

    setattr(agent, name, slowed)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("agent", choices=("pets", "sac", "mbpo", "pilco"))
    p.add_argument("out", type=Path)
    p.add_argument("--kill-in-commit", type=int, default=0)
    p.add_argument("--long", action="store_true")
    p.add_argument(
        "--slow", action="store_true", help="sleep in every step or trial (the same results, later)"
    )
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    if args.kill_in_commit:
        _kill_in_commit(args.kill_in_commit)
    agent = make_agent(args.agent, args.out, args.long)
    if args.slow:  # so that a signal sent after the first checkpoint lands inside the run
        _slow_down(agent)
    print("ready", flush=True)  # imports done: a kill from now on lands inside the run
    agent.train(resume=(args.out / "run.json").exists())
    return 0


if __name__ == "__main__":
    sys.exit(main())
