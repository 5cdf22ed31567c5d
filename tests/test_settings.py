"""Settings are declared once: every option comes from a config field, and a bad value is
refused in the same words by the Python API and by the command line (one line, exit 2)."""

import argparse
import dataclasses
import math
import os
import subprocess
import sys

import pytest

from mbplan.agents import MBPOConfig, PETSConfig, PILCOConfig, SACConfig, agents
from mbplan.cli import UsageError, build_parser, main
from mbplan.plan import PlanConfig
from mbplan.planners import CEM, PLANNERS, make_planner
from mbplan.settings import SettingError, check_settings, field_docs, field_type, setting, spec_of

#: The options a command has besides its config's fields.
RUN_OPTIONS = {"help", "out", "resume", "quiet", "env_arg"}
CONFIGS = {"plan": PlanConfig, "pets": PETSConfig, "pilco": PILCOConfig, "sac": SACConfig, "mbpo": MBPOConfig}
ENVS = {"plan": "Pendulum-v1", "pets": "Pendulum-v1", "pilco": "Pendulum-v1", "sac": "Pendulum-v1",
        "mbpo": "Pendulum-v1"}  # fmt: skip


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    out = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out[name] = sub
                out.update(_subparsers(sub))
    return out


def _commands() -> dict[str, argparse.ArgumentParser]:
    subs = _subparsers(build_parser())
    return {name: subs[name] for name in CONFIGS}


def _argv(name: str) -> list[str]:
    return ["plan"] if name == "plan" else ["train", name]


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_every_option_is_a_config_field_and_every_field_an_option(name):
    parser, cls = _commands()[name], CONFIGS[name]
    dests = {a.dest for a in parser._actions} - RUN_OPTIONS
    fields = {f.name for f in dataclasses.fields(cls) if spec_of(f).cli and f.name != "env_kwargs"}
    assert dests == fields
    docs = field_docs(cls)
    for action in parser._actions:
        if action.dest in fields and action.option_strings != ["--float32"]:
            assert action.help and action.help.startswith(docs[action.dest].rstrip(".")[:30])
            assert action.default in (None, "auto")  # unset: the task's profile, then the dataclass


def test_the_help_reads_as_plain_text_and_float32_says_what_it_does():
    """No reST roles or double back-quotes reach --help; --float32 is described as itself."""
    for parser in _commands().values():
        for action in parser._actions:
            assert ":class:" not in (action.help or "") and "``" not in (action.help or "")
    helps = {a.option_strings[0]: a.help for a in _commands()["pets"]._actions if a.option_strings}
    assert "refitted with the dynamics: LearnedTask)" in helps["--reward"]
    assert helps["--float32"] == "float32 throughout, the same as --no-bfloat16"


def test_the_env_option_names_the_known_tasks():
    for parser in _commands().values():
        env = next(a for a in parser._actions if a.dest == "env")
        assert env.required and "mbplan/CartPoleSwingUp-v0" in env.help and "Hopper-v5" in env.help


def test_the_help_shows_the_dataclass_default():
    helps = {a.dest: a.help for a in _commands()["pets"]._actions}
    assert helps["horizon"] == "H (default: 25; a task's profile may set its own)"
    assert helps["elite_fraction"] == "CEM's K / N (default: 0.1)"  # no task's profile sets it


