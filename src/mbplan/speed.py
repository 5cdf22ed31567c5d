"""The speed settings a run takes when the user names none: compile and bfloat16, chosen
for this machine and this run, with the reason said.

A config's ``compile`` (and PETS's and MBPO's ``bfloat16``) defaults to ``None``, "auto".
Before a run starts, each agent (and ``mbplan plan``) resolves it here, once, to ``True``
or ``False``; the run's ``config.json`` records the value chosen and its ``run.json`` the
reason, and the command line says it in one line. ``True`` and ``False`` given by the
user are kept as they are (``--compile``, ``--no-compile``, ``--bfloat16``,
``--float32``).

- **compile** pays when the run is long enough: ``torch.compile`` costs seconds once per
  process (:data:`COMPILE_SECONDS`; inductor's on-disk cache, on by default, makes a
  second process's compile about a quarter of the first's) and saves a fixed amount per
  call. The saving per call is an estimate from the run's sizes, calibrated on this
  project's measurements (BENCHMARKS.md), so the choice is the same for the same settings
  on any machine, and a seeded run repeats. It also needs a C++ compiler on the CPU (and
  Triton on CUDA); without one the run is eager and the line says why.
- **bfloat16** (the networks' products in bfloat16 with float32 accumulation) pays where
  the hardware does it natively: AMX or AVX-512 BF16 on the CPU, or a CUDA device with
  bfloat16 support. Elsewhere it is emulated and slower, so the run stays in float32.
- **PETS's particles** (:func:`choose_particles`): the paper's 20 per sequence where the
  ensemble's products are fast (native bfloat16, or a GPU), one per member where a CPU
  multiplies them in float32, which is 4x less arithmetic at the same return (measured on
  Pendulum and the cart-pole swing-up, BENCHMARKS.md).
- **MBPO's updates per env step** (:func:`choose_gradient_steps`): MBPO's 20 where the
  products are fast; on a CPU that multiplies in float32, the count a task names for it,
  where its return was measured to hold (InvertedPendulum: the MBPO paper's own 10).

:class:`Compiled` is the fallback at run time: a ``torch.compile`` that fails (a broken
toolchain, an operator inductor cannot lower) runs the function eagerly from then on,
after one line saying why.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import torch

__all__ = [
    "COMPILE_SECONDS",
    "Choice",
    "Compiled",
    "announce",
    "lines",
    "bfloat16_hardware",
    "cpu_description",
    "cpu_kind",
    "choose_bfloat16",
    "choose_compile",
    "choose_particles",
    "choose_gradient_steps",
    "compiler_missing",
    "rollout_saving_s",
    "sac_update_saving_s",
]

#: What a first ``torch.compile`` is taken to cost, in seconds, per kind of work: the
#: whole-horizon rollout (Pendulum, H = 40: 19 s cold, 4.6 s with inductor's cache warm,
#: 2 CPU cores) and SAC's update (two passes and the Adam steps as one graph: ~10-15 s).
COMPILE_SECONDS: dict[str, float] = {"rollout": 10.0, "sac update": 15.0}


T = TypeVar("T", bool, int)


@dataclass(frozen=True)
class Choice(Generic[T]):
    """A speed setting's value and why it was chosen.

    Attributes:
        value: on or off (a count for :func:`choose_particles`).
        why: one clause for the run's line and ``run.json``, e.g.
            ``"auto: on, 2 000 plans save ~12 s against ~10 s of compiling"``.
    """

    value: T
    why: str

    @property
    def given(self) -> bool:
        """Whether the value was the user's (not left to auto)."""
        return self.why.startswith("as given")

    def line(self, name: str) -> str:
        """``"compile: on (why)"`` (``"particles: 5 (why)"`` for a count)."""
        shown = ("on" if self.value else "off") if isinstance(self.value, bool) else str(self.value)
        return f"{name}: {shown} ({self.why})"


