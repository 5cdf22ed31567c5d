"""Speed settings left to auto: compile and bfloat16 chosen per machine and per run, said why,
recorded, kept on resume, and a failing compile falls back to eager."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest
import torch

from mbplan import speed
from mbplan.agents.mbpo import MBPO, MBPOConfig
from mbplan.agents.pets import PETS, PETSConfig
from mbplan.agents.sac import SACConfig
from mbplan.runs import RunError
from mbplan.speed import (
    Choice,
    Compiled,
    choose_bfloat16,
    choose_compile,
    choose_gradient_steps,
    choose_particles,
    rollout_saving_s,
)

from .agents.test_mbpo import SMALL
from .agents.test_pets import TINY


def test_a_given_value_is_kept_whatever_the_machine(monkeypatch):
    import mbplan.speed as speed

    monkeypatch.setenv("PATH", "/nonexistent")
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": "AMX")
    for value in (True, False):
        assert choose_bfloat16(value) == Choice(value, "as given")
    assert choose_compile(False, saving_s=0.0, kind="rollout", work="1 plan") == Choice(False, "as given")
    # compile forced where there is no compiler stays on (it falls back at run time), and says so
    forced_compile = choose_compile(True, saving_s=1e6, kind="rollout", work="1 plan")
    assert forced_compile.value and forced_compile.given and "no C++ compiler" in forced_compile.why
    # bfloat16 forced where it is emulated stays on, and says what that costs
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": None)
    forced = choose_bfloat16(True)
    assert forced.value and forced.given and "emulated, expect them slower than float32" in forced.why
    assert choose_bfloat16(False) == Choice(False, "as given")


def test_compile_given_where_it_does_not_repay_says_so_in_one_line(capsys):
    if speed.compiler_missing() is not None:
        pytest.skip("no C++ compiler here")
    slow = choose_compile(True, saving_s=1.0, kind="rollout", work="200 plans")
    assert slow.value and slow.given
    assert slow.why == (
        "as given, but 200 plans save ~1 s against ~10 s of compiling: "
        "expect the run slower than eager (--no-compile)"
    )
    assert choose_compile(True, saving_s=1e3, kind="rollout", work="9 000 plans") == Choice(True, "as given")
    speed.announce({"compile": slow, "bfloat16": Choice(False, "as given")})
    err = capsys.readouterr().err.splitlines()
    assert err == [f"mbplan: compile: on ({slow.why})"]


def test_auto_compiles_only_a_run_long_enough_to_repay_it():
    def choice(plans: int) -> Choice:
        saving = rollout_saving_s(rollouts=plans, horizon=40, samples=8192)
        return choose_compile(None, saving_s=saving, kind="rollout", work=f"{plans} plans")

    short, long = choice(200), choice(2000)  # one Pendulum episode; ten
    assert not short.value and long.value
    assert short.why.startswith("auto: off, 200 plans save ~1 s") and "compiling" in short.why
    assert long.why.startswith("auto: on, 2000 plans save ~")
    assert choice(2000) == long  # the same settings choose the same on every call


def test_auto_without_a_cxx_compiler_runs_eager_and_says_so(monkeypatch):
    monkeypatch.setenv("CXX", "/nonexistent/g++")
    c = choose_compile(None, saving_s=1e6, kind="sac update", work="1e9 updates")
    assert c == Choice(False, "auto: no C++ compiler (/nonexistent/g++) on PATH, so eager")
    monkeypatch.delenv("CXX")
    monkeypatch.setenv("PATH", "/nonexistent")
    assert (
        "no C++ compiler (g++ or c++ or clang++)"
        in choose_compile(None, saving_s=1e6, kind="rollout", work="x").why
    )


def test_bfloat16_auto_follows_the_hardware(monkeypatch):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert choose_bfloat16(None) == Choice(
        False, "auto: this device has no native bfloat16 (AMX, AVX-512 BF16 or CUDA)"
    )
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    assert choose_bfloat16(None) == Choice(True, "auto: AVX-512 BF16 runs bfloat16 products natively")
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert choose_bfloat16(None).why == "auto: AMX runs bfloat16 products natively"


def test_sac_and_mbpo_settle_auto_from_their_updates(monkeypatch):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    short = SACConfig(total_steps=600, learning_starts=100).speed()  # 500 updates
    assert short["compile"].value is False and "500 updates" in short["compile"].why
    assert short["bfloat16"] == Choice(False, "as given")  # SAC's own default is float32
    mbpo = MBPOConfig(env="Pendulum-v1", total_steps=3000, learning_starts=250, gradient_steps=30).speed()
    assert mbpo["compile"].value and "82500 updates" in mbpo["compile"].why
    assert mbpo["bfloat16"].value and mbpo["bfloat16"].why.startswith("auto: AMX")
    manual = MBPOConfig(env="Pendulum-v1", gradients="autograd").speed()
    assert (
        manual["compile"] == manual["bfloat16"] == Choice(False, "gradients autograd runs eager in float32")
    )
    assert SACConfig(gradients="autograd", compile=False).speed()["compile"] == Choice(False, "as given")


def _fails_to_compile(monkeypatch):
    def backend(gm, example_inputs):
        raise RuntimeError("no toolchain")

    real = torch.compile
    monkeypatch.setattr(
        speed.torch, "compile", lambda fn, dynamic: real(fn, backend=backend, dynamic=dynamic)
    )


def test_a_compile_that_fails_runs_eagerly_after_one_line(monkeypatch, capsys):
    _fails_to_compile(monkeypatch)
    torch._dynamo.reset()
    fn = Compiled(lambda x: torch.sin(x) * 2.0, "the rollout")
    x = torch.linspace(0, 1, 7)
    assert torch.equal(fn(x), torch.sin(x) * 2.0)
    assert not fn.active
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mbplan: compiling the rollout failed (")
    assert err[0].endswith("running it eagerly") and "no toolchain" in err[0]
    assert torch.equal(fn(x), torch.sin(x) * 2.0) and capsys.readouterr().err == ""  # said once


def test_the_functions_own_error_is_not_taken_for_a_compile_failure():
    def bad(x):
        raise ValueError("wrong shape (3,)")

    with pytest.raises(ValueError, match="wrong shape"):
        Compiled(bad, "the rollout")(torch.zeros(3))


def test_pets_records_its_choice_and_a_resume_keeps_it(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    cfg = PETSConfig.for_env("Pendulum-v1", **{**TINY, "max_steps": 10, "episodes": 2, "bfloat16": False})
    PETS(cfg, tmp_path / "run", quiet=True).train()
    assert json.loads((tmp_path / "run" / "config.json").read_text())["bfloat16"] is False
    auto = PETSConfig.for_env("Pendulum-v1", **{**TINY, "max_steps": 10, "episodes": 3})
    assert auto.bfloat16 is None
    fresh = PETS(auto, tmp_path / "other", quiet=True)
    assert fresh.config.bfloat16 is True and fresh.ensemble.inference_dtype == torch.bfloat16
    resumed = PETS(auto, tmp_path / "run", quiet=True)
    summary = resumed.train(resume=True)  # auto is not a changed setting: the run keeps float32
    assert resumed.config.bfloat16 is False and resumed.ensemble.inference_dtype is None
    assert summary["speed"] == {
        "bfloat16": "bfloat16: off (auto: as the run was started)",
        "particles": "particles: 4 (as given)",
    }
    assert json.loads((tmp_path / "run" / "config.json").read_text())["bfloat16"] is False


def test_the_cpu_is_named_by_its_widest_products(monkeypatch):
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": None)
    for capability, kind in (("AVX2", "AVX2"), ("AVX512", "AVX-512"), ("DEFAULT", "DEFAULT")):
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda c=capability: c)
        assert speed.cpu_kind() == kind
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": "AMX")
    assert speed.cpu_kind() == "AMX"
    described = speed.cpu_description()
    assert set(described) == {"cpu", "cpu_family_model", "cpu_kind", "threads"}
    assert described["cpu_kind"] == "AMX" and described["threads"] == str(torch.get_num_threads())


def test_particles_auto_follow_what_the_device_multiplies(monkeypatch):
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": None)
    assert choose_particles(None, members=5) == Choice(
        5, "auto: this CPU multiplies in float32, one per member (--particles 20: the paper's)"
    )
    assert choose_particles(None, members=40).value == 20  # never more than the paper's
    assert choose_particles(7, members=5) == Choice(7, "as given")
    assert choose_particles(None, members=5).line("particles").startswith("particles: 5 (auto: ")
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": "AMX")
    assert choose_particles(None, members=5) == Choice(
        20, "auto: AMX multiplies fast, the PETS paper's count"
    )
    assert choose_particles(3, members=5) == Choice(3, "as given")


def test_mbpo_updates_auto_follow_what_the_device_multiplies(monkeypatch):
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": None)
    assert choose_gradient_steps(None, 20, 10) == Choice(
        10, "auto: this CPU multiplies in float32, the task's 10 (--gradient-steps 20: MBPO's)"
    )
    assert choose_gradient_steps(None, 20, None) == Choice(20, "auto: MBPO's 20")
    assert choose_gradient_steps(None, 20, 20) == Choice(20, "auto: MBPO's 20")
    assert choose_gradient_steps(30, 20, 10) == Choice(30, "as given")
    # a GPU multiplies fast whatever its bfloat16 (the particles' rule too)
    assert choose_gradient_steps(None, 20, 10, "cuda") == Choice(
        20, "auto: the GPU multiplies fast, MBPO's 20"
    )
    assert choose_particles(None, members=5, device="cuda").value == 20
    # the run's compile counts its updates at the G it takes
    ip = MBPOConfig.for_env("InvertedPendulum-v5", total_steps=5000).speed()
    assert ip["gradient_steps"].value == 10 and "45000 updates" in ip["compile"].why
    assert MBPOConfig.for_env("InvertedPendulum-v5", total_steps=5000).updates() == 45000
    assert MBPOConfig.for_env("Hopper-v5").speed()["gradient_steps"].value == 20
    given = MBPOConfig.for_env("InvertedPendulum-v5", total_steps=5000, gradient_steps=20).speed()
    assert given["gradient_steps"] == Choice(20, "as given") and "90000 updates" in given["compile"].why
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": "AMX")
    assert choose_gradient_steps(None, 20, 10) == Choice(20, "auto: AMX multiplies fast, MBPO's 20")
    assert MBPOConfig.for_env("InvertedPendulum-v5").speed()["gradient_steps"].value == 20


def test_mbpo_updates_auto_are_taken_recorded_and_kept_on_resume(tmp_path, monkeypatch):
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": None)
    small = {**SMALL, "total_steps": 150, "gradient_steps": None, "float32_gradient_steps": 3}
    cfg = MBPOConfig(env="Pendulum-v1", **small)  # the task's G (30) left out: auto
    first = MBPO(cfg, tmp_path / "run", quiet=True)
    assert first.config.gradient_steps == 3
    updates = []
    real_update = first.learner.update
    first.learner.update = lambda batch: (updates.append(len(batch)), real_update(batch))[1]  # type: ignore[method-assign]
    first.train()
    assert len(updates) == 3 * 51  # 3 updates on each learning step, steps 100 to 150
    assert json.loads((tmp_path / "run" / "config.json").read_text())["gradient_steps"] == 3
    # resumed where the hardware multiplies fast: the run keeps its 3, whatever the float32 count
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": "AMX")
    more = dataclasses.replace(cfg, total_steps=300, bfloat16=False, float32_gradient_steps=4)
    assert MBPO(more, tmp_path / "other", quiet=True).config.gradient_steps == 20
    resumed = MBPO(more, tmp_path / "run", quiet=True)
    summary = resumed.train(resume=True)
    assert resumed.config.gradient_steps == 3
    assert summary["speed"]["gradient_steps"] == "gradient_steps: 3 (auto: as the run was started)"
    assert summary["env_steps"] == 300
    # given on resume, a different count is a changed setting
    with pytest.raises(RunError, match="gradient_steps"):
        MBPO(
            dataclasses.replace(more, total_steps=450, gradient_steps=5), tmp_path / "run", quiet=True
        ).train(resume=True)


def test_pets_particles_auto_is_recorded_and_a_resume_keeps_them(tmp_path, monkeypatch):
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": None)
    tiny = {k: v for k, v in TINY.items() if k != "particles"}
    cfg = PETSConfig.for_env("Pendulum-v1", **{**tiny, "max_steps": 10, "episodes": 2, "ensemble_size": 3})
    assert cfg.particles is None  # auto
    first = PETS(cfg, tmp_path / "run", quiet=True)
    assert first.config.particles == first.sampler.num_particles == 3  # one per member on float32
    first.train()
    assert json.loads((tmp_path / "run" / "config.json").read_text())["particles"] == 3
    # the same run resumed where the hardware multiplies fast keeps its 3 particles
    monkeypatch.setattr(speed, "bfloat16_hardware", lambda device="cpu": "AMX")
    more = dataclasses.replace(cfg, episodes=3, bfloat16=False)
    assert PETS(more, tmp_path / "other", quiet=True).config.particles == 20
    resumed = PETS(more, tmp_path / "run", quiet=True)
    summary = resumed.train(resume=True)
    assert resumed.config.particles == resumed.sampler.num_particles == 3
    assert summary["speed"]["particles"] == "particles: 3 (auto: as the run was started)"
    assert summary["cpu"] == speed.cpu_description()  # the CPU the times were measured on
    assert summary["episodes"] == 3
    # given on resume, a different count is a changed setting
    with pytest.raises(RunError, match="particles"):
        PETS(dataclasses.replace(more, episodes=4, particles=5), tmp_path / "run", quiet=True).train(
            resume=True
        )


def test_plan_says_and_records_what_auto_chose(tmp_path):
    def plan(out, *flags):
        cmd = [sys.executable, "-m", "mbplan.cli", "plan", "--env", "Pendulum-v1", "--max-steps", "3"]
        return subprocess.run(
            [*cmd, "--samples", "16", "--horizon", "4", "--out", str(out), *flags],
            capture_output=True,
            text=True,
            check=True,
        )

    auto = plan(tmp_path / "auto")
    line = "mbplan: compile: off (auto: off, 3 plans save ~0 s against ~10 s of compiling)"
    assert line in auto.stderr.splitlines()
    assert json.loads((tmp_path / "auto" / "config.json").read_text())["compile"] is False
    summary = json.loads((tmp_path / "auto" / "summary.json").read_text())
    assert summary["speed"]["compile"] == line.removeprefix("mbplan: ")
    assert summary["cpu"]["cpu_kind"] == speed.cpu_kind() and summary["cpu"]["cpu"]
    given = plan(tmp_path / "given", "--no-compile")
    assert "compile" not in given.stderr
    assert json.loads((tmp_path / "given" / "summary.json").read_text())["speed"]["compile"] == (
        "compile: off (as given)"
    )


def test_float32_and_no_compile_are_one_flag_away(tmp_path):
    from mbplan.cli import main

    from .test_cli import TINY_PETS

    main(
        [
            "train",
            "pets",
            "--env",
            "Pendulum-v1",
            *TINY_PETS,
            "--float32",
            "--out",
            str(tmp_path / "a"),
            "--quiet",
        ]
    )
    assert json.loads((tmp_path / "a" / "config.json").read_text())["bfloat16"] is False
    parser_defaults = PETSConfig(env="Pendulum-v1")
    assert parser_defaults.bfloat16 is None and parser_defaults.planner == "icem"
    assert parser_defaults.population == 200
