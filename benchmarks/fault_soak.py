"""Soak test: one PETS run SIGKILLed at many seeded random moments, resumed after each.

The run (``tests/fault_driver.py pets --long``: 200 short Pendulum episodes) is started,
killed a random 0-2 s after its imports are done (while it resumes, refits, plans
or writes a checkpoint), started again on the same folder, and so on until it has
been killed ``--kills`` times; then it runs to the end. Its transitions, progress rows
and summary are compared with an uninterrupted run of the same seed, and what was lost
is printed (the target: nothing).

    python benchmarks/fault_soak.py --kills 50 --seed 0 --out runs/fault_soak
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.test_faults import _outcome, _start  # noqa: E402  (the tests' own driver and reading)


def _rows(out: Path) -> int:
    """Rows in ``out/progress.csv`` (0 before the first)."""
    path = out / "progress.csv"
    return max(0, len(path.read_text().splitlines()) - 1) if path.exists() else 0


def _finish(agent: str, out: Path, *extra: str) -> float:
    t0 = time.time()
    proc = _start(agent, out, *extra)
    _, err = proc.communicate(timeout=3600)
    if proc.returncode != 0:
        raise SystemExit(f"run in {out} failed: {err.decode()[-2000:]}")
    return time.time() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/fault_soak"))
    args = p.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    length = _finish("pets", args.out / "ref", "--long")
    print(f"uninterrupted run: {length:.1f} s")
    rng = np.random.default_rng(args.seed)
    out = args.out / "killed"
    kills = in_run = starts = 0
    t_all = time.time()
    while kills < args.kills:
        rows_before = _rows(out)
        proc = _start("pets", out, "--long")
        starts += 1
        assert proc.stdout is not None
        proc.stdout.readline()  # "ready": imports done, the agent built; the kill lands in the run
        delay, t0 = rng.uniform(0.0, 2.0), time.time()
        while proc.poll() is None and time.time() - t0 < delay:
            time.sleep(0.005)
        if proc.poll() is not None:
            if proc.returncode != 0:
                raise SystemExit(f"a resumed run failed: {proc.communicate()[1].decode()[-2000:]}")
            print("the run finished before the kills were all spent")
            break
        proc.kill()
        proc.communicate()
        kills += 1
        rows_after = _rows(out)
        in_run += int(rows_after > rows_before)
        print(f"kill {kills}: after {delay:.2f} s, progress rows {rows_before} -> {rows_after}")
    _finish("pets", out, "--long")
    got, ref = _outcome(out), _outcome(args.out / "ref")
    buf, ref_buf = got["buffer.npz"], ref["buffer.npz"]
    n = len(ref_buf["obs"])
    same = len(buf["obs"]) == n and all(np.array_equal(buf[k], ref_buf[k]) for k in ref_buf)
    k = min(n, len(buf["obs"]))
    equal_rows = np.all(buf["obs"][:k] == ref_buf["obs"][:k], axis=1)
    prefix = k if equal_rows.all() else int(np.argmin(equal_rows))  # transitions that match in order
    result = dict(
        kills=kills,
        kills_after_new_rows=in_run,
        starts=starts + 1,
        transitions=len(buf["obs"]),
        transitions_uninterrupted=n,
        transitions_lost=n - prefix,
        transitions_identical=same,
        progress_rows_identical=got["rows"] == ref["rows"],
        summary_identical=got["summary"] == ref["summary"],
        wall_s=time.time() - t_all,
    )
    (args.out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
