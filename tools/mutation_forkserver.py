"""A fork server for mutation testing: torch imported once, each mutant's tests in a fork.

    python tools/mutation_forkserver.py serve SOCKET            # in the scratch tree, once
    python tools/mutation_forkserver.py run SOCKET TIMEOUT -- TESTS...

A mutant's test run spends most of its time starting Python and importing torch (6-7 s
of a 7 s run of ``tests/planners`` on this machine, one thread), not testing. ``serve``
imports the heavy third-party modules once (torch, numpy, scipy, gymnasium, MuJoCo,
matplotlib, pytest) and listens on a Unix socket; for each request it forks, and the
child imports mbplan and the tests afresh from the files as they are now (the mutant
cosmic-ray wrote), runs ``pytest.main`` with :data:`MUTANT_ARGS` before the tests named
and exits with its code. ``run`` is the test command cosmic-ray calls: a
plain Python start without torch, it sends the request, prints the child's output and
exits with its code (a child past ``TIMEOUT`` seconds is killed and reported as 124).
A ``run`` that gets no answer (the server gone) stops the cosmic-ray session rather
than exit nonzero, which cosmic-ray would count as a kill.

The server never imports mbplan or the tests (checked at start), so no unmutated copy
of them can be inherited by a child. Forking is safe here because the server runs no
torch work: no thread pool has been started when it forks.
"""

from __future__ import annotations

import gc
import json
import os
import signal
import socket
import sys
import tempfile
import time

#: How every mutant's tests run: stop at the first failure, one process (no xdist
#: workers to start per mutant), no cache, without the two installed plugins the suite
#: does not use (loading them was a second of each run), and quiet about a plugin the
#: server imported, whose asserts cannot be rewritten (harmless).
MUTANT_ARGS = [
    "-x", "-q", "-n", "0", "-p", "no:cacheprovider", "-p", "no:hypothesispytest", "-p", "no:benchmark",
    "-W", "ignore::pytest.PytestAssertRewriteWarning",
]  # fmt: skip


def serve(path: str) -> int:
    import _pytest.config  # noqa: F401
    import gymnasium  # noqa: F401
    import matplotlib  # noqa: F401
    import mujoco  # noqa: F401
    import numpy  # noqa: F401
    import pytest  # noqa: F401
    import scipy  # noqa: F401
    import torch
    import torch._dynamo  # noqa: F401  # a first optimizer imports it: 2-3 s of every gp.py mutant

    torch.set_num_threads(1)
    # what is imported now is never collected: a child's gc passes (pytest runs five at its
    # end, 1.3 s over torch's objects) skip it, and its pages stay shared with the server
    gc.freeze()
    leaked = sorted(m for m in sys.modules if m == "mbplan" or m.startswith(("mbplan.", "tests")))
    if leaked:
        print(f"the server imported {leaked}: a child would inherit them unmutated", file=sys.stderr)
        return 2
    if os.path.exists(path):
        os.unlink(path)
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(path)
    server.listen(1)
    print(f"fork server ready on {path} (pid {os.getpid()})", flush=True)
    while True:
        conn, _ = server.accept()
        with conn:
            try:
                request = json.loads(_read(conn))
                code, output = _run_child(request["cwd"], request["args"], float(request["timeout"]))
                conn.sendall(json.dumps({"code": code, "output": output}).encode())
            except (OSError, ValueError) as exc:
                # a client that has gone (cosmic-ray's own timeout killed it) or sent a
                # broken request: its answer is lost, and the server must live on. Dying
                # here once made every later client fail to connect, which cosmic-ray
                # counts as a kill: 1 595 of gp.py's mutants and 235 of rollout.py's.
                print(f"fork server: a request was lost ({exc!r}); serving on", file=sys.stderr, flush=True)


def _read(conn: socket.socket) -> bytes:
    chunks: list[bytes] = []
    while True:
        chunk = conn.recv(65536)
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)


def _run_child(cwd: str, args: list[str], timeout: float) -> tuple[int, str]:
    with tempfile.TemporaryFile(mode="w+") as out:
        pid = os.fork()
        if pid == 0:  # the child: the mutated tree's mbplan and tests, pytest in this process
            try:
                os.setsid()
                os.dup2(out.fileno(), 1)
                os.dup2(out.fileno(), 2)
                os.chdir(cwd)
                import pytest

                code = int(pytest.main([*MUTANT_ARGS, *args]))
            except BaseException as exc:  # noqa: BLE001 - the child must exit, whatever happened
                print(f"fork server child: {exc!r}", flush=True)
                code = 3
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        deadline = time.monotonic() + timeout
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                code = os.waitstatus_to_exitcode(status)
                break
            if time.monotonic() > deadline:
                os.killpg(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                code = 124
                break
            time.sleep(0.02)
        out.seek(0)
        return (code if code >= 0 else 128 - code), out.read()[-20000:]


#: The exit status of a ``run`` that got no answer from the server, should its caller
#: outlive the SIGTERM :func:`_stop_the_session` sends it. Not a test's verdict.
NO_SERVER = 86


def run(path: str, timeout: str, args: list[str]) -> int:
    try:
        client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        client.connect(path)
        client.sendall(json.dumps({"cwd": os.getcwd(), "args": args, "timeout": timeout}).encode())
        client.shutdown(socket.SHUT_WR)
        reply = json.loads(_read(client))
    except (OSError, ValueError) as exc:
        print(f"fork server unreachable or silent ({exc!r}): no verdict", file=sys.stderr)
        _stop_the_session()
        return NO_SERVER
    sys.stdout.write(reply["output"])
    return int(reply["code"])


def _stop_the_session() -> None:
    """End the ``cosmic-ray exec`` that called us before it records this mutant as killed.

    cosmic-ray counts any nonzero exit as a kill, so a missing verdict must stop the
    session instead: the parent (``cosmic-ray exec``, or ``tools/mutation_retest.py``,
    which runs this client itself) is sent SIGTERM and the mutant stays pending, to run
    again when the session is resumed.
    """
    os.kill(os.getppid(), signal.SIGTERM)
    time.sleep(5)  # the session ends before this exit status can be recorded


def main(argv: list[str]) -> int:
    if len(argv) >= 2 and argv[0] == "serve":
        return serve(argv[1])
    if len(argv) >= 4 and argv[0] == "run" and argv[3] == "--":
        return run(argv[1], argv[2], argv[4:])
    print(__doc__.strip().splitlines()[2], file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
