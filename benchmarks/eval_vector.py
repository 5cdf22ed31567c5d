"""``mbplan eval --num-envs B`` against ``--num-envs 1`` on a trained run: wall time and returns.

Trains a short run with its defaults (PETS on Pendulum-v1 for ``--train-episodes``
episodes, so the model is fitted; or ``--algo vmpc`` on ``--env`` for ``--train-steps``
env steps), then plays the same episodes with ``mbplan eval RUN --episodes N --seed S``
at ``--num-envs 1`` and at ``--num-envs B``, each a fresh process timed from start to
exit, one after the other, and checks that every episode's return is the same.

    python benchmarks/eval_vector.py --episodes 8 --num-envs 8 --out benchmarks/data/eval_num_envs.json
    python benchmarks/eval_vector.py --algo vmpc --env Hopper-v5 --train-steps 2000 --episodes 8 --num-envs 8
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from records import machine


def timed(cmd: list[str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, done.stdout


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", choices=("pets", "vmpc"), default="pets")
    p.add_argument("--env", help="the env (default: Pendulum-v1 for pets, Hopper-v5 for vmpc)")
    p.add_argument("--train-episodes", type=int, default=3, help="pets: episodes trained")
    p.add_argument("--train-steps", type=int, default=2000, help="vmpc: env steps trained")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="write the figures to this JSON")
    args = p.parse_args()
    mbplan = [sys.executable, "-m", "mbplan.cli"]
    run = Path(tempfile.mkdtemp(prefix="eval_vector_")) / args.algo
    if args.algo == "pets":
        length = ["--episodes", str(args.train_episodes)]
        env = args.env or "Pendulum-v1"
    else:
        # an evaluation at the end: the run ends checkpointed, as mbplan eval needs
        length = ["--steps", str(args.train_steps), "--eval-every", str(args.train_steps)]
        env = args.env or "Hopper-v5"
    train = [*mbplan, "train", args.algo, "--env", env, *length,
             "--seed", str(args.seed), "--quiet", "--out", str(run)]  # fmt: skip
    train_s, _ = timed(train)
    print(f"trained in {train_s:.0f} s: {' '.join(train[2:])}", flush=True)
    figures: dict[str, dict] = {}
    for b in (1, args.num_envs):
        cmd = [*mbplan, "eval", str(run), "--episodes", str(args.episodes), "--num-envs", str(b),
               "--seed", str(args.seed)]  # fmt: skip
        wall, out = timed(cmd)
        returns = [float(r) for r in re.findall(r"^episode \d+: return (-?[\d.]+)", out, re.M)]
        figures[str(b)] = dict(wall_s=round(wall, 1), returns=returns, command="mbplan " + " ".join(cmd[3:]))
        print(f"--num-envs {b}: {wall:.1f} s, returns {returns}", flush=True)
    one, many = figures["1"], figures[str(args.num_envs)]
    same = one["returns"] == many["returns"]
    speedup = one["wall_s"] / many["wall_s"]
    print(f"--num-envs {args.num_envs}: {speedup:.2f}x faster than --num-envs 1; the same returns: {same}")
    if args.out:
        script = "python benchmarks/" + " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])
        trained = " ".join(["mbplan", *train[3:]])
        record = dict(machine(), script=script, train=trained, train_s=round(train_s, 1),
                      by_num_envs=figures, speedup=round(speedup, 2), same_returns=same)  # fmt: skip
        args.out.write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
