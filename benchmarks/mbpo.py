"""MBPO against SAC: env steps to reach SAC's final return, and seconds per env step.

For each seed, runs ``mbplan.agents.MBPO`` with the env's defaults and reads its
evaluation curve (the mean return of ``--eval-episodes`` deterministic episodes on a
separate env with fixed seeds, the protocol of ``benchmarks/sac.py``). SAC on the same
seeds either runs here (``--sac-steps N``: mbplan's SAC, which matches SB3's, see
``benchmarks/sac.py``) or is read from ``benchmarks/sac.py`` results files
(``--sac-results``, one or more, e.g. seeds run in two processes), whose mbplan and
SB3 curves both count. ``--mbpo-results`` judges the MBPO runs of earlier results
files of this script against the SAC runs given, without running MBPO again.

Each seed is judged on its own evaluation starts (SAC and MBPO of one seed evaluate
on the same fixed env seeds): the level of seed ``s`` is SAC's final evaluation return
on seed ``s`` (the mean of the SAC runs given for it), or ``--level`` for all seeds.
For each method and seed: the first evaluated step whose return is within
``--tolerance`` (5%) of the level or above it; the ratio of the medians over seeds is
the sample-efficiency factor. Time per env step is
measured after the random steps, from the wall clock in ``progress.csv``, with the
share spent refitting the model and rolling it out.

Run: ``python benchmarks/mbpo.py --env InvertedPendulum-v5 --steps 3000 --seeds 0 1 2
--sac-results runs/bench_sac_ip/results.json [--level 1000] [--out runs/bench_mbpo]``;
``--speed --env Hopper-v5`` only times 500 env steps at G = 20 (``--gradient-steps``:
another G) after 1 000 random ones (a refit and 100 000-state rollouts every 250 steps),
split into SAC updates, model work and the rest; ``--record FILE`` adds the floor (the
updates' matrix products alone at the run's sizes, timed through the protocol after
every 25 learning steps, plus the products' share of one more model round applied to the
model's seconds) and appends both to a CSV (``benchmarks/records.py``). Runs go one
after another; two at once on a 2-core machine only with ``OMP_NUM_THREADS=1`` each (two
multi-threaded torch jobs slow each other ~40×).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from mbplan.agents import MBPO, SAC, MBPOConfig, SACConfig
from mbplan.training import STOP_ON


def first_reaching(steps: list[int], returns: list[float], level: float, tolerance: float) -> int | None:
    """The first evaluated step whose return is at least ``level - tolerance * |level|``."""
    bar = level - tolerance * abs(level)
    return next((s for s, r in zip(steps, returns, strict=True) if r >= bar), None)


def run_mbpo(env: str, steps: int, seed: int, out: Path, **overrides: Any) -> dict[str, Any]:
    cfg = MBPOConfig.for_env(env, total_steps=steps, seed=seed, **overrides)
    run_dir = out / f"mbpo_seed{seed}"
    agent = MBPO(cfg, run_dir, quiet=True)
    cfg = agent.config  # G and the speed settings as this machine settled them
    summary = agent.train()
    with (run_dir / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    # seconds per env step once learning runs: from the first evaluation after the
    # random steps to the last (evaluation time included, as in a user's run)
    learning = [r for r in rows if int(r["env_steps"]) > cfg.learning_starts]
    if len(learning) >= 2:
        a, b = learning[0], learning[-1]
        dt = float(b["wall_s"]) - float(a["wall_s"])
        dn = int(b["env_steps"]) - int(a["env_steps"])
        model = float(b["model_s"]) - float(a["model_s"])
        s_per_step, model_share = dt / dn, model / dt
    else:
        s_per_step, model_share = summary["s_per_env_step"], float("nan")
    return dict(
        steps=summary["eval_steps"],
        returns=summary["eval_returns"],
        wall_s=summary["wall_s"],
        s_per_env_step=s_per_step,
        model_share=model_share,
        gradient_steps=cfg.gradient_steps,
    )


#: With ``--record``, the updates' products alone are timed after every this many learning steps.
FLOOR_EVERY = 25


def speed(
    env: str,
    learning_steps: int,
    seed: int,
    out: Path,
    compile: bool | None = False,
    bfloat16: bool | None = False,
    record: str | None = None,
    gradient_steps: int = 20,
) -> None:
    """Seconds per env step at G = ``gradient_steps`` once learning runs, with where the time goes
    (``compile``: the SAC update compiled before the clock starts; ``bfloat16``:
    its hidden-to-hidden products in bfloat16).

    With ``record``, the updates' floor is measured through the protocol, not after
    it: after every :data:`FLOOR_EVERY` learning steps, G updates' products alone
    (:class:`sac_update.Products`) run and are timed, so a slower spell of a shared
    machine slows the floor as much as the steps beside it. That time is taken out of
    the protocol's wall clock."""
    if record is not None and learning_steps < FLOOR_EVERY:
        raise SystemExit(f"--speed-steps {learning_steps} is too few to time the floor beside "
                         f"(it is timed every {FLOOR_EVERY} steps): give at least {FLOOR_EVERY}")  # fmt: skip
    starts = 1000
    every = math.gcd(starts, learning_steps)  # an evaluation row where learning starts and at the end
    cfg = MBPOConfig.for_env(env, total_steps=starts + learning_steps, seed=seed, learning_starts=starts,
                             eval_every=every, eval_episodes=1, gradient_steps=gradient_steps,
                             compile=compile, bfloat16=bfloat16)  # fmt: skip
    agent = MBPO(cfg, out / f"speed_{env}_seed{seed}", quiet=True)
    print(f"{env}: " + "; ".join(c.line(k) for k, c in agent.speed.items()), flush=True)
    agent.learner.warm_up(cfg.batch_size)
    update, g = agent.learner.update, cfg.gradient_steps
    products = None
    if record is not None:
        from sac_update import Learner, Products, batches, ms_per_update

        fresh = type(agent.learner)(agent.obs_dim, agent.act_dim, agent.config, seed)
        products = Products(Learner(fresh, batches(20, seed, agent.obs_dim, agent.act_dim)))
        ms_per_update(products, 10)  # its operands warm
    spent = dict(updates=0.0, floor=0.0, samples=0, count=0)

    def timed(batch: Any) -> dict[str, float]:
        t0 = time.perf_counter()
        result = update(batch)
        if agent.steps > starts:  # the updates of the timed steps only
            spent["updates"] += time.perf_counter() - t0
            spent["count"] += 1
            if products is not None and spent["count"] % (g * FLOOR_EVERY) == 0:
                t1 = time.perf_counter()
                products.run(g)
                spent["floor"] += time.perf_counter() - t1
                spent["samples"] += 1
        return result

    agent.learner.update = timed
    summary = agent.train()
    with (agent.run.path / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    start = next(r for r in rows if int(r["env_steps"]) == starts)
    learn_s = float(rows[-1]["wall_s"]) - float(start["wall_s"]) - spent["floor"]
    per_step = learn_s / learning_steps
    model = (summary["model_s"] - float(start["model_s"])) / learn_s
    sac = spent["updates"] / learn_s
    ms_update = 1e3 * spent["updates"] / (g * learning_steps)
    print(f"{env}: {per_step:.3f} s per env step at G={g} over {learning_steps} learning steps "
          f"({ms_update:.1f} ms per SAC update; SAC updates {100 * sac:.0f}%, model refits and "
          f"rollouts {100 * model:.0f}%, the rest {100 * (1 - sac - model):.0f}%)", flush=True)  # fmt: skip
    if products is not None:  # made where --record asks for the floor
        model_floor_s = model_floor(agent, summary["model_s"] - float(start["model_s"]), learning_steps)
        products_ms = 1e3 * spent["floor"] / (spent["samples"] * g)
        update_floor(agent, cfg, per_step, sac, model, ms_update, learning_steps, model_floor_s,
                     products_ms, products.flop, int(spent["samples"]), record)  # fmt: skip


def model_floor(agent: MBPO, model_s: float, learning_steps: int) -> float:
    """Seconds per env step the model's work (refits and rollouts) cannot go below: the
    matrix products' share of one more round (refit and rollout at the buffer the run
    ended with, timed, then repeated from the same weights under a profiler for the
    products' shapes), applied to the model seconds the protocol measured."""
    import copy

    from sac_update import Products, ms_per_update

    snap, fits = copy.deepcopy(agent.ensemble.checkpoint()), agent.model_fits  # (its tensors are live)

    def round_() -> None:
        agent._fit_model()
        agent._rollout()

    t0 = time.perf_counter()
    round_()
    wall_ms = 1e3 * (time.perf_counter() - t0)
    agent.ensemble.restore(snap)
    agent.model_fits = fits
    products = Products.of(round_)
    products_ms = float(np.median([ms_per_update(products, 1) for _ in range(3)]))
    share = products_ms / wall_ms
    print(f"{agent.config.env}: one model round {wall_ms / 1e3:.2f} s, its products alone "
          f"{products_ms / 1e3:.2f} s ({100 * share:.0f}%, {products.flop / products_ms / 1e6:.0f} GFLOPS); "
          f"so the protocol's model work has a floor of {1e3 * share * model_s / learning_steps:.1f} ms "
          f"per env step", flush=True)  # fmt: skip
    return share * model_s / learning_steps


def update_floor(agent: MBPO, cfg: MBPOConfig, per_step: float, sac: float, model: float, ms_update: float,
                 learning_steps: int, model_floor_s: float, products_ms: float, flop: float, samples: int,
                 record: str) -> None:  # fmt: skip
    """The updates' floor (their matrix products alone at the run's sizes, ``products_ms``
    per update as timed through the protocol) plus the model's, against the measured env
    step; appended to ``record``."""
    from records import append_rows

    env = cfg.env
    g = cfg.gradient_steps
    updates_floor_s = g * products_ms / 1e3
    floor_s = updates_floor_s + model_floor_s
    ratio = per_step / floor_s
    print(f"{env}: the updates' products alone {products_ms:.2f} ms per update (timed {samples} times "
          f"through the protocol; the updates ran {ms_update:.2f} ms, {ms_update / products_ms:.2f}x), so "
          f"{updates_floor_s:.3f} s per env step at G = {g}, {floor_s:.3f} s with the model's: the step "
          f"is {ratio:.2f}x that floor ({per_step / updates_floor_s:.2f}x the updates' alone)",
          flush=True)  # fmt: skip
    speed = "; ".join(c.line(k) for k, c in agent.speed.items())
    row = dict(what=f"MBPO env step, {env}, speed protocol", figure=f"s per env step ({speed})",
               ms=f"{1e3 * per_step:.1f}", floor_ms=f"{1e3 * floor_s:.1f}", ratio=f"{ratio:.2f}",
               gflops=f"{flop / products_ms / 1e6:.0f}")  # fmt: skip
    settings = (f"1 000 random steps, {learning_steps} at G = {g}; SAC updates {100 * sac:.0f}%, "
                f"model {100 * model:.0f}%; floor: updates {1e3 * updates_floor_s:.1f} ms (timed through "
                f"the protocol) + model {1e3 * model_floor_s:.1f} ms")  # fmt: skip
    append_rows(record, [row], settings=settings, dtype="float32")


def run_sac(env: str, steps: int, seed: int, every: int, episodes: int, out: Path) -> dict[str, Any]:
    cfg = SACConfig(env=env, total_steps=steps, seed=seed, eval_every=every, eval_episodes=episodes,
                    compile=False)  # fmt: skip
    t0 = time.perf_counter()
    summary = SAC(cfg, out / f"sac_seed{seed}", quiet=True).train()
    return dict(steps=summary["eval_steps"], returns=summary["eval_returns"], wall_s=time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="InvertedPendulum-v5")
    p.add_argument("--steps", type=int, default=3000, help="MBPO env steps per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--gradient-steps", type=int, help="G (the env's default when omitted)")
    p.add_argument(
        "--rollout-schedule",
        type=int,
        nargs=4,
        metavar=("EA", "EB", "KA", "KB"),
        help="k's schedule (the env's default when omitted)",
    )
    p.add_argument("--model-train-freq", type=int, help="env steps between refits (the env's default)")
    p.add_argument("--model-stop-on", choices=STOP_ON, help="refits' early-stopping score (env default)")
    p.add_argument("--model-min-improvement", type=float, help="relative holdout gain that resets patience")
    p.add_argument(
        "--sac-results",
        type=Path,
        nargs="+",
        help="benchmarks/sac.py results.json files (or this script's results files) holding these seeds",
    )
    p.add_argument(
        "--mbpo-results",
        type=Path,
        nargs="+",
        help="judge the MBPO runs of earlier results files of this script instead of running MBPO",
    )
    p.add_argument("--sac-steps", type=int, help="run mbplan's SAC here for this many steps instead")
    p.add_argument("--sac-eval-every", type=int, default=1000)
    p.add_argument("--level", type=float, help="the return to reach (default: SAC's final, per seed)")
    p.add_argument("--tolerance", type=float, default=0.05, help="relative slack below the level")
    p.add_argument("--out", type=Path, default=Path("runs/bench_mbpo"))
    p.add_argument(
        "--speed",
        action="store_true",
        help="only time env steps on --env, at G = 20 unless --gradient-steps is given",
    )
    p.add_argument("--speed-steps", type=int, default=500)
    p.add_argument("--compile", action="store_true", help="the SAC update compiled")
    p.add_argument(
        "--defaults", action="store_true", help="with --speed: compile and bfloat16 left to auto (no flags)"
    )
    p.add_argument("--bfloat16", action="store_true", help="the SAC update's hidden products in bfloat16")
    p.add_argument(
        "--record", default=None, help="with --speed: the step and its floor, appended to this CSV"
    )
    args = p.parse_args()
    if args.speed:
        speed(
            args.env,
            args.speed_steps,
            args.seeds[0],
            args.out,
            compile=None if args.defaults else args.compile,
            bfloat16=None if args.defaults else args.bfloat16,
            record=args.record,
            gradient_steps=args.gradient_steps or 20,
        )
        return
    if args.sac_results is not None and args.sac_steps is not None:
        p.error("give one of --sac-results and --sac-steps, not both")
    if args.sac_results is None and args.sac_steps is None and args.level is None:
        p.error("give --sac-results or --sac-steps (the SAC runs to compare with), or --level for MBPO alone")

    sac_runs: dict[str, dict[int, dict[str, Any]]] = {}
    for path in args.sac_results or []:
        saved = json.loads(path.read_text())
        if saved["env"] != args.env:
            p.error(f"{path} holds {saved['env']}, not {args.env}")
        if "sac" in saved:  # an earlier results file of this script: {name: {seed: run}}
            for name, by_seed in saved["sac"].items():
                for seed in args.seeds:
                    if str(seed) in by_seed:
                        sac_runs.setdefault(name, {})[seed] = by_seed[str(seed)]
            continue
        for seed in args.seeds:  # benchmarks/sac.py's results.json: {seed: {name: run}}
            for name, run in saved["runs"].get(str(seed), {}).items():
                sac_runs.setdefault(f"SAC ({name})", {})[seed] = run
    missing = [s for s in args.seeds for runs in sac_runs.values() if s not in runs]
    if args.sac_results and missing:
        p.error(f"the SAC results hold no run for seeds {sorted(set(missing))}")
    runs_read: dict[str, Any] = {}  # seed -> MBPO run, all files together
    for path in args.mbpo_results or []:
        part = json.loads(path.read_text())
        if part["env"] != args.env:
            p.error(f"{path} holds {part['env']} runs, not {args.env}")
        runs_read.update(part["mbpo"])
    earlier = runs_read if args.mbpo_results else None
    if earlier is not None and any(str(s) not in earlier for s in args.seeds):
        p.error(
            f"{', '.join(map(str, args.mbpo_results))} hold no {args.env} MBPO runs for seeds {args.seeds}"
        )
    mbpo_runs: dict[int, dict[str, Any]] = {}
    for seed in args.seeds:
        if args.sac_steps is not None:
            run = run_sac(args.env, args.sac_steps, seed, args.sac_eval_every, args.eval_episodes, args.out)
            sac_runs.setdefault("SAC (mbplan)", {})[seed] = run
        if earlier is not None:
            mbpo_runs[seed] = earlier[str(seed)]
            continue
        mbpo_runs[seed] = run_mbpo(
            args.env, args.steps, seed, args.out, eval_every=args.eval_every,
            eval_episodes=args.eval_episodes, gradient_steps=args.gradient_steps,
            rollout_schedule=args.rollout_schedule, model_train_freq=args.model_train_freq,
            model_stop_on=args.model_stop_on, model_min_improvement=args.model_min_improvement,
            compile=args.compile, bfloat16=args.bfloat16,  # as measured: eager float32 unless asked
        )  # fmt: skip
        r = mbpo_runs[seed]
        print(f"seed {seed} MBPO: " + " ".join(f"{x:.1f}" for x in r["returns"])
              + f" | {r['s_per_env_step']:.3f} s/env step (G={r['gradient_steps']}, "
              f"model {100 * r['model_share']:.0f}%)", flush=True)  # fmt: skip

    levels = {
        s: float(np.mean([runs[s]["returns"][-1] for runs in sac_runs.values()])) if args.level is None
        else args.level
        for s in args.seeds
    }  # fmt: skip
    print(
        f"\nlevels (within {100 * args.tolerance:g}%): "
        + ", ".join(f"seed {s} {v:.1f}" for s, v in levels.items())
    )
    table: dict[str, list[int | None]] = {}
    for name, runs in [*sac_runs.items(), ("MBPO", mbpo_runs)]:
        table[name] = [
            first_reaching(runs[s]["steps"], runs[s]["returns"], levels[s], args.tolerance)
            for s in args.seeds
        ]
        print(f"  {name:13s}: steps to reach, seed by seed {table[name]}")
    mbpo_hits = [h for h in table["MBPO"] if h is not None]
    for name in sac_runs:
        hits = [h for h in table[name] if h is not None]
        if hits and len(mbpo_hits) == len(args.seeds):
            ratio = float(np.median(hits)) / float(np.median(mbpo_hits))
            print(f"  {name} median / MBPO median: {ratio:.1f}x fewer env steps for MBPO")
    per_step = [r["s_per_env_step"] for r in mbpo_runs.values()]
    print(f"MBPO seconds per env step (median over seeds): {np.median(per_step):.3f}")
    args.out.mkdir(parents=True, exist_ok=True)
    result = dict(
        env=args.env,
        levels=levels,
        tolerance=args.tolerance,
        sac=sac_runs,
        mbpo=mbpo_runs,
        steps_to_level=table,
    )
    (args.out / f"results_{args.env}.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