def compiler_missing(device: str | torch.device = "cpu") -> str | None:
    """Why ``torch.compile`` cannot run here, or None when it can.

    Inductor builds CPU kernels with a C++ compiler (``$CXX``, else ``g++``, as its own
    builder looks) and CUDA kernels with Triton.
    """
    if torch.device(device).type == "cuda":
        return None if importlib.util.find_spec("triton") is not None else "Triton is not installed"
    names = [os.environ["CXX"]] if os.environ.get("CXX") else ["g++", "c++", "clang++"]
    if any(shutil.which(n) for n in names):
        return None
    return f"no C++ compiler ({' or '.join(names)}) on PATH"


def bfloat16_hardware(device: str | torch.device = "cpu") -> str | None:
    """What makes bfloat16 fast here (``"AMX"``, ``"AVX-512 BF16"``, ``"CUDA"``), or None."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return "CUDA" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else None
    cpu = getattr(torch, "cpu", None)
    if cpu is not None and getattr(cpu, "_is_amx_tile_supported", lambda: False)():
        return "AMX"
    if cpu is not None and getattr(cpu, "_is_avx512_bf16_supported", lambda: False)():
        return "AVX-512 BF16"
    return None


def cpu_kind() -> str:
    """The widest vector extension this CPU's products use: ``"AMX"``, ``"AVX-512"``,
    ``"AVX2"`` or what PyTorch reports (``"DEFAULT"``, ``"NEON"``, ...).

    Speed figures are only comparable within one kind (and, across vendors, one CPU
    model): the same command runs 2-3x apart between an AMX Xeon and an AVX2 EPYC.
    """
    if bfloat16_hardware("cpu") == "AMX":
        return "AMX"
    capability = torch.backends.cpu.get_cpu_capability()
    return {"AVX512": "AVX-512", "AVX2": "AVX2"}.get(capability, capability)


def cpu_description() -> dict[str, str]:
    """This CPU as a speed figure records it: model name, vendor family and model, and
    :func:`cpu_kind` (Linux's ``/proc/cpuinfo``; ``platform`` elsewhere).

    The family and model tell apart CPUs that share a model name: a 2-core "AMD EPYC"
    of family 23 model 1 (Zen 1, whose AVX2 products run as two 128-bit halves) multiplies
    float32 at 29-39 GFLOPS on 2 cores, one of family 25 (Zen 3) at 115-140 (BENCHMARKS.md).
    """
    import platform

    info: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "cpu family", "model") and key not in info:
                    info[key] = value.strip()
                if not line.strip() and info:
                    break
    except OSError:
        pass
    name = info.get("model name") or platform.processor() or platform.machine()
    return {
        "cpu": name,
        "cpu_family_model": f"{info.get('cpu family', '?')}/{info.get('model', '?')}",
        "cpu_kind": cpu_kind(),
        "threads": str(torch.get_num_threads()),
    }


def choose_bfloat16(value: bool | None, device: str | torch.device = "cpu") -> Choice[bool]:
    """bfloat16 as given, or (None) on where the hardware runs it natively.

    Forced on where the hardware has no native bfloat16, the choice says so (and so is
    announced): the products are then emulated, 14x slower than float32 in SAC's update
    on a 2-core AMD EPYC (239 against 17.4 ms at one thread, BENCHMARKS.md).
    """
    if value is not None:
        if value and bfloat16_hardware(device) is None:
            why = "as given, but this device has no native bfloat16 (AMX, AVX-512 BF16 or CUDA)"
            return Choice(True, f"{why}: its products are emulated, expect them slower than float32")
        return Choice(bool(value), "as given")
    hw = bfloat16_hardware(device)
    if hw is None:
        return Choice(False, "auto: this device has no native bfloat16 (AMX, AVX-512 BF16 or CUDA)")
    return Choice(True, f"auto: {hw} runs bfloat16 products natively")


def _count_by_products(
    value: int | None, fast: tuple[int, str], slow: tuple[int, str], device: str | torch.device
) -> Choice[int]:
    """A count as given, or (None) by what the device multiplies: ``fast = (count, whose)``
    where its products are fast (native bfloat16, :func:`bfloat16_hardware`, or a GPU),
    said as ``"auto: AMX multiplies fast, <whose>"``; ``slow = (count, why)`` on a CPU that
    multiplies in float32. PETS's particles and MBPO's updates per env step are chosen so."""
    if value is not None:
        return Choice(int(value), "as given")
    hw = bfloat16_hardware(device) or ("the GPU" if torch.device(device).type == "cuda" else None)
    if hw is not None:
        return Choice(fast[0], f"auto: {hw} multiplies fast, {fast[1]}")
    return Choice(*slow)


#: PETS's particles per sequence where the ensemble's products are fast (the PETS paper's).
PAPER_PARTICLES = 20


def choose_particles(value: int | None, members: int, device: str | torch.device = "cpu") -> Choice[int]:
    """PETS's particles per action sequence as given, or (None) by what the device multiplies.

    Where bfloat16 is native (AMX, AVX-512 BF16, CUDA) a run keeps the PETS paper's 20. On a
    CPU without it the ensemble's products run in float32, and at 20 particles they alone
    take ~0.48 s of each Pendulum planning step on a 2-core AVX2 EPYC (BENCHMARKS.md);
    there the run takes one particle per member (TS-inf still gives every member a
    trajectory, so the members' disagreement still reaches the cost), 4x less arithmetic
    with five members, with the same returns on three seeds of Pendulum-v1 and the
    cart-pole swing-up solved on 5 of 5 seeds, as early as at 20.

    Args:
        value: the setting (None: auto).
        members: the ensemble's members E.
        device: where the run computes.
    """
    why = f"auto: this CPU multiplies in float32, one per member (--particles {PAPER_PARTICLES}: the paper's)"
    fast = (PAPER_PARTICLES, "the PETS paper's count")
    return _count_by_products(value, fast, (min(PAPER_PARTICLES, members), why), device)


def choose_gradient_steps(
    value: int | None, default: int, float32: int | None, device: str | torch.device = "cpu"
) -> Choice[int]:
    """MBPO's SAC updates per env step (G) as given, or (None) by what the device multiplies.

    The updates' products are most of an MBPO step, so where a CPU multiplies them in
    float32 they set its time: on a 2-core AVX2 EPYC, 20 updates of InvertedPendulum's
    sizes take ~0.11 s per env step in products alone (BENCHMARKS.md). A task may name
    a smaller G for such a CPU (``float32_gradient_steps``), where its return was
    measured to hold at it; the run then takes that one. Elsewhere, and for a task that
    names none, the run keeps ``default``.

    Args:
        value: the setting (None: auto).
        default: MBPO's G where the products are fast.
        float32: the task's G on a CPU without native bfloat16 (None: ``default`` there too).
        device: where the run computes.
    """
    if float32 is None or float32 == default:
        slow = (default, f"auto: MBPO's {default}")
    else:
        why = (
            f"auto: this CPU multiplies in float32, the task's {float32} (--gradient-steps {default}: MBPO's)"
        )
        slow = (int(float32), why)
    return _count_by_products(value, (default, f"MBPO's {default}"), slow, device)


def choose_compile(
    value: bool | None,
    *,
    saving_s: float,
    kind: str,
    work: str,
    device: str | torch.device = "cpu",
) -> Choice[bool]:
    """``torch.compile`` as given, or (None) on when it is expected to pay.

    Given on where it cannot run or is not expected to pay, the choice says so (and so is
    announced), as :func:`choose_bfloat16` does for emulated bfloat16.

    Args:
        value: the setting (None: auto).
        saving_s: the seconds compiling is expected to save over the run.
        kind: a key of :data:`COMPILE_SECONDS`.
        work: the run's work in words, for the reason (``"2 000 plans"``).
        device: where the run computes.
    """
    missing = compiler_missing(device)
    cost = COMPILE_SECONDS[kind]
    if value is not None:
        if value and missing is not None:
            return Choice(True, f"as given, but {missing}: it will run eagerly after one line")
        if value and saving_s < cost:
            why = f"as given, but {work} save ~{saving_s:.0f} s against ~{cost:.0f} s of compiling"
            return Choice(True, f"{why}: expect the run slower than eager (--no-compile)")
        return Choice(bool(value), "as given")
    if missing is not None:
        return Choice(False, f"auto: {missing}, so eager")
    verdict = "on" if saving_s >= cost else "off"
    return Choice(
        saving_s >= cost,
        f"auto: {verdict}, {work} save ~{saving_s:.0f} s against ~{cost:.0f} s of compiling",
    )


def rollout_saving_s(*, rollouts: float, horizon: int, samples: int) -> float:
    """Seconds a compiled rollout saves over ``rollouts`` eager calls of ``samples x horizon``.

    Eager, every operation of a step pays its dispatch (~0.08 ms for the ~35 operations of
    a Pendulum step) and a pass over memory; compiled, the horizon is a few fused loops.
    Per step the saving is ~0.08 ms + 9 ns per sample, fitted to the eager-against-compiled
    scaling tables of BENCHMARKS.md (N 1 024-32 768, H 10-80, 2 CPU cores).
    """
    return rollouts * horizon * (0.08e-3 + 9e-9 * samples)


def sac_update_saving_s(updates: int, *, bfloat16: bool) -> float:
    """Seconds a compiled SAC update saves over ``updates`` eager ones (Hopper's sizes:
    5.45 ms eager, 4.41 compiled, 3.43 compiled with bfloat16 products; BENCHMARKS.md)."""
    return updates * (2.0e-3 if bfloat16 else 1.0e-3)


def say(line: str) -> None:
    """One line on standard error, prefixed ``mbplan:``."""
    print(f"mbplan: {line}", file=sys.stderr, flush=True)


def lines(choices: dict[str, Choice]) -> dict[str, str]:
    """Each setting's :meth:`Choice.line`, as a run's ``summary.json`` records them."""
    return {name: choice.line(name) for name, choice in choices.items()}


def announce(choices: dict[str, Choice], quiet: bool = False) -> None:
    """One line (:func:`say`) for each setting left to auto or given with a warning, unless ``quiet``."""
    for name, choice in choices.items():
        if choice.why != "as given" and not quiet:
            say(choice.line(name))


def _is_compile_error(exc: BaseException) -> bool:
    """An exception raised by the compiler stack (Dynamo, Inductor, its C++ build)."""
    return any(c.__module__.startswith(("torch._dynamo", "torch._inductor")) for c in type(exc).__mro__)


class Compiled:
    """``torch.compile(fn)`` that falls back to ``fn`` itself if compiling fails.

    The first call (and a call with new shapes) compiles. If that raises an error of the
    compiler stack, one line says so and every call from then on runs ``fn`` eagerly (the
    same numbers to float rounding). An error the function raises itself is raised as it
    is.

    Args:
        fn: the function.
        what: its name in the fallback line (``"the rollout"``).
    """

    def __init__(self, fn: Callable[..., Any], what: str) -> None:
        self.fn = fn
        self.what = what
        self._compiled: Callable[..., Any] | None = torch.compile(fn, dynamic=False)

    @property
    def active(self) -> bool:
        """Still compiled (False after a fallback)."""
        return self._compiled is not None

    def __call__(self, *args: Any) -> Any:
        if self._compiled is None:
            return self.fn(*args)
        try:
            out = self._compiled(*args)
        except Exception as e:
            if not _is_compile_error(e):
                raise
            root: BaseException = e  # the compiler's own error, under dynamo's wrapper
            while (inner := getattr(root, "inner_exception", None) or root.__cause__) is not None:
                root = inner
            first = (str(root).strip().splitlines() or [""])[0][:160]
            say(f"compiling {self.what} failed ({type(root).__name__}: {first}); running it eagerly")
            self._compiled = None
            return self.fn(*args)
        return out
