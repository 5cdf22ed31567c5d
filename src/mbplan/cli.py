"""The ``mbplan`` command line. All argument parsing lives here.

``mbplan plan``: closed-loop MPC in a real env, with the task's true equations or the
MuJoCo simulator itself as the model.
``mbplan demo``: the lecture's widgets and labs as pictures.
``mbplan lab``: the same widgets and labs as live pages in the browser.
``mbplan train pets``: PETS, learning a probabilistic ensemble and planning through it.
``mbplan train pilco``: PILCO, a GP model and an analytically optimised policy.
``mbplan train sac``: soft actor-critic, model-free, with Stable-Baselines3's defaults.
``mbplan train mbpo``: MBPO, SAC trained on short branched rollouts of an ensemble.
``mbplan train vmpc``: value-guided MPC, a learned value at the end of a short horizon.
``mbplan eval``: a trained run's controller played for more episodes; the run is not changed.
``mbplan sweep``: any of the above over seeds x settings, each run its own run folder.

Each command's settings are written once, in its config dataclass
(:class:`~mbplan.plan.PlanConfig`, ``PETSConfig``, ``PILCOConfig``, ``SACConfig``,
``MBPOConfig``): the options are generated from its fields (the field's doc is the
help, its default the default, its rules the check), so a new setting is one line
there. A bad value is refused by the dataclass, in the words the Python API uses, on
one line, with exit status 2; never a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any, NoReturn

import gymnasium as gym
import numpy as np
import torch

from mbplan.runs import RunDir, RunError
from mbplan.settings import field_docs, field_type, spec_of
from mbplan.tasks import TASKS


class UsageError(SystemExit):
    """A bad command line or setting: exit status 2 and the one-line message."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


