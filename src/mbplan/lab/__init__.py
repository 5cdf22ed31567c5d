"""``mbplan lab``: the lecture's widgets and labs as live pages in the browser.

A Bokeh server (Bokeh: Python callbacks behind each slider, so every number on a page
comes from mbplan itself, and no second implementation lives in JavaScript) with one
page per widget and lab under ``/NAME`` and an index at ``/``. Bokeh is an optional
dependency: ``pip install 'mbplan[lab]'``.
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Callable
from pathlib import Path

LAB_EXTRA = "mbplan lab needs Bokeh: pip install 'mbplan[lab]'"


def default_cache_dir() -> Path:
    """Where trained lab models are kept: ``$MBPLAN_LAB_CACHE``, else ``~/.cache/mbplan/lab``."""
    env = os.environ.get("MBPLAN_LAB_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mbplan" / "lab"


def page_names() -> list[str]:
    """The lab's pages, by path (``/NAME``)."""
    from mbplan.lab.pages import PAGES

    return list(PAGES)


def _has_display() -> bool:
    """Whether a graphical browser can open here (on a headless Linux, ``webbrowser`` would
    start a text-mode browser in the terminal, or nothing)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def serve(
    host: str = "127.0.0.1",
    port: int = 5006,
    *,
    open_browser: bool = True,
    cache_dir: Path | None = None,
    seed: int = 0,
    on_ready: Callable[[str], None] | None = None,
) -> None:
    """Serve the lab until interrupted (Ctrl-C).

    Args:
        host: the address to listen on; the loopback by default, so only this machine reaches it.
        port: the port; 0 picks a free one.
        open_browser: open the index in the default browser once the server listens (where
            there is a display).
        cache_dir: where trained models are kept between runs (``default_cache_dir()`` if None).
        seed: the seed of every page's planners and models.
        on_ready: called with the index URL once the server listens.

    Raises:
        RuntimeError: when Bokeh is not installed (the message says how to install it).
        OSError: when the port cannot be bound.
    """
    try:
        from bokeh.application import Application
        from bokeh.application.handlers.function import FunctionHandler
        from bokeh.server.server import Server
    except ImportError as exc:
        raise RuntimeError(LAB_EXTRA) from exc
    import torch

    from mbplan.lab.pages import PAGES, LabContext, index_page

    # Each callback's tensors are small: one thread answers faster than two that share
    # the machine with the background training of the ensemble page's models.
    torch.set_num_threads(1)
    ctx = LabContext(default_cache_dir() if cache_dir is None else cache_dir, seed=seed)

    def handler(build: Callable[..., None]) -> Application:
        return Application(FunctionHandler(lambda doc: build(doc, ctx)))

    port = _free_port(host) if port == 0 else int(port)
    apps = {"/": handler(index_page)} | {f"/{name}": handler(p.build) for name, p in PAGES.items()}
    origins = [f"{host}:{port}", f"localhost:{port}", f"127.0.0.1:{port}"]
    server = Server(apps, address=host, port=port, allow_websocket_origin=origins, num_procs=1)
    server.start()
    ctx.start()
    url = f"http://{'[' + host + ']' if ':' in host else host}:{port}/"
    print(f"mbplan lab: serving {len(PAGES)} pages at {url} (Ctrl-C stops it)", flush=True)
    if on_ready is not None:
        on_ready(url)
    if open_browser and _has_display():
        import webbrowser

        server.io_loop.add_callback(lambda: webbrowser.open(url))
    try:
        server.io_loop.start()
    except KeyboardInterrupt:
        print("mbplan lab: stopped", file=sys.stderr)
    finally:
        server.stop()


__all__ = ["LAB_EXTRA", "default_cache_dir", "page_names", "serve"]
