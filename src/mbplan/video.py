"""Episode videos: the env's own frames, annotated, written as MP4 and GIF.

A run records an episode by making its env with ``render_mode="rgb_array"`` and asking
for a frame after every step (so a video of ``T`` steps has ``T`` frames). MuJoCo envs
render headless through OpenGL: :func:`choose_gl` picks the backend (``MUJOCO_GL``
when the user set it, else EGL, then OSMesa, each tried in a child process so a failed
try leaves this process clean). mbplan's own envs draw themselves with Pillow
(their ``render()``: :mod:`mbplan.tasks.drawing`), Gymnasium's classic-control envs with pygame.

Each recorded episode becomes ``videos/<name>.mp4`` (H.264 through PyAV, the optional
``video`` extra) and ``videos/<name>.gif`` (Pillow: smaller, for a README), with the
episode's label, step and running return written on each frame; a training run also
joins its clips into ``videos/learning.mp4`` and ``videos/learning.gif`` so the
learning can be watched from start to end. Where no renderer or writer is available
the run goes on and says so in one line.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from functools import cache
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

#: The OpenGL backends tried for MuJoCo when ``MUJOCO_GL`` is not set and there is no display.
HEADLESS_GL = ("egl", "osmesa")
#: GIF frames are at most this wide (pixels) and this many per second.
GIF_WIDTH, GIF_FPS = 240, 10

_PROBE = "from mujoco.{0} import GLContext; c = GLContext(8, 8); c.make_current(); c.free()"


def _probe(backend: str) -> str | None:
    """None when MuJoCo can open an OpenGL context with ``backend``, else why not."""
    if backend not in ("egl", "osmesa", "glfw"):
        return f"MUJOCO_GL={backend!r} is not one of egl, osmesa, glfw"
    env = {**os.environ, "MUJOCO_GL": backend}
    if backend in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = backend
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE.format(backend)],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        return str(err)
    if done.returncode == 0:
        return None
    lines = [ln for ln in done.stderr.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit status {done.returncode}"


@cache
def choose_gl() -> tuple[str | None, str]:
    """The OpenGL backend MuJoCo renders with in this process, set in ``MUJOCO_GL``.

    Returns:
        ``(backend, "")`` when one works, else ``(None, why)`` naming each try.
    """
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        candidates: tuple[str, ...] = (chosen.lower(),)
    elif os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        candidates = ("glfw", *HEADLESS_GL)
    else:
        candidates = HEADLESS_GL
    failures = []
    for backend in candidates:
        why = _probe(backend)
        if why is None:
            os.environ["MUJOCO_GL"] = backend
            if backend in HEADLESS_GL:
                os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend, ""
        failures.append(f"{backend}: {why}")
    return None, "; ".join(failures)


def is_mujoco(env: gym.Env) -> bool:
    """Whether ``env`` is a MuJoCo env (rendering it needs OpenGL)."""
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except ImportError:  # pragma: no cover - gymnasium[mujoco] is a core dependency
        return False
    return isinstance(env.unwrapped, MujocoEnv)


def render_env(make: Callable[..., gym.Env], say: Callable[[str], None], **kwargs: Any) -> gym.Env | None:
    """An env from ``make(render_mode="rgb_array", **kwargs)`` that can draw a frame.

    Tries a reset and a frame first, so a missing renderer is found before any work;
    the env is then reset again by whoever plays it.

    Args:
        make: the task's env factory.
        say: where the one-line notice goes when the env cannot render.
        **kwargs: the run's own env settings (e.g. ``max_episode_steps``).

    Returns:
        The env, or None (after one notice) when it cannot render.
    """
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame (classic control) draws off-screen
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        env = make(render_mode="rgb_array", **kwargs)
    except TypeError as err:
        say(f"video off: the env does not take render_mode='rgb_array' ({err})")
        return None
    if is_mujoco(env):
        backend, why = choose_gl()
        if backend is None:
            say(f"video off: MuJoCo found no OpenGL renderer (tried {why}); set MUJOCO_GL to one that works")
            return None
    try:
        env.reset(seed=0)
        frame = env.render()
    except Exception as err:  # noqa: BLE001 - any renderer failure means "no video", said once
        name = type(err).__name__
        say(f"video off: the env cannot render ({name}: {str(err).splitlines()[0] if str(err) else ''})")
        return None
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3:
        got = getattr(frame, "shape", type(frame).__name__)
        say(f"video off: the env's render() gave {got}, not an (H, W, 3) RGB frame")
        return None
    if is_mujoco(env):
        follow_root(env)
    return env


def follow_root(env: gym.Env) -> None:
    """Make a MuJoCo env's free camera follow its root body, so a runner stays in the frame.

    Gymnasium's default camera for ``rgb_array`` is free and fixed at the start (a
    HalfCheetah leaves it within a few seconds); a camera id or name the env was made
    with is kept.
    """
    import mujoco

    raw: Any = env.unwrapped
    renderer: Any = getattr(raw, "mujoco_renderer", None)
    viewer = getattr(renderer, "viewer", None)
    if renderer is None or viewer is None or raw.model.nbody < 2:
        return
    if getattr(renderer, "camera_id", None) not in (None, -1) or getattr(renderer, "camera_name", None):
        return
    viewer.cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    viewer.cam.trackbodyid = 1
    renderer.camera_id = None  # -1 would reset the camera to free before every frame


def annotate(
    frames: Sequence[np.ndarray], rewards: Sequence[float] | np.ndarray, label: str
) -> list[np.ndarray]:
    """The frames with ``label``, the step and the running return written at the top left.

    Args:
        frames: ``T`` frames ``(H, W, 3)`` uint8, frame ``t`` drawn after step ``t + 1``.
        rewards: the ``T`` rewards of those steps.
        label: e.g. ``"episode 3"``.
    """
    from PIL import Image, ImageDraw, ImageFont

    out = []
    running = np.cumsum(np.asarray(rewards, dtype=np.float64))
    size = max(11, int(frames[0].shape[0] / 28)) if len(frames) else 12
    try:
        font: Any = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size
        font = ImageFont.load_default()
    for t, frame in enumerate(frames):
        img = Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8))
        draw = ImageDraw.Draw(img)
        text = f"{label}   step {t + 1}   return {running[t]:.1f}"
        box = draw.textbbox((6, 4), text, font=font)
        draw.rectangle((box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=(0, 0, 0))
        draw.text((6, 4), text, fill=(255, 255, 255), font=font)
        out.append(np.asarray(img))
    return out


def has_mp4_writer() -> bool:
    """Whether PyAV (the ``video`` extra) is installed to write MP4."""
    try:
        import av  # noqa: F401
    except ImportError:
        return False
    return True


def write_mp4(frames: Sequence[np.ndarray], path: str | Path, fps: float) -> Path:
    """Write ``frames`` ``(H, W, 3)`` uint8 as H.264 MP4 (sizes cropped to even numbers)."""
    import av

    path = Path(path)
    h, w = (frames[0].shape[0] // 2) * 2, (frames[0].shape[1] // 2) * 2
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    with av.open(str(path), "w") as container:
        stream: Any = container.add_stream(codec, rate=max(1, round(fps)))
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for frame in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame[:h, :w]), format="rgb24")
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def read_mp4(path: str | Path) -> list[np.ndarray]:
    """The frames of an MP4 as ``(H, W, 3)`` uint8 arrays."""
    import av

    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def gif_frames(frames: Sequence[np.ndarray], fps: float) -> tuple[list[Any], int]:
    """Frames thinned to at most :data:`GIF_FPS` and :data:`GIF_WIDTH`; and ms per frame."""
    from PIL import Image

    keep = max(1, math.ceil(fps / GIF_FPS))
    out = []
    for frame in frames[::keep]:
        img = Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8))
        if img.width > GIF_WIDTH:
            img = img.resize(
                (GIF_WIDTH, max(2, round(img.height * GIF_WIDTH / img.width))), Image.Resampling.BILINEAR
            )
        out.append(img)
    return out, max(20, round(1000 * keep / max(fps, 1e-6)))


def write_gif(images: Sequence[Any], path: str | Path, ms_per_frame: int, colors: int = 96) -> Path:
    """Write Pillow images as a looping GIF with one shared palette.

    The palette is fitted to the first, middle and last frames side by side and every
    frame is mapped to it without dithering, so unchanged pixels stay equal from frame
    to frame and the GIF stores little more than what moved (a third of the size of
    per-frame palettes for a MuJoCo run, and ten times faster to write).
    """
    from PIL import Image

    path = Path(path)
    picks = [images[0], images[len(images) // 2], images[-1]]
    montage = Image.new("RGB", (sum(p.width for p in picks), max(p.height for p in picks)))
    x = 0
    for p in picks:
        montage.paste(p.convert("RGB"), (x, 0))
        x += p.width
    palette = montage.quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    frames = [im.convert("RGB").quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    first, *rest = frames
    first.save(path, save_all=True, append_images=rest, duration=ms_per_frame, loop=0, optimize=True)
    return path


def default_every(total: int, clips: int = 5) -> int:
    """Record every this-many of ``total`` episodes so a run leaves about ``clips`` clips."""
    return max(1, math.ceil((total - 1) / max(1, clips - 1))) if total > 1 else 1


class EpisodeVideos:
    """Which episodes of a run are recorded, and their files in ``DIR/videos``.

    Args:
        folder: the run directory (videos go to ``folder/videos``).
        total: how many episodes (or evaluations) the run will have.
        every: record episode ``i`` when ``i % every == 0``, and the last one; about
            five clips over the run when None (:func:`default_every`).
        say: where one-line notices go.
    """

    def __init__(
        self, folder: str | Path, total: int, every: int | None = None, say: Callable[[str], None] = print
    ) -> None:
        self.folder = Path(folder) / "videos"
        self.total = int(total)
        self.every = int(every) if every is not None else default_every(self.total)
        self.say = say
        self.enabled = True
        self._warned_mp4 = False

    def wants(self, index: int) -> bool:
        """Whether episode (or evaluation) ``index`` (0-based) is recorded."""
        return self.enabled and (index % self.every == 0 or index == self.total - 1)

    def env(self, make: Callable[..., gym.Env], **kwargs: Any) -> gym.Env | None:
        """The render env for the recorded episodes (:func:`render_env`); disables videos if None."""
        env = render_env(make, self.say, **kwargs)
        if env is None:
            self.enabled = False
        return env

    def save(
        self,
        name: str,
        frames: Sequence[np.ndarray],
        rewards: Sequence[float] | np.ndarray,
        label: str,
        fps: float,
    ) -> list[Path]:
        """Annotate and write one episode as ``videos/<name>.mp4`` and ``.gif``.

        Args:
            name: file stem, e.g. ``episode-0003``.
            frames: the ``T`` frames, one after each step.
            rewards: the ``T`` rewards.
            label: written on the frames with the step and running return.
            fps: the env's frame rate.

        Returns:
            The files written.
        """
        if not frames:
            return []
        self.folder.mkdir(parents=True, exist_ok=True)
        marked = annotate(frames, rewards, label)
        written = []
        if has_mp4_writer():
            written.append(write_mp4(marked, self.folder / f"{name}.mp4", fps))
        elif not self._warned_mp4:
            self.say("videos as GIF only: MP4 needs PyAV (pip install 'mbplan[video]')")
            self._warned_mp4 = True
        images, ms = gif_frames(marked, fps)
        written.append(write_gif(images, self.folder / f"{name}.gif", ms))
        return written

    def join(self, fps: float, name: str = "learning") -> list[Path]:
        """Join every clip in ``videos/`` (in name order) into ``<name>.mp4`` and ``<name>.gif``.

        The clips are read back from disk, so a resumed run's join holds the clips
        recorded before the interruption too.
        """
        from PIL import Image, ImageSequence

        if not self.folder.is_dir():
            return []
        written = []
        gifs = sorted(p for p in self.folder.glob("*.gif") if p.stem != name)
        mp4s = sorted(p for p in self.folder.glob("*.mp4") if p.stem != name)
        if len(mp4s) > 1:
            frames = [f for p in mp4s for f in read_mp4(p)]
            written.append(write_mp4(frames, self.folder / f"{name}.mp4", fps))
        if len(gifs) > 1:
            images: list[Any] = []
            ms = 50
            for p in gifs:
                with Image.open(p) as gif:
                    ms = int(gif.info.get("duration", ms))
                    images.extend(f.convert("RGB") for f in ImageSequence.Iterator(gif))
            written.append(write_gif(images, self.folder / f"{name}.gif", ms))
        return written


def recording_env(videos: EpisodeVideos | None, make: Callable[..., gym.Env], **kwargs: Any) -> gym.Env:
    """``make(**kwargs)``, made to render when ``videos`` is on and the env can (else a plain one)."""
    env = videos.env(make, **kwargs) if videos is not None else None
    return env if env is not None else make(**kwargs)


def env_fps(env: gym.Env, default: float = 30.0) -> float:
    """The env's frame rate (its ``render_fps`` metadata), ``default`` when it has none."""
    fps = env.metadata.get("render_fps") if env.metadata else None
    return float(fps) if fps else default
