"""Screenshots of every ``mbplan lab`` page, taken by the headless Chromium the tests use.

    python tools/lab_screenshots.py --out docs/lab

Starts ``mbplan lab`` (its models trained into a fresh cache), waits for each page's
status line (and for the ensemble page's models), and writes ``OUT/NAME.png``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests import lab_browser as lb  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/lab"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    why = lb.missing()
    if why:
        raise SystemExit(f"error: {why}")
    from mbplan.lab import page_names

    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as cache, lb.lab_server(Path(cache), args.seed) as url:
        with lb.chromium(1300, 820) as driver:
            for name in ["", *page_names()]:
                if name:
                    lb.open_page(driver, url + name)
                else:
                    driver.get(url)
                    lb.wait_for(lambda: lb.js_model(driver, "index", "m.text"), 30, "the index")
                if name == "ensemble":
                    lb.wait_for(lambda: "11 of 11" in (lb.js_model(driver, "training", "m.text") or ""), 300,
                                "the ensemble fits")  # fmt: skip
                    lb.open_page(driver, url + name)
                errors = lb.severe_logs(driver)
                if errors:
                    raise SystemExit(f"error: console errors on /{name}: {errors}")
                path = args.out / f"{name or 'index'}.png"
                driver.save_screenshot(str(path))
                print(path)


if __name__ == "__main__":
    main()
