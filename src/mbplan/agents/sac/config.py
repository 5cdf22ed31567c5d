"""SAC's settings."""

from __future__ import annotations

from dataclasses import dataclass

from mbplan.settings import SettingError, check_settings, device_setting, setting
from mbplan.speed import Choice, choose_bfloat16, choose_compile, sac_update_saving_s

#: How the update's gradients are made (:attr:`SACConfig.gradients`).
GRADIENTS = ("manual", "autograd")


@dataclass
class SACConfig:
    """SAC's settings; the defaults are Stable-Baselines3's.

    Attributes:
        env: any Gymnasium id with a Box action space, a task id, or module:attr.
        total_steps: env steps in all.
        seed: seeds the networks, the buffer, the action noise and the env resets.
        learning_starts: uniform random actions before the first update.
        batch_size: transitions per update.
        learning_rate: Adam's, for actor, critics and temperature.
        gamma: discount.
        tau: Polyak coefficient of the target critics.
        hidden: hidden layer sizes of actor and critics.
        buffer_size: replay capacity.
        gradient_steps: updates per env step.
        init_alpha: initial entropy temperature.
        target_entropy: the temperature's target; ``-dim(A)`` when None.
        eval_every: env steps between deterministic evaluations.
        eval_episodes: episodes per evaluation.
        max_steps: episode length (the env's limit when None).
        device: ``"cpu"`` or ``"cuda"``.
        compile: ``torch.compile`` the whole update as one graph (the same numbers to
            float rounding; ~15 s of compiling at the first update); unset (auto; None from Python): when
            the run's updates are expected to save more than that and a C++ compiler is
            present (mbplan.speed).
        bfloat16: the update's hidden-to-hidden products in bfloat16 (AMX on recent
            Intel CPUs; float32 accumulation, weights, Adam, sums and the first and last
            layers); with ``compile``, whose fusion absorbs the casts. Unset (auto; None from Python): on
            where the device runs bfloat16 natively (MBPO's default; SAC's is float32,
            the precision its match with Stable-Baselines3 was measured in).
        gradients: ``"manual"`` (the chain rule written out with a fused Adam step, the
            fast path) or ``"autograd"`` (autograd and ``torch.optim``: the reference,
            ~2x slower, without compile or bfloat16); the same numbers to float rounding.
        video: record episodes as MP4 and GIF in DIR/videos, the step and return on
            each frame, joined into videos/learning.mp4 at the end.
        video_every: record every N-th evaluation (its first episode) (and the last); about five over the run
            when None.
    """

    env: str = setting("Pendulum-v1", task=False)
    total_steps: int = setting(20_000, low=1, flag="steps")
    seed: int = setting(0, task=False)
    learning_starts: int = setting(100, low=0)
    batch_size: int = setting(256, low=1)
    learning_rate: float = setting(3e-4, low=0.0, low_open=True)
    gamma: float = setting(0.99, low=0.0, high=1.0)
    tau: float = setting(0.005, low=0.0, low_open=True, high=1.0)
    hidden: tuple[int, ...] = setting((256, 256), low=1)
    buffer_size: int = setting(1_000_000, low=1)
    gradient_steps: int = setting(1, low=1)
    init_alpha: float = setting(1.0, low=0.0, low_open=True)
    target_entropy: float | None = None
    eval_every: int = setting(1000, low=1)
    eval_episodes: int = setting(5, low=1)
    max_steps: int | None = setting(None, low=1)
    device: str = device_setting()
    compile: bool | None = None
    bfloat16: bool | None = False
    gradients: str = setting("manual", choices=GRADIENTS)
    video: bool = setting(False, task=False)
    video_every: int | None = setting(None, low=1, task=False)

    def __post_init__(self) -> None:
        check_settings(self)
        if self.gradients == "autograd" and (self.compile or self.bfloat16):
            raise SettingError(
                "gradients autograd runs without compile and bfloat16; drop them or use manual"
            )

    def updates(self) -> int:
        """The SAC updates the whole run takes: :meth:`updates_per_step` after each step
        from ``learning_starts`` on."""
        return max(0, self.total_steps - self.learning_starts) * self.updates_per_step()

    def updates_per_step(self) -> int:
        """The updates after each env step once learning runs: ``gradient_steps``."""
        return self.gradient_steps

    def speed(self) -> dict[str, Choice]:
        """``compile`` and ``bfloat16`` resolved (:mod:`mbplan.speed`): what each is, and why."""
        if self.gradients == "autograd":
            eager = Choice(False, "gradients autograd runs eager in float32")
            given = {"compile": self.compile, "bfloat16": self.bfloat16}
            return {k: eager if v is None else Choice(bool(v), "as given") for k, v in given.items()}
        bf16 = choose_bfloat16(self.bfloat16, self.device)
        n = self.updates()
        compile = choose_compile(
            self.compile,
            saving_s=sac_update_saving_s(n, bfloat16=bf16.value),
            kind="sac update",
            work=f"{n} updates",
            device=self.device,
        )
        return dict(compile=compile, bfloat16=bf16)