def _bad_values(cls, name):
    """Values the field's rules refuse: below its bound, above it, NaN, non-integral."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    kind, _, _ = field_type(cls, name)
    spec = spec_of(f)
    bad = ["nan"] if kind is float else ["2.5"]
    if spec.low is not None:
        bad.append(str(spec.low if spec.low_open else spec.low - 1))
    if spec.high is not None:
        bad.append(str(spec.high + 1))
    return bad


def _numeric_fields(cls):
    for f in dataclasses.fields(cls):
        kind, _, is_tuple = field_type(cls, f.name)
        if kind in (int, float) and spec_of(f).cli and f.name != "seed":
            yield f, kind, is_tuple


CASES = [
    (name, f.name, value)
    for name, cls in CONFIGS.items()
    for f, _kind, is_tuple in _numeric_fields(cls)
    if not is_tuple
    for value in _bad_values(cls, f.name)
]


@pytest.mark.parametrize("name, field, value", CASES)
def test_a_bad_number_is_refused_by_name_in_the_api_and_on_the_command_line(name, field, value, tmp_path):
    cls = CONFIGS[name]
    kind, _, _ = field_type(cls, field)
    try:
        api_value = kind(value)
    except ValueError:
        api_value = float(value)
    with pytest.raises(SettingError) as api:
        cls(**{"env": ENVS[name], field: api_value})
    assert api.value.args[0].startswith(f"{field} ")
    flag = spec_of(next(f for f in dataclasses.fields(cls) if f.name == field)).flag or field
    argv = [*_argv(name), "--env", ENVS[name], f"--{flag.replace('_', '-')}", value]
    with pytest.raises(UsageError) as cli:
        main([*argv, "--out", str(tmp_path / "x"), "--quiet"])
    assert cli.value.code == 2
    message = str(cli.value)
    if kind is int and not float(value).is_integer():
        assert message.startswith(f"argument --{flag.replace('_', '-')}: expected an integer")
    else:
        named = f"{field} (--{flag.replace('_', '-')})" if flag != field else field
        assert message == api.value.args[0].replace(field, named, 1) and "\n" not in message
    assert not (tmp_path / "x").exists()  # refused before any work


def test_tuple_settings_are_checked_element_by_element():
    with pytest.raises(SettingError, match="hidden must be an integer >= 1, got 0"):
        SACConfig(hidden=(256, 0))
    with pytest.raises(SettingError, match=r"rollout_schedule needs 4 values"):
        MBPOConfig(rollout_schedule=(1, 2, 3))
    with pytest.raises(SettingError, match=r"rollout_schedule's K_A, K_B must be >= 1"):
        MBPOConfig(rollout_schedule=(1, 2, 0, 1))
    assert MBPOConfig(rollout_schedule=[1, 2, 3, 4]).rollout_schedule == (1, 2, 3, 4)


def test_types_are_checked_and_json_numbers_coerced():
    with pytest.raises(SettingError, match="episodes must be an integer >= 1, got True"):
        PETSConfig(env="Pendulum-v1", episodes=True)
    with pytest.raises(SettingError, match="bfloat16 must be true or false"):
        PETSConfig(env="Pendulum-v1", bfloat16=1)
    with pytest.raises(SettingError, match="device must be cpu, cuda or cuda:N, got 'tpu'"):
        SACConfig(device="tpu")
    assert isinstance(PETSConfig(env="Pendulum-v1", horizon=5.0).horizon, int)  # from a JSON file
    assert SACConfig(device="cuda:1").device == "cuda:1"  # the format; whether it exists is the run's check


def test_a_cross_field_rule_is_one_line_too(tmp_path):
    with pytest.raises(UsageError, match=r"num_elites must be <= ensemble_size \(3\), got 5"):
        main(["train", "mbpo", "--env", "Pendulum-v1", "--ensemble-size", "3", "--num-elites", "5",
              "--out", str(tmp_path / "x")])  # fmt: skip
    with pytest.raises(UsageError, match="gradients autograd runs without compile"):
        main(["train", "sac", "--env", "Pendulum-v1", "--gradients", "autograd", "--compile",
              "--out", str(tmp_path / "y")])  # fmt: skip


def test_a_renamed_option_is_named_beside_its_field(tmp_path):
    with pytest.raises(UsageError, match=r"^total_steps \(--steps\) must be an integer >= 1, got 0$"):
        main(["train", "sac", "--env", "Pendulum-v1", "--steps", "0", "--out", str(tmp_path / "x")])


def test_the_console_script_prints_one_line_and_exits_2(tmp_path):
    bad = (["plan", "--env", "Pendulum-v1", "--temperature", "nan"], ["plan", "--env", "Pendulum-v1",
           "--samples", "0"], ["train", "pets", "--env", "Pendulum-v1", "--horizon", "x"],
           ["train", "pets", "--env", "Pendulum-v1", "--planner", "nope"])  # fmt: skip
    # started together: each process spends its time importing torch, one core each
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "mbplan.cli", *argv, "--out", str(tmp_path / f"x{i}")],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )  # fmt: skip
        for i, argv in enumerate(bad)
    ]
    for argv, proc in zip(bad, procs, strict=True):
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, (argv, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, (argv, err)
        assert not (tmp_path / f"x{bad.index(argv)}").exists(), argv  # refused before anything is written


def test_samples_zero_is_refused_not_replaced_by_the_default(tmp_path):
    # before: `args.samples or default` ran silently with 1 000 samples
    with pytest.raises(UsageError, match="samples must be an integer >= 1, got 0"):
        main(["plan", "--env", "Pendulum-v1", "--samples", "0", "--out", str(tmp_path / "x")])


def test_a_planner_added_to_the_registry_is_buildable_by_name_everywhere(tmp_path):
    class Narrow(CEM):
        """CEM with a narrow start, as a user might register one."""

    PLANNERS["narrow"] = Narrow
    try:
        from gymnasium.spaces import Box

        planner = make_planner("narrow", Box(-1.0, 1.0, (2,)), samples=30, iterations=2, noise_std=0.1)
        assert isinstance(planner, Narrow) and planner.iterations == 2
        assert PETSConfig(env="Pendulum-v1", planner="narrow").planner == "narrow"
        main(["plan", "--env", "Pendulum-v1", "--planner", "narrow", "--samples", "20", "--horizon", "5",
              "--max-steps", "3", "--out", str(tmp_path / "p"), "--quiet"])  # fmt: skip
    finally:
        del PLANNERS["narrow"]
    with pytest.raises(SettingError, match="planner must be one of cem, icem, mppi, random; got 'narrow'"):
        PETSConfig(env="Pendulum-v1", planner="narrow")


def test_field_docs_read_the_google_attributes_section():
    @dataclasses.dataclass
    class Toy:
        """A toy.

        Attributes:
            alpha: the first,
                on two lines.
            beta: ``code`` dropped.
        """

        alpha: int = setting(1, low=0)
        beta: float = 0.5

        def __post_init__(self) -> None:
            check_settings(self)

    assert field_docs(Toy) == {"alpha": "the first, on two lines.", "beta": "code dropped."}
    with pytest.raises(SettingError, match="alpha must be an integer >= 0, got -1"):
        Toy(alpha=-1)
    with pytest.raises(SettingError, match="beta must be a number, got inf"):
        Toy(beta=math.inf)
    assert field_docs(MBPOConfig)["total_steps"] == "env steps in all."  # inherited from SACConfig


def test_every_train_command_is_generated():
    assert {"pets", "pilco", "sac", "mbpo", "vmpc"} <= set(agents())
