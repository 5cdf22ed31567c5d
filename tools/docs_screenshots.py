"""Pictures of the documentation site's pages, taken in headless Chromium (Debian's package).

Builds the site into a scratch folder, serves it on a free local port, and has Chromium
take a full-width screenshot of each page named, into ``--out``:

    python tools/docs_screenshots.py --out docs/screenshots

The default pages are the landing page, one algorithm page and one benchmark page.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import os
import shutil
import socketserver
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGES = {
    "landing": "",
    "algorithm-pets": "algorithms/pets/",
    "benchmark-many-states": "benchmarks/many-states/",
}
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars",
]  # fmt: skip


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - the base's name
        pass


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    parser.add_argument("--size", default="1400,1800", help="window WIDTH,HEIGHT in pixels")
    args = parser.parse_args(argv)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        print("no chromium on PATH (apt-get install chromium)", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as scratch:
        site = Path(scratch) / "site"
        env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
        build = [sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet", "--site-dir", str(site)]
        subprocess.run(build, cwd=ROOT, env=env, check=True)
        handler = functools.partial(_Quiet, directory=str(site))
        with socketserver.TCPServer(("127.0.0.1", 0), handler) as server:
            threading.Thread(target=server.serve_forever, daemon=True).start()
            port = server.server_address[1]
            args.out.mkdir(parents=True, exist_ok=True)
            for name, page in PAGES.items():
                shot = args.out / f"{name}.png"
                subprocess.run(
                    [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={scratch}/chromium",
                     f"--window-size={args.size}", f"--screenshot={shot}", f"http://127.0.0.1:{port}/{page}"],
                    check=True, capture_output=True, timeout=120,
                )  # fmt: skip
                print(shot)
            server.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