class Parser(argparse.ArgumentParser):
    """argparse's parser whose errors are one line (no usage block) and exit 2."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see: {self.prog} --help)")


def _env_arg(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--env-arg needs KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _number(kind: type) -> Callable[[str], Any]:
    """An argparse type that parses ``kind`` (the dataclass checks the range)."""

    def parse(text: str) -> Any:
        try:
            return kind(text)
        except ValueError:
            noun = "an integer" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {noun}, got {text!r}") from None

    parse.__name__ = kind.__name__
    return parse


def _profiled(profile: str | None) -> set[str]:
    """Settings that some known task sets for ``profile`` (an agent's name, or ``"plan"``)."""
    if profile is None:
        return set()
    return {k for task in TASKS.values() for s in task.settings if s.agent == profile for k in s}


def _default_text(value: Any) -> str:
    if isinstance(value, tuple):
        return " ".join(str(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def add_settings(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    profile: str | None = None,
    defaults: dict[str, Any] | None = None,
) -> None:
    """An option per field of the config dataclass ``cls``.

    Every option's value is None unless given, so what is not given falls to the task's
    ``profile`` and then the dataclass default, as in the Python API. ``defaults``
    holds the command line's own defaults where they differ from the dataclass's
    (``--reward auto``).
    """
    docs = field_docs(cls)
    profiled = _profiled(profile)
    defaults = defaults or {}
    for f in dataclasses.fields(cls):
        spec = spec_of(f)
        if not spec.cli or f.name == "env_kwargs":
            continue
        flag = "--" + (spec.flag or f.name).replace("_", "-")
        kind, _optional, is_tuple = field_type(cls, f.name)
        help_text = docs.get(f.name, "").rstrip(".")
        kwargs: dict[str, Any] = dict(dest=f.name, default=defaults.get(f.name))
        if f.default is dataclasses.MISSING or f.name == "env":
            kwargs["required"] = True
            if f.name == "env":
                help_text += f"; mbplan's tasks: {', '.join(sorted(TASKS))}"
        else:
            shown = defaults.get(f.name, f.default)
            if shown is not None and kind is not bool:
                help_text += f" (default: {_default_text(shown)}"
                help_text += "; a task's profile may set its own)" if f.name in profiled else ")"
            elif f.name in profiled:
                help_text += " (a task's profile may set it)"
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif is_tuple:
            kwargs["type"] = _number(kind)
            kwargs["nargs"] = len(spec.metavar) if spec.metavar else "+"
            if spec.metavar:
                kwargs["metavar"] = spec.metavar
        elif kind in (int, float):
            kwargs["type"] = _number(kind)
            kwargs["metavar"] = (spec.flag or f.name).upper()
        allowed = spec.allowed()
        if allowed is not None:
            kwargs["metavar"] = "{" + ",".join(allowed) + "}"
        parser.add_argument(flag, help=help_text.replace("%", "%%"), **kwargs)
        if f.name == "bfloat16":  # the float32 path one plain flag away
            off = "float32 throughout, the same as --no-bfloat16"
            parser.add_argument("--float32", dest=f.name, action="store_false", default=None, help=off)


def settings_of(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The settings given on the command line (the fields of ``cls`` that are not None)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in vars(args).items() if k in names and v is not None}


def _run_options(p: argparse.ArgumentParser, command: str, resume: bool = True) -> None:
    p.add_argument("--out", type=Path, default=Path(f"runs/{command}"), help="run directory")
    if resume:
        p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar or per-episode lines")


def _agents() -> dict[str, Any]:
    """The agent registry (:mod:`mbplan.agents.registry`): mbplan's agents and the installed packages'."""
    from mbplan.agents import agents

    return agents()


def _profile(name: str, config_cls: type) -> str | None:
    """Whose task settings fill the config of agent ``name`` (None: the config takes no
    task's settings, as it has no ``for_env``)."""
    return name if callable(getattr(config_cls, "for_env", None)) else None


def build_parser() -> argparse.ArgumentParser:
    """The full ``mbplan`` parser."""
    from mbplan.demos import DEMOS
    from mbplan.plan import PlanConfig

    parser = Parser(prog="mbplan", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("sweep", help="one command over seeds x settings (mbplan sweep --help)", add_help=False)
    plan = sub.add_parser("plan", help="MPC with the true model (or the simulator) in the real env")
    add_settings(plan, PlanConfig, profile="plan")
    plan.add_argument(
        "--env-arg", type=_env_arg, action="append", default=[], help="KEY=VALUE env setting, e.g. push=1.0"
    )
    _run_options(plan, "plan", resume=False)

    demo = sub.add_parser("demo", help="draw the lecture's widgets and labs")
    demo.add_argument("name", choices=["all", *DEMOS], help="which demo ('all' for every one)")
    demo.add_argument("--out", type=Path, default=Path("runs/demos"), help="folder for the pictures")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--push", type=_number(float), help="mpc-vs-open-loop: highlighted push std")

    lab = sub.add_parser("lab", help="serve the lecture's widgets and labs as live pages in the browser")
    lab.add_argument("--host", default="127.0.0.1", help="address to listen on (default: this machine only)")
    lab.add_argument("--port", type=_port, default=5006, help="port (0 picks a free one; default: 5006)")
    lab.add_argument("--seed", type=int, default=0, help="seed of every page's planners and models")
    lab.add_argument("--no-browser", action="store_true", help="do not open a browser")
    lab.add_argument(
        "--cache", type=Path, help="folder for the trained models (default: ~/.cache/mbplan/lab)"
    )

    ev = sub.add_parser(
        "eval", help="play a trained run's controller for more episodes (the run is read, not changed)"
    )
    ev.add_argument("run", type=Path, help="the run folder (--out of mbplan train ALGO)")
    ev.add_argument("--episodes", type=_positive, default=5, help="episodes played (default: 5)")
    ev.add_argument(
        "--seed", type=_number(int), help="the first episode's start (default: the run's evaluation starts)"
    )
    ev.add_argument(
        "--num-envs",
        type=_positive,
        help="play the episodes this many at a time over Gymnasium's vector envs, each env's state "
        "planned in one call per step (MPC runs: pets, vmpc); each episode's controller seeded by its start",
    )
    ev.add_argument("--device", help="where the networks run (default: the run's own)")
    ev.add_argument("--quiet", action="store_true", help="only the summary line")

    train = sub.add_parser("train", help="model-based learning loops (the agent registry's)")
    algos = train.add_subparsers(dest="algo", required=True)
    for name, agent in sorted(_agents().items()):
        p = algos.add_parser(name, help=agent.help)
        add_settings(
            p, agent.config_class, profile=_profile(name, agent.config_class), defaults=agent.cli_defaults
        )
        _run_options(p, name)
    return parser


def _check_device(device: str) -> str:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError("--device cuda asked for, but torch sees no CUDA device")
    return device


def _named(message: str, cls: type) -> str:
    """``message`` with the option's name beside a field whose option is named otherwise."""
    for f in dataclasses.fields(cls):
        flag = spec_of(f).flag
        if flag and message.startswith(f"{f.name} "):
            return f"{f.name} (--{flag.replace('_', '-')}){message[len(f.name) :]}"
    return message


def _make_config(cls: Any, settings: dict[str, Any], profile: str | None) -> Any:
    """The config of a command line's settings, the task's profile filling the rest."""
    try:
        return cls.for_env(settings.pop("env"), **settings) if profile else cls(**settings)
    except (ValueError, TypeError) as err:
        raise UsageError(_named(str(err), cls)) from None


def run_train(args: argparse.Namespace) -> dict[str, Any]:
    """Run ``mbplan train ALGO``; returns the summary."""
    agent = _agents()[args.algo]
    cls = agent.config_class
    settings = settings_of(args, cls)
    profile = _profile(args.algo, cls)
    if profile is None and "env" in settings:
        settings["env"] = _env_id(settings["env"])
    config = _make_config(cls, settings, profile)
    _check_device(getattr(config, "device", "cpu"))
    try:
        summary: dict[str, Any] = agent(config, args.out, quiet=args.quiet).train(resume=args.resume)
    except (ValueError, ImportError, gym.error.Error) as err:
        raise UsageError(str(err)) from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    if not args.quiet:
        print(f"{agent.report(summary)}; results in {args.out}")
    return summary


def _env_id(env: str) -> str:
    """The task id of ``--env`` (a ``module:attr`` reference is imported and registered)."""
    if ":" not in env:
        return env
    from mbplan.tasks import make_task

    try:
        return make_task(env).env_id
    except ValueError as err:
        raise UsageError(str(err)) from None


def run_demo_command(args: argparse.Namespace) -> list[Any]:
    """Run ``mbplan demo``: draw, then print each picture's path and explanation."""
    from mbplan.demos import run_demo

    if args.push is not None and args.name != "mpc-vs-open-loop":
        raise UsageError("--push belongs to the mpc-vs-open-loop demo")
    if args.push is not None and not (math.isfinite(args.push) and args.push >= 0):
        raise UsageError(f"push must be a number >= 0, got {args.push}")
    kwargs = {"push": args.push} if args.push is not None else {}
    try:
        RunDir(args.out).claim("demo", reuse=True)  # demos redraw the same pictures into their own folder
    except RunError as err:
        raise UsageError(str(err)) from None
    t0 = time.perf_counter()
    demos = run_demo(args.name, args.out, seed=args.seed, **kwargs)
    for d in demos:
        print(f"\n== {d.name}: {', '.join(str(p) for p in d.paths)}\n{d.explanation}")
    print(f"\n{len(demos)} demo(s) drawn in {time.perf_counter() - t0:.1f} s into {args.out}")
    return demos


def run_plan_command(args: argparse.Namespace) -> dict[str, Any]:
    """Run ``mbplan plan``; returns the summary it writes."""
    from mbplan.plan import PlanConfig, run_plan

    try:
        config = PlanConfig(**settings_of(args, PlanConfig), env_kwargs=dict(args.env_arg))
        _check_device(config.device)
        return run_plan(config, args.out, quiet=args.quiet)
    except (ValueError, TypeError, gym.error.Error) as err:
        raise UsageError(str(err)) from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None


def sweep_parser() -> Parser:
    """The parser of ``mbplan sweep`` (its own options; the run's command follows ``--``)."""
    p = Parser(
        prog="mbplan sweep",
        description="one mbplan command over seeds x settings, each run its own run folder: "
        "mbplan sweep --out DIR --seeds 0 1 2 --set horizon=15,25 -- train pets --env ENV --episodes 10",
    )
    p.add_argument(
        "--out", type=Path, required=True, help="the sweep's folder (runs/, sweep.csv, sweep.md, curves.png)"
    )
    p.add_argument("--seeds", type=_number(int), nargs="+", default=[0], help="seeds of every setting (0)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=V1,V2",
                   help="a setting of the command and its values (repeatable; env=A,B: envs)")  # fmt: skip
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: worker processes on this machine; ray: Ray tasks (pip install 'mbplan[ray]')",
    )
    p.add_argument(
        "--address", help="ray: the cluster to join (e.g. auto, ray://HOST:10001); none: a local instance"
    )
    p.add_argument("--gpus", type=_number(float), default=0.0, help="ray: GPUs each run declares (0)")
    p.add_argument("--workers", type=_number(int), help="local: runs at a time (cores / threads)")
    p.add_argument(
        "--threads", type=_number(int), help="torch threads per run (1; workers x threads <= cores)"
    )
    p.add_argument(
        "--report", action="store_true", help="only redraw sweep.csv, sweep.md, curves.png from --out"
    )
    p.add_argument("--quiet", action="store_true", help="no line per run and no bar")
    return p


def run_sweep_command(argv: Sequence[str]) -> list[Any]:
    """Run ``mbplan sweep [options] -- COMMAND``; returns the outcomes (or report rows)."""
    from mbplan.sweep import Sweep, SweepError, report

    argv = list(argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    args = sweep_parser().parse_args(argv[:cut])
    if args.report:
        return report(args.out)
    command = argv[cut + 1 :]
    sweep = Sweep(
        command,
        args.out,
        list(args.seeds),
        list(args.set),
        args.workers,
        args.threads,
        args.quiet,
        backend=args.backend,
        address=args.address,
        gpus=args.gpus,
        validate=partial(_parses, build_parser()),
    )
    try:
        outcomes = sweep.run()
    except SweepError as err:
        raise UsageError(str(err)) from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    failed = [o for o in outcomes if o.status == "failed"]
    if not args.quiet:
        print(
            f"{len(outcomes) - len(failed)} of {len(outcomes)} runs finished; report in {args.out}/sweep.md"
        )
    return outcomes


def _parses(parser: argparse.ArgumentParser, argv: list[str]) -> None:
    """Check a command line against the ``mbplan`` parser (a sweep's validator).

    Raises:
        ValueError: the parser's one-line complaint.
    """
    try:
        parser.parse_args(argv)
    except UsageError as err:
        raise ValueError(str(err)) from None


def run_lab_command(args: argparse.Namespace) -> None:
    """Run ``mbplan lab`` until Ctrl-C; a missing Bokeh or a busy port is one line."""
    from mbplan.lab import serve

    try:
        serve(args.host, args.port, open_browser=not args.no_browser, cache_dir=args.cache, seed=args.seed)
    except RuntimeError as err:
        raise UsageError(str(err)) from None
    except OSError as err:
        raise UsageError(f"cannot listen on {args.host}:{args.port}: {err.strerror or err}") from None


def _positive(text: str) -> int:
    value = _number(int)(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return int(value)


def run_eval_command(args: argparse.Namespace) -> dict[str, Any]:
    """Run ``mbplan eval``: load the run read-only, play, print; returns the figures."""
    from mbplan.agents import load_trained

    device = _check_device(args.device) if args.device else None
    try:
        agent = load_trained(args.run, device=device)
        command = agent.command  # the run.json command load_trained chose the agent by
        if not args.quiet:
            print(f"{args.run}: `mbplan {command}` at {agent.progress_text()}", flush=True)
        returns, lengths = [], []
        if args.num_envs is not None and not agent.plays_vector_envs:
            vector = ", ".join(f"`train {n}`" for n, a in sorted(_agents().items()) if a.plays_vector_envs)
            raise UsageError(
                f"--num-envs: `mbplan {command}` runs play one episode at a time (vector envs play "
                f"{vector} runs)"
            )
        more = {} if args.num_envs is None else {"num_envs": args.num_envs}
        for i, ep in enumerate(agent.play_episodes(args.episodes, args.seed, **more)):
            returns.append(ep.total)
            lengths.append(len(ep.rewards))
            if not args.quiet:
                end = "terminated" if ep.terminated else "time limit"
                print(f"episode {i}: return {ep.total:.1f}, {len(ep.rewards)} steps ({end})", flush=True)
    except (RunError, ValueError, gym.error.Error) as err:
        raise UsageError(str(err)) from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    r = np.asarray(returns)
    print(
        f"{len(r)} episodes: mean return {r.mean():.1f}, median {np.median(r):.1f}, "
        f"min {r.min():.1f}, max {r.max():.1f}; mean length {np.mean(lengths):.0f} steps"
    )
    return dict(returns=returns, lengths=lengths, command=command, trained_for=agent.progress_text())


def _port(text: str) -> int:
    value = _number(int)(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is in [0, 65535], got {value}")
    return value


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["sweep"]:
        outcomes = run_sweep_command(argv[1:])
        return 1 if any(getattr(o, "status", "") == "failed" for o in outcomes) else 0
    args = build_parser().parse_args(argv)
    if args.command == "plan":
        run_plan_command(args)
    elif args.command == "demo":
        run_demo_command(args)
    elif args.command == "lab":
        run_lab_command(args)
    elif args.command == "eval":
        run_eval_command(args)
    else:
        run_train(args)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mbplan`` console script; a bad input exits 2 with one line."""
    from mbplan.sweep import die_with_parent

    die_with_parent()  # a sweep's run (MBPLAN_SWEEP_PID set) ends with its sweep; elsewhere a no-op
    try:
        return _main(argv)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        raise


if __name__ == "__main__":
    sys.exit(main())
